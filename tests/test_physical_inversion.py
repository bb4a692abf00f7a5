"""The classical estimator: fit the physical model to tunnel data, then invert it per sample."""

import math
import warnings

import numpy as np
import pytest

from flowdrone_app.sensing.calibration import CalibrationData, CalibrationError
from flowdrone_app.sensing.mast_model import MastParams, angle_error_deg, element_volts
from flowdrone_app.sensing.physical import PhysicalFitError, PhysicalInversion, fit_mast_params
from sim.mast import SyntheticMast
from sim.tunnel import TunnelGrid, grid_sweep, random_sweep


def _noiseless_sweep(params, n_speeds=8, n_angles=72):
    s, a = np.meshgrid(np.linspace(1.3, 5.0, n_speeds), np.arange(n_angles) * 360.0 / n_angles, indexing="ij")
    s, a = s.ravel(), a.ravel()
    return CalibrationData(s, a, element_volts(params, s, np.radians(a)), "noiseless")


@pytest.fixture(scope="module")
def unit1():
    return SyntheticMast.unit_params(1)


@pytest.mark.parametrize("serial", [1, 2, 3])
def test_fit_recovers_the_unit_on_noiseless_data(serial):
    true = SyntheticMast.unit_params(serial)
    fit = fit_mast_params(_noiseless_sweep(true))
    az_err = np.degrees(np.angle(np.exp(1j * (fit.azimuth_rad - true.azimuth_rad))))
    assert np.all(np.abs(az_err) < 0.01)
    for name in ("king_a_v2", "king_b", "king_n", "yaw_k", "lee_factor"):
        assert np.allclose(getattr(fit, name), getattr(true, name), rtol=1e-4), name
    assert np.array_equal(fit.pitch_h, MastParams.nominal().pitch_h)  # not identifiable horizontally: held


def test_fit_recovers_the_unit_approximately_from_a_noisy_tunnel(unit1):
    grid = TunnelGrid(
        speeds_m_s=tuple(np.linspace(1.3, 5.0, 8)), angles_deg=tuple(range(0, 360, 5)), samples_per_point=10
    )
    fit = fit_mast_params(grid_sweep(np.random.default_rng(0), grid=grid))
    az_err = np.degrees(np.angle(np.exp(1j * (fit.azimuth_rad - unit1.azimuth_rad))))
    assert np.all(np.abs(az_err) < 0.3)
    assert np.allclose(fit.king_a_v2, unit1.king_a_v2, rtol=0.05)
    assert np.allclose(fit.king_b, unit1.king_b, rtol=0.05)
    assert np.allclose(fit.king_n, unit1.king_n, atol=0.02)
    assert np.allclose(fit.yaw_k, unit1.yaw_k, atol=0.02)
    assert np.allclose(fit.lee_factor, unit1.lee_factor, atol=0.02)


def test_fit_from_a_given_initial_guess(unit1):
    fit = fit_mast_params(_noiseless_sweep(unit1), initial=MastParams.nominal())
    assert np.allclose(fit.king_b, unit1.king_b, rtol=1e-3)


def test_fit_rejects_data_that_cannot_identify_the_model(unit1):
    few = _noiseless_sweep(unit1, n_speeds=1, n_angles=10)
    with pytest.raises(PhysicalFitError, match="distinct"):
        fit_mast_params(few)
    half = _noiseless_sweep(unit1)
    half = half.subset(half.angle_deg < 90.0)
    with pytest.raises(CalibrationError, match="full circle"):  # PhysicalFitError is a CalibrationError
        fit_mast_params(half)


def test_inversion_is_exact_on_noiseless_data_over_the_full_circle(unit1):
    g = np.random.default_rng(0)
    n = 5000
    speed, angle = g.uniform(0.5, 10.0, n), g.uniform(0, 2 * math.pi, n)
    s, a, res = PhysicalInversion(unit1).predict(element_volts(unit1, speed, angle))
    assert np.max(angle_error_deg(a, angle)) < 1e-3
    assert np.max(np.abs(s - speed)) < 1e-4
    assert np.max(res) < 1e-6
    assert s.dtype == a.dtype == np.float64 and a.min() >= 0.0 and a.max() < 2 * math.pi


@pytest.mark.parametrize("theta_deg", [0.0, 0.5, 90.0, 179.5, 180.0, 180.5, 270.0, 359.5])
def test_inversion_wraps_and_tells_front_from_back(unit1, theta_deg):
    a = np.radians([theta_deg, theta_deg + 180.0])
    v = element_volts(unit1, np.array([1.3, 1.3]), a)
    _, pa, _ = PhysicalInversion(unit1).predict(v)
    assert np.all(angle_error_deg(pa, a) < 1e-3)


def test_inversion_on_a_noisy_tunnel_sweep(unit1):
    d = random_sweep(np.random.default_rng(3), n_points=300, samples_per_point=5)
    s, a, res = PhysicalInversion(unit1).predict(d.volts)
    ang = angle_error_deg(a, d.angle_rad)
    spd = np.abs(s - d.speed_m_s)
    # noise-limited (3 mV per channel); measured 0.51 deg, 0.017 m/s mean with the true constants
    assert ang.mean() < 0.8 and np.percentile(ang, 95) < 2.0
    assert spd.mean() < 0.03 and np.percentile(spd, 95) < 0.07
    assert np.median(res) < 0.006  # about the noise (3 mV rms) and the drift


def test_still_air_is_explained(unit1):
    """King's law is steep near zero flow (U^n, n < 1): still air must not read as a misfit."""
    v = element_volts(unit1, np.array([0.0, 1e-3, 0.02, 0.2]), np.radians([0.0, 50.0, 100.0, 300.0]))
    s, _, res = PhysicalInversion(unit1).predict(v)
    assert s[0] < 1e-3 and np.allclose(s[1:], [1e-3, 0.02, 0.2], rtol=1e-3)
    assert np.all(res < 0.002)
    quiet = SyntheticMast.unit(np.random.default_rng(0), 1).sample(np.zeros((60, 3)))[10:]
    s, _, res = PhysicalInversion(unit1).predict(quiet)
    assert np.all(s < 0.05) and np.all(res < 0.012)  # the noise (3 mV) and drift, not a misfit


def test_residual_flags_voltages_no_horizontal_flow_explains(unit1):
    v = element_volts(unit1, np.full(4, 3.0), np.radians([10.0, 100.0, 200.0, 300.0]))
    broken = v.copy()
    broken[:, 2] += 0.2  # one element off by 0.2 V
    _, _, res_ok = PhysicalInversion(unit1).predict(v)
    _, _, res_bad = PhysicalInversion(unit1).predict(broken)
    assert np.all(res_ok < 1e-6) and np.all(res_bad > 0.02)


def test_non_finite_rows_give_nan_and_no_exception_or_warning(unit1):
    v = element_volts(unit1, np.full(4, 3.0), np.radians([10.0, 100.0, 200.0, 300.0]))
    bad = v.copy()
    bad[1, 0] = np.nan
    bad[2, 3] = np.inf
    inv = PhysicalInversion(unit1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s, a, res = inv.predict(bad)
    assert np.isnan(s[1]) and np.isnan(a[2]) and np.isnan(res[1]) and np.isnan(res[2])
    s_ok, a_ok, _ = inv.predict(v[[0, 3]])
    assert np.array_equal(s[[0, 3]], s_ok) and np.array_equal(a[[0, 3]], a_ok)  # rows are independent


def test_zero_and_extreme_voltages_do_not_raise(unit1):
    inv = PhysicalInversion(unit1)
    s, _, res = inv.predict(np.array([[0.0] * 5, [9.99] * 5, [-5.0] * 5, list(np.sqrt(unit1.king_a_v2))]))
    assert np.all(np.isfinite(s)) and np.all(s >= 1e-6 - 1e-15) and np.all(s <= 15.0 + 1e-12)
    assert res[0] > 0.5 and res[1] > 1.0  # nothing horizontal explains them


def test_jacobian_matches_finite_differences(unit1):
    inv = PhysicalInversion(unit1)
    g = np.random.default_rng(1)
    speed, angle = g.uniform(0.5, 8.0, 200), g.uniform(0, 2 * math.pi, 200)
    e, du, dt = inv._model(speed, angle, with_jacobian=True)
    assert np.allclose(e, element_volts(unit1, speed, angle), atol=1e-12)
    h = 1e-6
    fd_u = (element_volts(unit1, speed + h, angle) - element_volts(unit1, speed - h, angle)) / (2 * h)
    fd_t = (element_volts(unit1, speed, angle + h) - element_volts(unit1, speed, angle - h)) / (2 * h)
    assert np.allclose(du, fd_u, atol=1e-6) and np.allclose(dt, fd_t, atol=1e-6)


def test_bad_shapes_and_settings(unit1):
    with pytest.raises(ValueError, match="shape"):
        PhysicalInversion(unit1).predict(np.ones((3, 4)))
    with pytest.raises(ValueError):
        PhysicalInversion(unit1, speed_range_m_s=(0.0, 5.0))
    with pytest.raises(ValueError):
        PhysicalInversion(unit1, n_angles=4)
