"""The PX4 position/attitude controller port: open-loop properties and closed-loop behaviour."""

import math

import numpy as np
import pytest
from conftest import fly_closed_loop

from flowdrone_app.config import load_config
from flowdrone_app.config.builders import build_px4
from flowdrone_app.core.frames import quat_from_euler, tilt_rad
from flowdrone_app.core.px4_control import attitude_rate_setpoint, body_z_to_quat, limit_tilt
from flowdrone_app.core.types import PositionSetpoint, VehicleState


def _state(pos=(0.0, 0.0, 1.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0)):
    return VehicleState(
        t_s=0.0,
        pos_enu_m=np.array(pos, float),
        vel_enu_m_s=np.array(vel, float),
        quat_enu_flu=quat_from_euler(*euler),
        rate_flu_rad_s=np.zeros(3),
    )


SP = PositionSetpoint(np.array([0.0, 0.0, 1.0]))


def test_hover_at_setpoint_gives_weight_and_zero_rates(cfg):
    out = build_px4(cfg).step(_state(), SP, 0.025)
    assert out.thrust_n == pytest.approx(cfg.vehicle.mass_kg * 9.80665)
    assert np.allclose(out.rate_sp_flu_rad_s, 0.0, atol=1e-12)


def test_position_error_tilts_toward_the_setpoint(cfg):
    ctl = build_px4(cfg)
    out = ctl.step(_state(pos=(-0.5, 0.0, 1.0)), SP, 0.025)  # setpoint is to the East (+x)
    assert out.acc_sp_enu_m_s2[0] > 0
    assert out.rate_sp_flu_rad_s[1] > 0  # pitch nose-down in FLU (+y rate) accelerates forward (+x)
    out = ctl.step(_state(pos=(0.0, -0.5, 1.0)), SP, 0.025)  # setpoint to the North (+y)
    assert out.rate_sp_flu_rad_s[0] < 0  # roll right-wing-up about +x (FLU) tilts thrust toward +y


def test_yaw_error_commands_yaw_rate_toward_setpoint(cfg):
    out = build_px4(cfg).step(_state(euler=(0.0, 0.0, -0.3)), SP, 0.025)
    assert out.rate_sp_flu_rad_s[2] > 0
    # small-error yaw gain is MC_YAW_P despite the yaw weight
    assert out.rate_sp_flu_rad_s[2] == pytest.approx(cfg.controller.MC_YAW_P * 0.3, rel=0.05)


@pytest.mark.parametrize("max_tilt_deg", [10.0, 35.0, 50.0])
def test_limit_tilt(max_tilt_deg):
    bz = np.array([1.0, 1.0, 0.2])
    bz = tuple(bz / np.linalg.norm(bz))
    limited = limit_tilt(bz, math.radians(max_tilt_deg))
    assert math.degrees(math.acos(limited[2])) == pytest.approx(max_tilt_deg)
    assert limited[0] == pytest.approx(limited[1])  # direction kept


def test_huge_position_error_never_exceeds_tilt_limit(cfg):
    ctl = build_px4(cfg)
    out = ctl.step(_state(pos=(-50.0, 30.0, 1.0)), SP, 0.025)
    assert math.degrees(tilt_rad(out.quat_sp_enu_flu)) <= cfg.controller.MPC_TILTMAX_AIR + 1e-6
    assert out.thrust_n <= ctl.thr_max_n + 1e-9


def test_attitude_control_is_tilt_first_and_zero_at_setpoint():
    q = quat_from_euler(0.1, 0.0, 0.0)
    gain = (6.5, 6.5, 2.8)
    assert np.allclose(attitude_rate_setpoint(tuple(q), tuple(q), gain, 0.4), 0.0, atol=1e-12)
    rate = attitude_rate_setpoint(tuple(quat_from_euler(0.0, 0.0, 0.0)), tuple(q), gain, 0.4)
    assert rate[0] == pytest.approx(6.5 * 0.1, rel=0.01) and abs(rate[2]) < 1e-9
    q_sp = body_z_to_quat((0.0, 0.0, 1.0), 1.0)
    assert np.allclose(q_sp, quat_from_euler(0.0, 0.0, 1.0))


def test_vertical_integrator_does_not_wind_up_when_thrust_saturates(cfg):
    # the integrator alone: PX4's hover-thrust estimator would read this impossible state (full thrust,
    # no acceleration) as a heavier vehicle and move the integrator through updateHoverThrust
    ctl = build_px4(load_config(overrides=["controller.MPC_USE_HTE=false"]))
    far_below = _state(pos=(0.0, 0.0, -100.0))
    for _ in range(400):
        out = ctl.step(far_below, SP, 0.025)
    assert out.thrust_n == pytest.approx(ctl.thr_max_n)
    assert abs(ctl.vel_int[2]) < 1e-6


def test_horizontal_integrator_is_bounded_by_tracking_anti_windup(cfg):
    ctl = build_px4(cfg)
    for _ in range(2000):
        ctl.step(_state(pos=(-100.0, 0.0, 1.0)), SP, 0.025)
    # without anti-windup it would be 0.4 * 12 m/s * 50 s = 240 m/s^2
    assert abs(ctl.vel_int[0]) < 30.0


def test_settles_within_5cm_in_5s_from_the_papers_random_initial_states(cfg):
    rng = np.random.default_rng(2)
    for _ in range(6):
        pos = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.3, 0.3, 3)
        euler = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-0.3, 0.3))
        _t, _p, tilts, final = fly_closed_loop(cfg, pos=pos, quat=quat_from_euler(*euler), seconds=5.0)
        err = np.linalg.norm(final.pos_enu_m - [0.0, 0.0, 1.0])
        assert err < 0.05, f"start {pos}, {euler}: still {err:.3f} m off after 5 s"
        assert math.degrees(tilts.max()) <= cfg.controller.MPC_TILTMAX_AIR


def test_tilt_limit_holds_in_closed_loop_from_far_away(cfg):
    _t, _p, tilts, _f = fly_closed_loop(cfg, pos=(-8.0, 6.0, 1.0), seconds=4.0)
    assert math.degrees(tilts.max()) <= cfg.controller.MPC_TILTMAX_AIR + 2.0  # +2 deg: rate-loop overshoot


def test_the_paper_profile_applies_the_velocity_gains_as_newtons():
    """The authors' port (bobzwik's Quadcopter_SimCon, ``xy_vel_control``): thrust_xy = P e - D v' + ... in
    newtons, so the same gain values are 1/mass as stiff as PX4 v1.15's accelerations."""
    import numpy as np

    from flowdrone_app.config.builders import build_px4
    from flowdrone_app.config import load_config
    from flowdrone_app.core.types import PositionSetpoint, VehicleState

    state = VehicleState(
        0.0, np.array([0.0, 0.0, 1.0]), np.array([0.4, -0.2, 0.0]), np.array([1.0, 0, 0, 0]), np.zeros(3)
    )
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    acc = {}
    for profile in ("px4", "paper"):
        cfg = load_config([], [f"controller.profile={profile}"])
        acc[profile] = build_px4(cfg).step(state, sp, 0.025).acc_sp_enu_m_s2
    mass = load_config().vehicle.mass_kg
    assert acc["px4"][:2] == pytest.approx(-1.8 * np.array([0.4, -0.2]))  # MPC_XY_VEL_P_ACC e, PX4's
    assert acc["paper"][:2] == pytest.approx(acc["px4"][:2] / mass)
