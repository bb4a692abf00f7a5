"""The model of EKF2's estimate errors (core.estimate_errors): sizes, smoothness, delay, and nothing
drawn or changed where it is off."""

import math
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.core.estimate_errors import (
    EKF2_BRIDGE,
    BatchedEstimateErrors,
    EstimateErrors,
    EstimateErrorSpec,
    estimate_model,
)
from flowdrone_app.core.frames import quat_from_euler, quat_to_euler
from flowdrone_app.core.types import VehicleState

DT = 0.025


def _hover(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    quat = np.tile(quat_from_euler(0.0, 0.0, 0.4), (n, 1))
    return np.tile([0.0, 0.0, 1.0], (n, 1)), np.zeros((n, 3)), quat, np.zeros((n, 3))


def _errors_over(spec: EstimateErrorSpec, n: int, ticks: int, seed: int = 0) -> np.ndarray:
    """(ticks, n, 12): position, velocity, attitude (rad) and rate errors of n hovering vehicles."""
    rng = np.random.default_rng(seed)
    model = BatchedEstimateErrors(spec, n, DT)
    model.reset(np.ones(n, dtype=bool), rng)
    pos, vel, quat, rate = _hover(n)
    true_euler = np.array(quat_to_euler(quat[0]))
    out = np.empty((ticks, n, 12))
    for k in range(ticks):
        p, v, q, r = model.apply(pos, vel, quat, rate, rng)
        euler = np.array([quat_to_euler(qi) for qi in q])
        out[k] = np.column_stack([p - pos, v - vel, euler - true_euler, r - rate])
    return out


def test_off_draws_nothing_and_passes_the_truth_through():
    rng = np.random.default_rng(3)
    before = rng.bit_generator.state
    model = BatchedEstimateErrors(estimate_model("none"), 4, DT)
    model.reset(np.ones(4, dtype=bool), rng)
    truth = _hover(4)
    out = model.apply(*truth, rng)
    assert rng.bit_generator.state == before
    for a, b in zip(out, truth, strict=True):
        assert np.array_equal(a, b)


def test_the_offsets_hold_through_a_flight_and_differ_between_flights():
    spec = EstimateErrorSpec(pos_offset_m=(0.01, 0.13), att_offset_deg=(1.4, 1.3, 1.6))
    err = _errors_over(spec, 400, 40)
    assert np.allclose(err[0], err[-1])  # constant in a flight
    per_flight = err[0]
    assert np.std(per_flight[:, 2]) == pytest.approx(0.13, rel=0.15)
    assert np.std(per_flight[:, :2]) == pytest.approx(0.01, rel=0.15)
    roll_pitch_yaw_deg = np.degrees(np.std(per_flight[:, 6:9], axis=0))
    assert roll_pitch_yaw_deg == pytest.approx([1.4, 1.3, 1.6], rel=0.15)


def test_the_wander_has_its_size_and_correlation_time_and_is_smooth():
    spec = EstimateErrorSpec(pos_wander_m=(0.0, 0.08), pos_tau_s=(2.4, 6.0))
    err = _errors_over(spec, 200, 1200)[:, :, 2]  # 30 s of the vertical position error
    assert np.std(err) == pytest.approx(0.08, rel=0.15)
    # smooth: a tick's step is a small part of the spread (a plain OU process would jitter more)
    assert np.std(np.diff(err, axis=0)) < 0.02 * 0.08 * 2
    # correlation: after tau the autocorrelation is near 1/e (the low-pass stretches it a little)
    lag = round(6.0 / DT)
    rho = np.mean(err[:-lag] * err[lag:]) / np.mean(err * err)  # the mean is 0: not taken out
    assert 0.25 < rho < 0.55


def test_rate_noise_is_white_at_the_control_rate():
    spec = EstimateErrorSpec(rate_noise_deg_s=(0.4, 0.7, 0.2))
    err = _errors_over(spec, 100, 200)[:, :, 9:12]
    assert np.degrees(err.reshape(-1, 3).std(axis=0)) == pytest.approx([0.4, 0.7, 0.2], rel=0.1)
    e = err[:, :, 1]
    assert abs(np.mean(e[:-1] * e[1:]) / np.mean(e * e)) < 0.05


def test_the_delay_shows_the_state_a_fraction_of_a_tick_ago():
    spec = EstimateErrorSpec(delay_s=(0.01, 0.0))
    model = BatchedEstimateErrors(spec, 1, DT)
    rng = np.random.default_rng(0)
    model.reset(np.ones(1, dtype=bool), rng)
    quat, rate = np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3))
    first = model.apply(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.5]]), quat, rate, rng)
    assert np.allclose(first[0], [[0.0, 0.0, 1.0]])  # no earlier tick: no delay to show
    # moving east at 1 m/s, climbing at 0.5 m/s, the velocity stepping up by 0.2 m/s
    pos, vel, *_ = model.apply(
        np.array([[DT, 0.0, 1.0 + 0.5 * DT]]), np.array([[1.2, 0.0, 0.5]]), quat, rate, rng
    )
    assert pos[0] == pytest.approx([DT - 0.01, 0.0, 1.0 + 0.5 * DT])  # horizontal 10 ms behind, vertical not
    assert vel[0] == pytest.approx([1.2 - 0.2 * 0.01 / DT, 0.0, 0.5])


def test_a_reset_renews_only_the_vehicles_it_names():
    model = BatchedEstimateErrors(EKF2_BRIDGE, 3, DT)
    rng = np.random.default_rng(1)
    model.reset(np.ones(3, dtype=bool), rng)
    truth = _hover(3)
    before = model.apply(*truth, rng)[0]
    model.reset(np.array([False, True, False]), rng, scale=np.array([0.0]))
    part = model.apply(*truth, rng, mask=np.array([False, True, False]))
    assert part[0].shape == (1, 3) and np.allclose(part[0][0], truth[0][1])  # scale 0: the truth
    after = model.apply(*truth, rng)[0]
    assert np.allclose(after[[0, 2]], before[[0, 2]], atol=0.01)  # the others wander on from where they were


def test_one_flights_estimate_keeps_time_and_attitude_a_unit_quaternion():
    est = EstimateErrors(EKF2_BRIDGE, DT, np.random.default_rng(2))
    st = VehicleState(
        0.5, np.array([0.0, 0.0, 1.0]), np.zeros(3), quat_from_euler(0.1, 0.0, 1.0), np.zeros(3)
    )
    out = est.estimate(st)
    assert out.t_s == 0.5 and math.isclose(float(np.linalg.norm(out.quat_enu_flu)), 1.0, rel_tol=1e-12)
    assert not np.allclose(out.pos_enu_m, st.pos_enu_m)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"pos_offset_m": (math.nan, 0.1)},
        {"vel_wander_m_s": (-0.1, 0.0)},
        {"att_tau_s": (0.0, 1.0, 1.0)},
        {"delay_s": (0.2, 0.0)},
        {"rate_noise_deg_s": (math.inf, 0.0, 0.0)},
    ],
)
def test_bad_sizes_are_refused_naming_the_field(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        EstimateErrorSpec(**kwargs)


def test_bad_names_scales_and_ticks_are_refused():
    with pytest.raises(ValueError, match="ekf3"):
        estimate_model("ekf3")
    with pytest.raises(ValueError, match="scale"):
        estimate_model("ekf2", 10.0)
    with pytest.raises(ValueError, match="one control tick"):
        BatchedEstimateErrors(EstimateErrorSpec(delay_s=(0.05, 0.0)), 1, DT)
    with pytest.raises(ValueError, match="scale"):
        BatchedEstimateErrors(EKF2_BRIDGE, 2, DT).reset(
            np.ones(2, dtype=bool), np.random.default_rng(), np.array([1.0, -1.0])
        )


def test_a_lockstep_flight_on_the_estimate_is_judged_on_the_truth_it_keeps(tmp_path):
    """``--set sim.estimate_errors=ekf2``: the controller reads the estimate (the log holds it), the
    truth of every tick is kept beside the log, the campaign reader finds it, and the flight's truth
    metric is taken from it; the same flight without the model reads the truth, its metric the log's."""
    import asyncio

    from flowdrone_app.app import FlightRequest, fly
    from flowdrone_app.campaign.results import _true_positions
    from flowdrone_app.config import load_config
    from flowdrone_app.runtime.flight_log import read_log

    req = FlightRequest(
        log_dir=tmp_path / "est", controller="disturbance-observer", wind_source="truth", daq="none"
    )
    res = asyncio.run(fly(req, load_config(overrides=["sim.estimate_errors=ekf2"])))
    assert res.success and res.truth is not None and res.metrics_source == "estimate"
    kept = Path(res.truth["kept"])
    assert kept.is_file() and kept.name.endswith(".truth.npz")
    cols = read_log(Path(res.log_path))
    t = np.array(cols["t_s"], dtype=float)
    logged = np.column_stack([np.array(cols[f"pos_enu_{a}_m"], dtype=float) for a in "xyz"])
    true, trouble = _true_positions(Path(res.log_path), t)
    assert trouble is None and true is not None and true.shape == logged.shape
    gap = np.linalg.norm(logged - true, axis=1)
    assert 0.001 < np.median(gap) < 0.6  # the log is the estimate, not the truth
    assert res.truth["estimate_error_rms_enu_m"][2] > res.truth["estimate_error_rms_enu_m"][0]  # height worst
    assert 0.0 < res.truth["metrics"]["max_error_m"] < 0.5

    plain = asyncio.run(
        fly(
            FlightRequest(
                log_dir=tmp_path / "plain", controller="disturbance-observer", wind_source="truth", daq="none"
            ),
            load_config(),
        )
    )
    assert plain.truth is None and plain.metrics_source == "truth"
    assert not list((tmp_path / "plain").glob("*.truth.npz"))


def test_the_estimate_settings_are_checked():
    from flowdrone_app.config.loader import ConfigError
    from flowdrone_app.config import load_config

    for bad in ("sim.estimate_errors=ekf3", "sim.estimate_errors_scale=0", "sim.estimate_errors_scale=nan"):
        with pytest.raises(ConfigError, match="estimate_errors"):
            load_config(overrides=[bad])
    with pytest.raises(ConfigError, match="more than one tick at control_rate_hz 60"):
        load_config(
            overrides=["sim.estimate_errors=ekf2", "sim.control_rate_hz=60", "sim.physics_rate_hz=240"]
        )
    load_config(
        overrides=["sim.estimate_errors=ekf2-position", "sim.control_rate_hz=60", "sim.physics_rate_hz=240"]
    )


def test_training_reads_the_estimate_by_default_and_is_rewarded_on_the_truth():
    from sim.batched_env import BatchedHoverEnv
    from sim.scenario import Scenario

    assert Scenario().estimate_errors == "ekf2"
    env = BatchedHoverEnv("wind-unaware", 8, seed=4)
    obs = env.reset()
    truth_pos = env.sim.pos_enu_m - env.target
    assert not np.allclose(obs[:, :3], truth_pos, atol=1e-4)  # the policy sees the estimate ...
    _obs, reward, *_ = env.step(np.zeros((8, 4)))
    # ... and is rewarded on where the vehicle is, less the estimate's own position error (no action
    # changes it); the episode ends on the truth
    seen = env.sim.pos_enu_m + env.errors.position_error_m
    assert np.all(reward <= -np.linalg.norm(seen - env.target, axis=1) + 1e-9)
    assert np.allclose(env.last_distance_m, np.linalg.norm(env.sim.pos_enu_m - env.target, axis=1))
    assert not np.allclose(seen, env.sim.pos_enu_m)
    clean = BatchedHoverEnv("wind-unaware", 8, seed=4, scenario=Scenario(estimate_errors="none"))
    obs = clean.reset()
    assert np.allclose(obs[:, :3], clean.sim.pos_enu_m - clean.target, atol=1e-5)


def test_every_named_model_can_be_chosen_in_the_config_and_no_other():
    import typing

    from flowdrone_app.config.models import SimConfig
    from flowdrone_app.core.estimate_errors import ESTIMATE_MODELS

    assert set(typing.get_args(SimConfig.model_fields["estimate_errors"].annotation)) == set(ESTIMATE_MODELS)
    parts = [ESTIMATE_MODELS[n] for n in ESTIMATE_MODELS if n.startswith("ekf2-")]
    assert all(not p.is_none for p in parts) and ESTIMATE_MODELS["none"].is_none


def test_a_report_says_when_a_kept_truth_cannot_be_used(tmp_path):
    """A flight judged on its kept truth whose truth file is then damaged, or gone: the report uses the
    logged estimate and says so, naming the file and why."""
    import asyncio
    import shutil

    from flowdrone_app.app import FlightRequest, fly
    from flowdrone_app.campaign.results import load_flights
    from flowdrone_app.config import load_config

    flight_dir = tmp_path / "flights" / "disturbance-observer_d000_s00"
    flight_dir.mkdir(parents=True)
    req = FlightRequest(
        log_dir=flight_dir, controller="disturbance-observer", wind_source="truth", daq="none"
    )
    res = asyncio.run(fly(req, load_config(overrides=["sim.estimate_errors=ekf2"])))
    kept = Path(res.truth["kept"])
    good = load_flights(tmp_path)
    assert good.flights[0].positions == "truth" and not good.problems
    saved = kept.read_bytes()
    kept.write_bytes(saved[:100])  # cut short
    cut = load_flights(tmp_path)
    assert cut.flights[0].positions == "log"
    assert any(kept.name in p.why and "unreadable" in p.why and "estimate" in p.why for p in cut.problems)
    kept.unlink()
    gone = load_flights(tmp_path)
    assert gone.flights[0].positions == "log"
    assert any("not beside its log" in p.why for p in gone.problems)
    shutil.rmtree(tmp_path / "flights")
