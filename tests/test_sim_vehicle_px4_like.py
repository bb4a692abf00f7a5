"""The sim vehicle as PX4 SITL behaves, so CI without PX4 catches what stopped the first real flights: a
boot longer than the old 15 s readiness timeout, an estimator origin that is not where the vehicle
stands, an estimate that wanders (``sim.mavlink_estimate``, defaults measured in PX4 v1.15.2 SITL)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowdrone_app.config import load_config
from flowdrone_app.core.types import VehicleState
from sim.mavlink_estimate import ORIGIN_OFFSET_RANGE_ENU_M, PX4_SITL_ERRORS, EstimateModel
from sim.mavlink_vehicle import PX4_SITL_READY_S, SimVehicleOptions


def _still(t_s: float) -> VehicleState:
    return VehicleState(
        t_s=t_s,
        pos_enu_m=np.array([1.0, 2.0, 3.0]),
        vel_enu_m_s=np.zeros(3),
        quat_enu_flu=np.array([1.0, 0.0, 0.0, 0.0]),
        rate_flu_rad_s=np.zeros(3),
    )


def test_the_sim_vehicle_boots_and_estimates_as_px4_sitl_by_default():
    o = SimVehicleOptions()
    assert o.ready_after_s == PX4_SITL_READY_S == 36.0 and o.estimator == "px4-sitl"


def test_the_ideal_estimator_reports_the_truth():
    model = EstimateModel("ideal", np.random.default_rng(0))
    st = _still(3.0)
    assert model.estimate(st) is st and not model.origin_offset_enu_m.any()


def test_the_origin_offset_is_drawn_per_seed_within_px4s_measured_ranges():
    offsets = np.array(
        [EstimateModel("px4-sitl", np.random.default_rng(s)).origin_offset_enu_m for s in range(200)]
    )
    for axis, (lo, hi) in enumerate(ORIGIN_OFFSET_RANGE_ENU_M):
        assert lo <= offsets[:, axis].min() and offsets[:, axis].max() <= hi
        assert offsets[:, axis].max() - offsets[:, axis].min() > 0.8 * (hi - lo)  # the whole range is used
    a, b = (EstimateModel("px4-sitl", np.random.default_rng(5)) for _ in range(2))
    np.testing.assert_array_equal(a.estimate(_still(1.0)).pos_enu_m, b.estimate(_still(1.0)).pos_enu_m)
    given = EstimateModel("px4-sitl", np.random.default_rng(0), origin_offset_enu_m=(0.5, 0.4, -1.6))
    assert given.origin_offset_enu_m.tolist() == [0.5, 0.4, -1.6]


def test_the_estimates_errors_have_px4s_size_and_correlation_time():
    model = EstimateModel("px4-sitl", np.random.default_rng(1), origin_offset_enu_m=(0.0, 0.0, 0.0))
    dt = 0.02
    errs = np.array([model.errors_at(k * dt).copy() for k in range(200_000)])  # 4000 s at 50 Hz
    e = PX4_SITL_ERRORS
    expect_sigma = (
        [e.pos_sigma_m[0]] * 2 + [e.pos_sigma_m[1]] + [e.vel_sigma_m_s[0]] * 2 + [e.vel_sigma_m_s[1]]
    )
    np.testing.assert_allclose(errs.std(axis=0), expect_sigma, rtol=0.15)
    # the horizontal velocity error's autocorrelation at a lag of its correlation time: a second-order
    # Gauss-Markov process (time constants tau and tau / SMOOTHING) has (t1 e^-1 - t2 e^-t1/t2) / (t1 - t2)
    from sim.mavlink_estimate import SMOOTHING

    v = errs[:, 3]
    t1 = e.vel_tau_s[0]
    t2 = t1 / SMOOTHING
    lag = round(t1 / dt)
    rho = np.corrcoef(v[:-lag], v[lag:])[0, 1]
    assert rho == pytest.approx((t1 * np.exp(-1.0) - t2 * np.exp(-t1 / t2)) / (t1 - t2), abs=0.08)
    # smooth: from one physics step (1/240 s) to the next the vertical error moves by a few millimetres
    # at most (a plain OU process of the same size and time jumps ~2 cm a step, 3 sigma 6 cm)
    fine = EstimateModel("px4-sitl", np.random.default_rng(2), origin_offset_enu_m=(0.0, 0.0, 0.0))
    steps = np.array([fine.errors_at(k / 240.0)[2] for k in range(24_000)])
    assert np.abs(np.diff(steps)).max() < 0.005


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"ready_after_s": 1e9}, "--ready-after-s"),
        ({"ready_after_s": float("nan")}, "--ready-after-s"),
        ({"estimator": "ekf3"}, "--estimator"),
        ({"origin_offset_enu_m": (0.0, float("inf"), 0.0)}, "--origin-offset-m"),
        ({"origin_offset_enu_m": (0.0, 0.0, 1e6)}, "--origin-offset-m"),
    ],
)
def test_bad_realism_options_are_refused_by_name(options, message):
    from flowdrone_app.config.loader import ConfigError

    with pytest.raises(ConfigError, match=message):
        SimVehicleOptions(**options).validated()


def test_the_app_flies_a_px4_like_sim_vehicle_anchored_where_it_armed(tmp_path):
    """A boot of 20 s (more than the old 15 s readiness timeout), EKF2-like errors and an origin offset of
    1.6 m down and 0.8 m across: the app waits for health with progress, arms, anchors the mission where
    the vehicle armed (not at the estimator's origin), settles through the noise and flies the mission.
    Before this, each of the three stopped the flight before offboard."""
    from test_mavsdk_vehicle import vehicle_process

    from flowdrone_app.app import FlightRequest, fly_sync

    mission = ["mission.calm_time_s=4", "mission.gust_time_s=0"]
    realism = [
        "--ready-after-s",
        "20",
        "--estimator",
        "px4-sitl",
        "--origin-offset-m",
        "0.8,0.5,-1.6",
        "--mast-url",
        "none",
    ]
    with vehicle_process(3, mission, realism, fast=False) as vehicle:
        req = FlightRequest(backend="mavsdk", url=vehicle.app_url, log_dir=tmp_path, daq="none")
        res = fly_sync(req, load_config([], mission))
    assert res.success, res.outcome
    kinds = [e["kind"] for e in res.vehicle_events]
    assert "waiting" in kinds[: kinds.index("action")]  # it said what it waited for
    assert "healthy" in kinds and "anchor" in kinds
    side = json.loads(res.log_path.with_suffix(".json").read_text())
    assert side["result"]["success"]
    from flowdrone_app.runtime.flight_log import read_log

    log = read_log(res.log_path)
    start = np.array([log["pos_enu_x_m"][0], log["pos_enu_y_m"][0], log["pos_enu_z_m"][0]])
    # at the hover point in the mission's frame, not 1.6 m off where the estimator's origin would put it
    assert np.linalg.norm(start - [0.0, 0.0, 1.0]) < 0.6, start
