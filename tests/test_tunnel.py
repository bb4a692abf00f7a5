"""The synthetic wind-tunnel sweep, and the MAST physics it sees (pentagon, windward element, lee factor)."""

import math

import numpy as np
import pytest

from flowdrone_app.sensing.calibration import read_calibration_csv, write_calibration_csv
from flowdrone_app.sensing.mast_model import N_ELEMENTS, MastParams, element_volts
from sim.mast import MastNoise, SyntheticMast
from sim.tunnel import TUNNEL_SPEED_MAX_M_S, TUNNEL_SPEED_MIN_M_S, TunnelGrid, grid_sweep, random_sweep

SMALL = TunnelGrid(speeds_m_s=(1.3, 3.0, 5.0), angles_deg=tuple(range(0, 360, 30)), samples_per_point=4)


# -- the MAST's geometry and response -----------------------------------------------------------------
@pytest.mark.parametrize("serial", [1, 2, 7])
def test_pentagon_geometry(serial):
    p = SyntheticMast.unit_params(serial)
    nominal = np.arange(N_ELEMENTS) * 72.0
    err = (np.degrees(p.azimuth_rad) - nominal + 180.0) % 360.0 - 180.0
    assert np.all(np.abs(err) < 5.0)  # mounting tolerance of a few degrees around 72 deg spacing
    again = SyntheticMast.unit_params(serial)  # a unit is a physical object: same serial, same constants
    assert all(np.array_equal(getattr(again, f), getattr(p, f)) for f in p.to_dict())


@pytest.mark.parametrize("theta_deg", np.arange(1.0, 360.0, 12.0))  # no exact ties between two elements
def test_the_windward_element_responds_most(theta_deg):
    """Flow toward theta comes from theta + 180 deg: the element whose window faces there reads highest."""
    p = MastParams.nominal()
    v = element_volts(p, np.array([3.0]), np.array([math.radians(theta_deg)]))[0]
    facing = np.radians(theta_deg + 180.0)
    misalign = np.abs(np.angle(np.exp(1j * (p.azimuth_rad - facing))))
    assert np.argmax(v) == np.argmin(misalign)


def test_each_element_peaks_for_flow_straight_at_its_window():
    p = SyntheticMast.unit_params(1)
    theta = np.radians(np.arange(0.0, 360.0, 0.25))
    v = element_volts(p, np.full(len(theta), 3.0), theta)
    for i in range(N_ELEMENTS):
        peak_deg = np.degrees(theta[np.argmax(v[:, i])])
        expected = np.degrees(p.azimuth_rad[i] + math.pi) % 360.0
        assert abs((peak_deg - expected + 180.0) % 360.0 - 180.0) < 0.5


def test_voltage_rises_with_speed():
    p = SyntheticMast.unit_params(1)
    speeds = np.linspace(0.5, 6.0, 20)
    for theta in np.radians([0.0, 37.0, 200.0]):
        v = element_volts(p, speeds, np.full(20, theta))
        assert np.all(np.diff(v, axis=0) > 0)
    still = element_volts(p, np.array([0.0]), np.array([0.0]))[0]
    assert np.allclose(still, np.sqrt(p.king_a_v2))  # natural convection only


@pytest.mark.parametrize("theta_deg", np.arange(0.0, 360.0, 7.5))
def test_theta_and_theta_plus_180_are_distinguishable(theta_deg):
    """The trap: a pure cos^2 law reads the same for flow from the front and from behind."""
    p = SyntheticMast.unit_params(1)
    a, b = np.radians([theta_deg, theta_deg + 180.0])
    va = element_volts(p, np.array([1.3]), np.array([a]))[0]
    vb = element_volts(p, np.array([1.3]), np.array([b]))[0]
    assert np.max(np.abs(va - vb)) > 0.03  # many times the 3 mV noise, even at the lowest tunnel speed
    no_lee = MastParams(**{**p.__dict__, "lee_factor": np.ones(N_ELEMENTS)})
    va0 = element_volts(no_lee, np.array([1.3]), np.array([a]))[0]
    vb0 = element_volts(no_lee, np.array([1.3]), np.array([b]))[0]
    assert np.max(np.abs(va0 - vb0)) < 0.5 * np.max(np.abs(va - vb))  # asymmetry is the lee factor's


# -- the sweep -----------------------------------------------------------------------------------------
def test_default_grid_covers_the_paper_tunnel():
    g = TunnelGrid()
    assert min(g.speeds_m_s) == TUNNEL_SPEED_MIN_M_S == 1.3
    assert max(g.speeds_m_s) == TUNNEL_SPEED_MAX_M_S == 5.0
    assert min(g.angles_deg) == 0.0 and max(g.angles_deg) > 350.0
    assert g.n_points == 24 * 120 and g.samples_per_point == 20


def test_grid_sweep_layout_and_values():
    d = grid_sweep(np.random.default_rng(0), grid=SMALL)
    assert len(d) == 3 * 12 * 4 and d.volts.shape == (144, 5)
    assert set(np.round(d.speed_m_s, 6)) == {1.3, 3.0, 5.0}
    assert set(np.round(d.angle_deg, 6)) == {float(a) for a in range(0, 360, 30)}
    # the settling samples are dropped: each point's samples sit at the static response (noise, drift, ADC)
    static = element_volts(SyntheticMast.unit_params(1), d.speed_m_s, np.radians(d.angle_deg))
    assert np.max(np.abs(d.volts - static)) < 0.025
    assert np.std(d.volts - static) < 0.008
    assert "MAST unit 1" in d.source


def test_sweep_is_seeded_and_serial_selects_the_unit():
    a = grid_sweep(np.random.default_rng(5), grid=SMALL)
    b = grid_sweep(np.random.default_rng(5), grid=SMALL)
    c = grid_sweep(np.random.default_rng(6), grid=SMALL)
    u2 = grid_sweep(np.random.default_rng(5), grid=SMALL, serial=2)
    assert np.array_equal(a.volts, b.volts)
    assert not np.array_equal(a.volts, c.volts)
    assert np.max(np.abs(a.volts - u2.volts)) > 0.05  # another unit's constants, not just noise


def test_noiseless_sweep_is_the_static_model_up_to_the_adc():
    quiet = MastNoise(noise_v=0.0, drift_v=0.0)
    d = grid_sweep(np.random.default_rng(0), grid=SMALL, noise=quiet)
    static = element_volts(SyntheticMast.unit_params(1), d.speed_m_s, np.radians(d.angle_deg))
    lsb = 20.0 / 4096
    assert np.max(np.abs(d.volts - static)) <= 0.5 * lsb + 1e-9


def test_random_sweep_is_off_grid_and_in_range():
    d = random_sweep(np.random.default_rng(1), n_points=200, samples_per_point=3)
    assert len(d) == 600
    assert d.speed_m_s.min() >= 1.3 and d.speed_m_s.max() <= 5.0
    assert d.angle_deg.min() >= 0.0 and d.angle_deg.max() < 360.0
    points = set(zip(np.round(d.speed_m_s, 9), np.round(d.angle_deg, 9), strict=True))
    assert len(points) == 200
    on_grid = np.isclose(d.angle_deg % 3.0, 0.0, atol=1e-6) | np.isclose(d.angle_deg % 3.0, 3.0, atol=1e-6)
    assert on_grid.mean() < 0.05
    # spread over the whole circle and speed range
    assert np.histogram(d.angle_deg, bins=8, range=(0, 360))[0].min() > 10
    assert np.histogram(d.speed_m_s, bins=4, range=(1.3, 5.0))[0].min() > 20


def test_sweep_round_trips_through_csv(tmp_path):
    d = random_sweep(np.random.default_rng(2), n_points=20, samples_per_point=2)
    back = read_calibration_csv(write_calibration_csv(d, tmp_path / "s.csv"))
    assert np.allclose(back.volts, d.volts, atol=1e-7) and np.allclose(back.angle_deg, d.angle_deg, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs",
    [{"samples_per_point": 0}, {"settle_samples": -1}, {"speeds_m_s": ()}, {"speeds_m_s": (-1.0, 2.0)}],
)
def test_bad_grid(kwargs):
    with pytest.raises(ValueError):
        TunnelGrid(**kwargs)


@pytest.mark.parametrize(
    "kwargs", [{"n_points": 0}, {"samples_per_point": 0}, {"speed_range_m_s": (5.0, 1.0)}]
)
def test_bad_random_sweep(kwargs):
    with pytest.raises(ValueError):
        random_sweep(np.random.default_rng(0), **kwargs)


def test_a_first_empty_block_leaves_the_synthetic_mast_working():
    """A DAQ asked for no samples first (a board read before its first conversion) gets none, and the
    next block is sampled as if the empty one had never been asked for."""
    a = SyntheticMast.unit(np.random.default_rng(4))
    b = SyntheticMast.unit(np.random.default_rng(4))
    air = np.tile([3.0, 0.5, 0.0], (25, 1))
    assert a.sample(np.zeros((0, 3))).shape == (0, N_ELEMENTS)
    assert a.sample(air).tolist() == b.sample(air).tolist()
