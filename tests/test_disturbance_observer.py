"""The disturbance observer (core.disturbance_observer) and the controllers built on it: physical checks
in the simulator (a constant push, a wrong mass, weak rotors), its bounds and its restart on bad input."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import load_config
from flowdrone_app.config.builders import build_px4
from flowdrone_app.core.disturbance_observer import GRAVITY_M_S2, DisturbanceObserver, ObserverGains
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.types import VehicleState

DT = 0.025


def _state(t, vel, euler=(0.0, 0.0, 0.0)):
    return VehicleState(t, np.zeros(3), np.asarray(vel, float), quat_from_euler(*euler), np.zeros(3))


def _observer(**gains) -> DisturbanceObserver:
    return DisturbanceObserver(mass_kg=2.0, dt_s=DT, motor_time_constant_s=0.02, gains=ObserverGains(**gains))


def test_it_reads_a_constant_push_from_the_acceleration_it_causes():
    """Level, thrust = weight, an external 1 N pushing +x on 2 kg: d -> (0.5, 0, 0) m/s^2."""
    obs = _observer()
    v = np.zeros(3)
    for k in range(200):
        obs.update(_state(k * DT, v), 2.0 * GRAVITY_M_S2)
        v = v + DT * np.array([0.5, 0.0, 0.0])
    assert obs.estimate == pytest.approx([0.5, 0.0, 0.0], abs=1e-6)
    assert obs.feedforward() == pytest.approx([-0.5, 0.0, 0.0], abs=1e-6)


def test_told_a_lighter_vehicle_it_measures_the_push_per_true_kilogram():
    """The same thrust lifts 1.6 kg instead of 2: told kappa = 1.25 (what PX4's hover-thrust estimate
    implies) or not, the observer measures a horizontal push per true kilogram (level: no thrust along
    it) and, on the nominal model vertically, the lift left over as a vertical force whatever kappa: PX4's
    updateHoverThrust keeps the thrust of a setpoint that includes its feedforward."""
    thrust = 1.6 * GRAVITY_M_S2  # what holds the true 1.6 kg up
    for kappa, expected in ((1.25, [0.4, 0.0, 0.2 * GRAVITY_M_S2]), (1.0, [0.4, 0.0, 0.2 * GRAVITY_M_S2])):
        obs = _observer()
        v = np.zeros(3)
        for k in range(800):
            obs.update(_state(k * DT, v), thrust, None, kappa)
            v = v + DT * np.array([0.4, 0.0, 0.0])  # 0.64 N on 1.6 kg
        assert obs.estimate == pytest.approx(expected, abs=1e-6), kappa


def test_the_estimate_is_bounded_and_bad_input_restarts_it():
    obs = _observer(max_accel_m_s2=3.0)
    v = np.zeros(3)
    for k in range(100):
        obs.update(_state(k * DT, v), 2.0 * GRAVITY_M_S2)
        v = v + DT * np.array([50.0, 0.0, 0.0])  # no wind does this
    assert float(np.linalg.norm(obs.estimate)) == pytest.approx(3.0)
    obs.update(_state(3.0, [math.nan, 0.0, 0.0]), 2.0 * GRAVITY_M_S2)
    assert obs.estimate.tolist() == [0.0, 0.0, 0.0]
    obs.update(_state(3.1, [0.0, 0.0, 0.0]), math.inf)
    assert np.isfinite(obs.estimate).all()
    obs.update(_state(3.2, [0.0, 0.0, 0.0]), 2.0 * GRAVITY_M_S2, None, math.nan)  # a NaN kappa restarts it
    assert obs.estimate.tolist() == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    "gains",
    [{"cutoff_hz": 0.0}, {"cutoff_hz": math.nan}, {"max_accel_m_s2": -1.0}, {"max_accel_m_s2": 100.0}],
)
def test_gains_out_of_range_are_refused(gains):
    with pytest.raises(ValueError):
        ObserverGains(**gains)


def test_observer_settings_are_checked_like_every_other_number():
    from flowdrone_app.config.loader import ConfigError

    for bad in (
        "controller.observer.cutoff_hz=nan",
        "controller.observer.cutoff_hz=100",
        "controller.observer.max_accel_m_s2=0",
        "controller.observer.kappa_cutoff_hz=0.5",  # gone: PX4's hover-thrust estimator gives kappa
    ):
        with pytest.raises(ConfigError, match=r"controller\.observer"):
            load_config(overrides=[bad])


def _max_error(controller: str, tmp_path, *overrides: str) -> float:
    cfg = load_config(overrides=list(overrides))
    res = asyncio.run(fly(FlightRequest(controller=controller, seed=1, log_dir=tmp_path, daq="none"), cfg))
    assert res.success, res.outcome
    return res.metrics.max_error_m


@pytest.mark.parametrize(
    "mismatch",
    [(), ("sim.drag_scale=1.3",), ("sim.mass_scale=0.8",), ("sim.mass_scale=1.2", "sim.thrust_scale=0.9")],
)
def test_it_rejects_the_gust_better_than_px4_alone_whatever_the_airframe(tmp_path, mismatch):
    """Closed loop, no wind sensor: the mission's 5 m/s gust on a vehicle the controllers do not know."""
    base = _max_error("baseline", tmp_path, *mismatch)
    dob = _max_error("disturbance-observer", tmp_path, *mismatch)
    assert dob < 0.3 * base, (mismatch, dob, base)


def test_hover_thrust_updates_without_a_bump(cfg):
    """PX4's updateHoverThrust: the vertical integrator absorbs the change, so the last acceleration
    setpoint gives the same thrust under the new hover thrust."""
    from flowdrone_app.core.types import PositionSetpoint

    b = build_px4(load_config(overrides=["controller.MPC_USE_HTE=false"]))
    sp = PositionSetpoint(np.array([0.5, 0.0, 1.2]))
    for k in range(5):
        out = b.step(_state(k * DT, [0.1, 0.0, 0.3 - 0.05 * k]), sp, DT)
    acc = out.acc_sp_enu_m_s2.tolist()
    thrust_before = b.thrust_vector(tuple(acc))
    int_before = b.vel_int[2]
    b.update_hover_thrust(0.8 * b.nominal_hover_thrust_norm)
    absorbed = (acc[0], acc[1], acc[2] + b.vel_int[2] - int_before)  # the same setpoint, integrator moved
    assert b.thrust_vector(absorbed) == pytest.approx(thrust_before, rel=1e-12)
    assert b.hover_thrust_norm == pytest.approx(0.8 * b.nominal_hover_thrust_norm)
    b.update_hover_thrust(math.nan)  # ignored
    assert b.hover_thrust_norm == pytest.approx(0.8 * b.nominal_hover_thrust_norm)
    # PositionControl::setHoverThrust bounds it to [HOVER_THRUST_MIN, HOVER_THRUST_MAX] = [0.05, 0.9]
    for asked, flown in ((1.5, 0.9), (0.95, 0.9), (0.01, 0.05), (-1.0, 0.05)):
        b.update_hover_thrust(asked)
        assert b.hover_thrust_norm == pytest.approx(flown), asked
    b.reset()
    assert b.hover_thrust_norm == b.nominal_hover_thrust_norm


def test_a_heavier_vehicle_neither_sags_nor_drops_when_px4s_estimate_takes_over(tmp_path):
    """Mass x1.3, closed loop: the observer carries the missing weight within ticks (the baseline, on
    PX4's integrator alone, sags ~0.45 m), and when PX4's hover-thrust estimate becomes valid (~2.4 s)
    nothing drops: the observer's vertical axis keeps the nominal model, so PX4's bumpless
    updateHoverThrust is not undone by the feedforward (it was: a 0.43 m drop)."""
    from pathlib import Path

    from flowdrone_app.runtime.flight_log import read_log

    cfg = load_config(overrides=["sim.mass_scale=1.3"])
    for controller in ("disturbance-observer", "wind-model-observer"):
        res = asyncio.run(
            fly(FlightRequest(controller=controller, seed=0, log_dir=tmp_path, daq="none"), cfg)
        )
        assert res.success, res.outcome
        log = read_log(Path(res.log_path))
        z, hover = np.asarray(log["pos_enu_z_m"]), np.asarray(log["px4_hover_thrust"])
        assert hover[-1] == pytest.approx(1.3 * cfg.vehicle.hover_thrust, rel=0.03)  # PX4's took over
        assert z.min() > 0.95, (controller, z.min())


def test_handing_back_moves_the_observers_share_of_the_weight_into_px4s_integrator(cfg):
    """Leaving the envelope stops the feedforward; what it carried of the weight goes to PX4's vertical
    integrator on that tick, so the baseline's first thrust is the observer's last (no drop)."""
    from flowdrone_app.config.builders import build_observer
    from flowdrone_app.core.controllers import DisturbanceObserverController
    from flowdrone_app.core.types import PositionSetpoint, WindEstimate

    ctl = DisturbanceObserverController(build_px4(cfg), build_observer(cfg))
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    wind = WindEstimate(0.0, np.zeros(3), np.zeros(3), False, "none", "no sensor")
    v = np.zeros(3)
    out = None
    for k in range(120):  # a vehicle 30 % heavier: the same thrust accelerates it less
        st = VehicleState(k * DT, np.array([0.0, 0.0, 1.0]), v.copy(), quat_from_euler(0, 0, 0), np.zeros(3))
        out = ctl.step(st, sp, wind, DT)
        v = v + DT * np.array([0.0, 0.0, out.command.thrust_n / (1.3 * cfg.vehicle.mass_kg) - GRAVITY_M_S2])
    assert out is not None and ctl.observer.feedforward()[2] > 2.0  # it carries ~0.3 g
    ctl.hand_back("FDE_TILT")
    st = VehicleState(120 * DT, np.array([0.0, 0.0, 1.0]), v.copy(), quat_from_euler(0, 0, 0), np.zeros(3))
    after = ctl.step(st, sp, wind, DT)
    assert after.in_charge == "baseline"
    assert after.command.thrust_n == pytest.approx(out.command.thrust_n, rel=0.03)
