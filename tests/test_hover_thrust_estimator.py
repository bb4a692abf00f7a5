"""PX4's hover-thrust estimator, ported (core.hover_thrust_estimator): against PX4 v1.15's compiled C++,
against PX4's own unit tests, its module logic (validity, gating by dt, noise scaling, bounds), its batched
twin, and in closed loop in the port of PX4's position controller.

PX4's sources, v1.15.2 (4817c0618a), src/modules/mc_hover_thrust_estimator/:
* zero_order_hover_thrust_ekf.cpp / .hpp: the filter. ``tests/data/hte_golden.json`` holds its outputs,
  step by step, for fixed input sequences: the file compiled as PX4 ships it (float32) and run on them.
* zero_order_hover_thrust_ekf_test.cpp: PX4's own scenarios and tolerances, repeated here (its noise is
  drawn from another generator: the tolerances are what is compared);
* MulticopterHoverThrustEstimator.cpp: the module around it (``HoverThrustEstimator``);
* mc_pos_control/PositionControl/PositionControl.hpp: ``setHoverThrust``'s [0.05, 0.9].
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.config import load_config
from flowdrone_app.config.builders import build_batched_px4, build_px4
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.hover_thrust_estimator import (
    GRAVITY_M_S2,
    HoverThrustEstimator,
    HteParams,
    ZeroOrderHoverThrustEkf,
    hover_thrust_bounds,
    measurement_noise_scale,
)
from flowdrone_app.core.hover_thrust_estimator_batched import BatchedHoverThrustEstimator
from flowdrone_app.core.types import PositionSetpoint, VehicleState

GOLDEN = Path(__file__).parent / "data" / "hte_golden.json"
G = GRAVITY_M_S2


def _golden_cases():
    return json.loads(GOLDEN.read_text())["cases"]


@pytest.mark.parametrize("case", _golden_cases(), ids=lambda c: c["name"])
def test_the_filter_is_px4s_compiled_filter_step_for_step(case):
    ekf = ZeroOrderHoverThrustEkf()
    ekf.set_hover_thrust(case["reset"][0])
    ekf.set_hover_thrust_std_dev(case["reset"][1])
    ekf.reset_accel_noise()
    if case["params"]:
        noise, gate, lo, hi = case["params"]
        ekf.set_process_noise_std_dev(noise)
        ekf.gate_size, ekf.hover_thr_min, ekf.hover_thr_max = gate, lo, hi
    checked = 0
    for i, (dt, acc, thrust, scale) in enumerate(case["steps"]):
        ekf.predict(dt)
        ekf.set_measurement_noise_scale(scale)
        ekf.fuse_acc_z(acc, thrust)
        want = case["expected"].get(str(i))
        if want is None:
            continue
        got = (ekf.hover_thr, ekf.state_var, ekf.innov, ekf.innov_var, ekf.innov_test_ratio, ekf.acc_var)
        # PX4 computes in float32: ~1e-6 relative per value; the innovation is a small difference
        for name, g, w, rel, abs_ in zip(
            ("hover_thr", "state_var", "innov", "innov_var", "innov_test_ratio", "acc_var"),
            got,
            want,
            (2e-5, 2e-5, 1e-3, 2e-5, 1e-3, 2e-5),
            (1e-7, 1e-12, 2e-4, 1e-6, 2e-5, 1e-6),
            strict=True,
        ):
            assert g == pytest.approx(w, rel=rel, abs=abs_), (case["name"], i, name)
        checked += 1
    assert checked >= len(case["steps"]) // 4


def test_the_golden_sequences_take_every_branch_of_the_filter():
    """Fused, gated out, gated out with the variance bumped, and held at a bound: all in the sequences."""
    seen = set()
    for case in _golden_cases():
        ekf = ZeroOrderHoverThrustEkf()
        ekf.set_hover_thrust(case["reset"][0])
        ekf.set_hover_thrust_std_dev(case["reset"][1])
        if case["params"]:
            noise, gate, lo, hi = case["params"]
            ekf.set_process_noise_std_dev(noise)
            ekf.gate_size, ekf.hover_thr_min, ekf.hover_thr_max = gate, lo, hi
        for dt, acc, thrust, scale in case["steps"]:
            ekf.predict(dt)
            ekf.set_measurement_noise_scale(scale)
            bump = abs(ekf.signed_innov_test_ratio_lpf) > 0.2
            ekf.fuse_acc_z(acc, thrust)
            if ekf.innov_test_ratio < 1.0:
                seen.add("fused")
            else:
                seen.add("bumped" if bump else "rejected")
            if ekf.hover_thr in (ekf.hover_thr_min, ekf.hover_thr_max):
                seen.add("bound")
    assert seen == {"fused", "rejected", "bumped", "bound"}


def _run(ekf, rng, hover_true, thrust, time_s, accel_noise=0.0, thr_noise=0.0, dt=0.02):
    t = 0.0
    while t <= time_s:  # PX4's loop: for (t = 0; t <= time; t += dt)
        ekf.predict(dt)
        noisy_thrust = thrust + thr_noise * rng.standard_normal()
        accel = G * thrust / hover_true - G + accel_noise * rng.standard_normal()
        ekf.fuse_acc_z(accel, noisy_thrust)
        t += dt
    return ekf


# zero_order_hover_thrust_ekf_test.cpp: (hover true, thrust, time, accel noise, thrust noise), then
# EXPECT_NEAR(hover thrust), EXPECT_NEAR(variance, 0, 1e-3), EXPECT_NEAR(accel noise variance)
PX4_UNIT_TESTS = {
    "testStaticCase": ([(0.5, 0.5, 2.0, 0.0, 0.0)], 1e-4, (1.0, 1.0)),
    "testStaticConvergence": ([(0.72, 0.72, 2.0, 0.0, 0.0)], 1e-2, (1.0, 1.0)),
    "testStaticConvergenceWithNoise": ([(0.72, 0.72, 10.0, 3.0, 0.0)], 5e-2, (9.0, 0.2 * 9.0)),
    "testLargeAccelNoiseAndBias": ([(0.72, 0.4, 15.0, 7.0, 0.0)], 7e-2, (49.0, 0.2 * 49.0)),
    "testThrustAndAccelNoise": ([(0.6, 0.72, 15.0, 2.0, 0.01)], 5e-2, (4.0, 0.4 * 4.0)),
    "testHoverThrustJump": (
        [(0.8, 0.8, 10.0, 2.0, 0.01), (0.3, 0.3, 10.0, 2.0, 0.01)],
        5e-2,
        (4.0, 2.0 * 4.0),
    ),
}


@pytest.mark.parametrize("name", list(PX4_UNIT_TESTS))
def test_px4s_own_unit_tests_pass_on_the_port(name):
    """Each of PX4's scenarios with its tolerances, on the mean of 8 noise draws. PX4's jump test is at
    the edge of its own tolerance: with PX4's generator (std::default_random_engine) its seed 42 ends at
    0.341 against 0.3 -+ 0.05, seeds 1-5 at 0.330-0.352 (the C++ run here); the port, on 12 draws of
    numpy's, 0.324-0.359, mean 0.341: one draw alone fails as often as PX4's own would."""
    segments, ht_tol, (noise_var, noise_tol) = PX4_UNIT_TESTS[name]
    ends = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        ekf = ZeroOrderHoverThrustEkf()
        for hover_true, thrust, time_s, acc_noise, thr_noise in segments:
            _run(ekf, rng, hover_true, thrust, time_s, acc_noise, thr_noise)
        ends.append((ekf.hover_thr, ekf.state_var, ekf.acc_var))
        assert ekf.state_var == pytest.approx(0.0, abs=1e-3)
    hover, _var, acc_var = np.mean(ends, axis=0)
    assert hover == pytest.approx(segments[-1][0], abs=ht_tol)
    assert acc_var == pytest.approx(noise_var, abs=noise_tol)


def test_its_bounds_and_noise_scale_are_px4s():
    assert hover_thrust_bounds(0.5, 0.2) == pytest.approx((0.3, 0.7))
    assert hover_thrust_bounds(0.1, 0.2) == pytest.approx((0.0, 0.3))  # min within [0, 0.8]
    assert hover_thrust_bounds(0.85, 0.2) == pytest.approx((0.65, 0.9))  # max within [0.2, 0.9]
    p = HteParams()
    assert measurement_noise_scale(p, (1.0, 1.0, 0.5)) == 1.0  # below both thresholds
    assert measurement_noise_scale(p, (0.0, 0.0, -3.5)) == pytest.approx(2.5)  # |vz| 3.5 > 2: 1 + 1.5
    assert measurement_noise_scale(p, (12.0, 0.0, 0.0)) == pytest.approx(3.0)  # 12 > 10: 1 + 2
    assert measurement_noise_scale(p, (math.nan, 0.0, 0.0)) == 1.0  # fmaxf: a NaN loses
    ekf = ZeroOrderHoverThrustEkf()
    ekf.set_hover_thrust(0.95)
    assert ekf.hover_thr == 0.9  # setHoverThrust: [0.1, 0.9]


def _hover(hte, hover_true, ticks, dt=0.025, thrust=None, start=0):
    """Ticks of a vehicle holding its height: the thrust is its hover thrust, no acceleration."""
    out = []
    for _ in range(start, start + ticks):
        out.append(hte.update(dt, 0.0, hover_true if thrust is None else thrust, (0.0, 0.0, 0.0)))
    return out


def test_the_estimate_is_valid_after_two_seconds_of_confidence_and_invalid_at_once():
    hte = HoverThrustEstimator(HteParams(), 0.5)
    out = _hover(hte, 0.6, 400)  # a vehicle 20 % heavier
    first = next(k for k, h in enumerate(out) if h is not None)
    # the variance falls below 0.001 within a few ticks; then 2 s (80 ticks) of hysteresis
    assert 80 <= first <= 80 + 40, first
    assert out[-1] == pytest.approx(0.6, abs=2e-3)
    assert hte.valid
    assert hte.update(0.0005, 0.0, 0.6, (0.0, 0.0, 0.0)) is None and not hte.valid  # dt too short
    assert hte.update(0.025, math.nan, 0.6, (0.0, 0.0, 0.0)) is None  # no acceleration
    again = _hover(hte, 0.6, 100)
    assert again[70] is None and again[-1] is not None  # 2 s again before it is trusted
    hte.reset()
    assert not hte.valid and hte.hover_thrust_norm == 0.5


def test_it_stays_within_mpc_thr_hover_plus_minus_its_range():
    hte = HoverThrustEstimator(HteParams(HTE_THR_RANGE=0.1), 0.5)
    out = _hover(hte, 0.8, 600)  # a vehicle that would need 0.8: held at 0.6
    assert out[-1] == pytest.approx(0.6)


@pytest.mark.parametrize(
    "field, value",
    [("HTE_HT_NOISE", 0.0), ("HTE_ACC_GATE", 0.5), ("HTE_THR_RANGE", 0.5), ("HTE_VZ_THR", math.nan)],
)
def test_its_parameters_are_px4s_ranges(field, value):
    with pytest.raises(ValueError, match=field):
        HteParams(**{field: value})
    with pytest.raises(ConfigError, match=field):
        load_config(overrides=[f"controller.{field}={value}"])


def test_the_batched_twin_is_the_estimator_vehicle_by_vehicle():
    rng = np.random.default_rng(11)
    n, ticks = 6, 500
    params = HteParams()
    batched = BatchedHoverThrustEstimator(n, params, 0.5)
    scalars = [HoverThrustEstimator(params, 0.5) for _ in range(n)]
    hover_true = rng.uniform(0.35, 0.68, n)
    for k in range(ticks):
        thrust = hover_true * (1.0 + 0.05 * np.sin(k / 9.0 + np.arange(n)))
        acc = G * thrust / hover_true - G + rng.normal(0.0, 1.5, n)
        vel = rng.normal(0.0, 2.5, (n, 3))
        active = np.ones(n, dtype=bool)
        active[k % n] = k % 17 != 0  # now and then a vehicle without a measurement
        if k == 250:
            batched.reset(np.arange(n) == 2)
            scalars[2].reset()
        dt = 0.0005 if k == 300 else 0.025  # one step PX4 would not fuse
        got = batched.update(dt, acc, thrust, vel, active=active)
        for i, hte in enumerate(scalars):
            if not active[i]:
                assert math.isnan(got[i])
                continue
            want = hte.update(dt, float(acc[i]), float(thrust[i]), tuple(vel[i]))
            assert batched.valid[i] == hte.valid, (k, i)
            assert batched.hover_thr[i] == pytest.approx(hte.hover_thrust_norm, rel=1e-12), (k, i)
            assert batched.acc_var[i] == pytest.approx(hte.ekf.acc_var, rel=1e-12), (k, i)
            if want is None:
                assert math.isnan(got[i])
            else:
                assert got[i] == pytest.approx(want, rel=1e-12)
    assert batched.valid.any()


def _state(t, pos, vel, euler=(0.0, 0.0, 0.0)):
    return VehicleState(
        t, np.asarray(pos, float), np.asarray(vel, float), quat_from_euler(*euler), np.zeros(3)
    )


def test_in_the_port_a_heavier_vehicle_gets_its_hover_thrust_and_the_twin_agrees(cfg):
    """The port's loop on a point mass 25 % heavier than its model: PX4's estimate finds the hover thrust
    that carries it, bumplessly, and the batched port follows it to the last bits."""
    px4, batched = build_px4(cfg), build_batched_px4(cfg, 1)
    nominal = px4.nominal_hover_thrust_norm
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    dt, mass_true = 0.025, 1.25 * cfg.vehicle.mass_kg
    pos, vel = np.array([0.02, -0.01, 0.95]), np.zeros(3)
    jumps = []
    for k in range(400):
        st = _state(k * dt, pos, vel)
        before = px4.hover_thrust_norm
        out = px4.step(st, sp, dt)
        out_b = batched.step(pos[None], vel[None], st.quat_enu_flu[None], sp.pos_enu_m, 0.0, dt)
        assert out_b.thrust_n[0] == pytest.approx(out.thrust_n, rel=1e-12), k
        assert batched.hover_thrust_n[0] == pytest.approx(px4.hover_thrust_n, rel=1e-12), k
        jumps.append(abs(px4.hover_thrust_norm - before))
        acc = np.array(out.acc_sp_enu_m_s2) * 0.0
        acc[2] = out.thrust_n / mass_true - G  # level: the thrust is vertical
        vel = vel + dt * acc
        pos = pos + dt * vel
    assert px4.hte is not None and px4.hte.valid
    assert px4.hover_thrust_norm == pytest.approx(1.25 * nominal, rel=0.02)
    assert px4.kappa == pytest.approx(1 / 1.25, rel=0.02)
    assert abs(pos[2] - 1.0) < 0.01  # held its height through the change


def test_switched_off_the_hover_thrust_stays_mpc_thr_hover(cfg):
    off = load_config(overrides=["controller.MPC_USE_HTE=false"])
    px4 = build_px4(off)
    assert px4.hte is None
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    for k in range(200):
        px4.step(_state(k * 0.025, (0.0, 0.0, 0.9), (0.0, 0.0, 0.0)), sp, 0.025)
    assert px4.hover_thrust_norm == px4.nominal_hover_thrust_norm and px4.kappa == 1.0


def test_a_heavier_vehicle_in_the_simulator_flies_on_px4s_estimate(tmp_path):
    """Closed loop in pybullet, mass x1.3: every controller's PX4 ends the flight on a hover thrust that
    carries the true weight (the log's hover-thrust column) and holds its height."""
    from flowdrone_app.app import FlightRequest, fly
    from flowdrone_app.runtime.flight_log import read_log

    cfg = load_config(overrides=["sim.mass_scale=1.3"])
    res = asyncio.run(fly(FlightRequest(controller="baseline", seed=2, log_dir=tmp_path, daq="none"), cfg))
    assert res.success, res.outcome
    log = read_log(res.log_path)
    hover = np.asarray(log["px4_hover_thrust"], dtype=float)
    assert hover[0] == pytest.approx(cfg.vehicle.hover_thrust, rel=1e-6)
    assert hover[-1] == pytest.approx(1.3 * cfg.vehicle.hover_thrust, rel=0.03)
