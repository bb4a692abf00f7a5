"""Physical checks of the simulator: free fall, hover, drag, motors, mixer, rate loop."""

import math

import numpy as np
import pytest

from flowdrone_app.config import load_config
from sim.aero import DragModel
from sim.build import build_quadrotor, drag_model
from sim.px4_onboard import OnboardCommand, mix
from sim.quadrotor import GRAVITY_M_S2
from sim.wind import ConstantWind


def test_free_fall_is_g_without_hidden_damping():
    cfg = load_config(overrides=["vehicle.min_rpm=0", "sim.drag=false"])
    with build_quadrotor(cfg) as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 20.0]), rotors_at_hover=False)
        sim.set_command(OnboardCommand((0.0, 0.0, 0.0), 0.0))
        sim.step(240)  # 1 s
        st = sim.state()
    assert st.vel_enu_m_s[2] == pytest.approx(-GRAVITY_M_S2, abs=0.02)
    assert st.pos_enu_m[2] == pytest.approx(20.0 - 0.5 * GRAVITY_M_S2, abs=0.05)
    assert np.allclose(st.vel_enu_m_s[:2], 0.0, atol=1e-9)


def test_hover_equilibrium_at_hover_thrust(cfg):
    with build_quadrotor(cfg) as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 1.0]))
        sim.set_command(OnboardCommand((0.0, 0.0, 0.0), sim.hover_thrust_norm))
        sim.step(240)
        st = sim.state()
    assert np.linalg.norm(st.pos_enu_m - [0.0, 0.0, 1.0]) < 0.005
    assert np.linalg.norm(st.vel_enu_m_s) < 0.01
    assert sim.hover_thrust_norm == pytest.approx(cfg.vehicle.hover_thrust)


@pytest.mark.parametrize(
    "v", [np.array([3.0, 0.0, 0.0]), np.array([-1.0, 2.0, 0.5]), np.array([0.0, 0.0, -4.0])]
)
def test_drag_is_along_relative_air_and_quadratic(cfg, v):
    bluff = DragModel.from_params(**{**cfg.vehicle.aero.model_dump(), "induced_drag": False})
    f1 = np.array(bluff.force_body_n(v, 2800.0))
    f2 = np.array(bluff.force_body_n(2 * v, 2800.0))
    # along the relative air velocity (so opposite to the vehicle's motion through the air)
    assert np.allclose(np.cross(f1, v), 0.0, atol=1e-12) and f1 @ v > 0
    assert np.allclose(f2, 4 * f1)  # grows with the square of the speed
    full = drag_model(cfg.vehicle)
    f_ind = np.array(full.force_body_n(v, 2800.0)) - f1
    assert f_ind[2] == 0.0  # induced drag acts in the rotor plane only
    assert np.allclose(np.array(full.force_body_n(v, 0.0)), f1)  # and vanishes with the rotors stopped
    assert f_ind @ v >= 0


def test_drag_pushes_the_hovering_vehicle_downwind(cfg):
    with build_quadrotor(cfg, wind=ConstantWind((5.0, 0.0, 0.0))) as sim:
        sim.reset()
        sim.set_command(OnboardCommand((0.0, 0.0, 0.0), sim.hover_thrust_norm))
        sim.step(24)
        st = sim.state()
    assert st.vel_enu_m_s[0] > 0.05 and abs(st.vel_enu_m_s[1]) < 1e-3
    expected_acc = np.array(
        drag_model(cfg.vehicle).force_body_n((5.0, 0.0, 0.0), float(sim.omega_rad_s.sum()))
    )
    assert st.vel_enu_m_s[0] / 0.1 == pytest.approx(expected_acc[0] / cfg.vehicle.mass_kg, rel=0.1)


def test_motor_saturation(cfg):
    with build_quadrotor(cfg) as sim:
        sim.reset()
        sim.set_command(OnboardCommand((5.0, 0.0, 0.0), 1.5))
        sim.step(120)
        assert (sim.omega_rad_s <= cfg.vehicle.max_omega_rad_s + 1e-9).all()
        assert (sim.omega_rad_s >= cfg.vehicle.min_omega_rad_s - 1e-9).all()
        assert sim.omega_rad_s.max() == pytest.approx(cfg.vehicle.max_omega_rad_s, rel=1e-3)


def test_motor_first_order_response(cfg):
    with build_quadrotor(cfg) as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 50.0]))
        w0 = sim.omega_rad_s[0]
        sim.set_command(OnboardCommand((0.0, 0.0, 0.0), 1.0))
        n = round(cfg.vehicle.motor_time_constant_s * cfg.sim.physics_rate_hz)
        sim.step(n)  # one time constant: 63 % of the way
        frac = (sim.omega_rad_s[0] - w0) / (cfg.vehicle.max_omega_rad_s - w0)
    assert frac == pytest.approx(1 - math.exp(-1), abs=0.05)


def test_mixer_signs_and_desaturation():
    u, sat = mix((0.0, 0.0, 0.0), 0.5)
    assert u == [0.5] * 4 and not sat
    u, _ = mix((0.2, 0.0, 0.0), 0.5)  # roll right (FRD): left motors (2, 3) up
    assert u[1] > 0.5 and u[2] > 0.5 and u[0] < 0.5 and u[3] < 0.5
    u, _ = mix((0.0, 0.2, 0.0), 0.5)  # pitch up: front motors (1, 3) up
    assert u[0] > 0.5 and u[2] > 0.5
    u, _ = mix((0.0, 0.0, 0.2), 0.5)  # yaw right: CCW motors (1, 2) up
    assert u[0] > 0.5 and u[1] > 0.5
    u, sat = mix((0.0, 0.5, 0.0), 0.95)  # thrust gives way to keep the pitch authority
    # PX4's normalized mix moves each motor 0.5 / sqrt(2) per 0.5 of pitch (ControlAllocationPseudoInverse)
    assert sat and max(u) <= 1.0 and u[0] - u[1] == pytest.approx(math.sqrt(0.5))
    u, sat = mix((1.0, 1.0, 1.0), 0.5)
    assert sat and all(0.0 <= x <= 1.0 for x in u)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rate_loop_tracks_a_body_rate_setpoint(cfg, axis):
    rate_frd = [0.0, 0.0, 0.0]
    rate_frd[axis] = 0.5
    with build_quadrotor(cfg) as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 50.0]))
        sim.set_command(OnboardCommand(tuple(rate_frd), sim.hover_thrust_norm))
        sim.step(240)
        rate_flu = sim.state().rate_flu_rad_s
    measured_frd = [rate_flu[0], -rate_flu[1], -rate_flu[2]]
    assert measured_frd[axis] == pytest.approx(0.5, abs=0.05)


def test_non_finite_command_is_refused(cfg):
    with build_quadrotor(cfg) as sim, pytest.raises(ValueError, match="non-finite"):
        sim.set_command(OnboardCommand((math.nan, 0.0, 0.0), 0.5))


def test_a_nan_rate_setpoint_never_reaches_the_rate_integrator(cfg):
    """PX4 rate_control.cpp: the integrator is written only when its new value is finite."""
    from sim.px4_onboard import RateController, RateGains

    rc = RateController(RateGains.from_params(cfg.sim.rate_loop.model_dump()))
    rc.step((0.1, 0.0, 0.0), (0.0, 0.0, 0.0), 1 / 240, saturated=False)
    before = list(rc.integral)
    rc.step((float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0), 1 / 240, saturated=False)
    assert rc.integral[0] == before[0] and all(math.isfinite(v) for v in rc.integral)


@pytest.mark.parametrize(
    ("overrides", "expect_acc_z"),
    [
        (["sim.mass_scale=1.25"], -GRAVITY_M_S2 * (1 - 1 / 1.25)),  # heavier: the nominal hover thrust sinks
        (["sim.mass_scale=0.8"], GRAVITY_M_S2 * (1 / 0.8 - 1)),  # lighter: it climbs
        (["sim.thrust_scale=0.9"], -GRAVITY_M_S2 * 0.1),  # weak rotors
    ],
)
def test_sim_only_airframe_errors_change_the_vehicle_not_the_controllers(overrides, expect_acc_z):
    """sim.mass_scale / sim.thrust_scale: the simulated airframe differs, the controllers' model does not
    (their hover thrust and mass stay vehicle.*), so the nominal hover command no longer hovers."""
    from flowdrone_app.config.builders import build_px4

    cfg = load_config(overrides=[*overrides, "sim.drag=false"])  # no drag on the climb or the sink
    nominal = load_config()
    assert build_px4(cfg).hover_thrust_n == build_px4(nominal).hover_thrust_n
    with build_quadrotor(cfg) as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 50.0]), rotors_at_hover=False)
        hover = cfg.vehicle.hover_thrust  # the controllers' (nominal) calibration
        sim.set_command(OnboardCommand((0.0, 0.0, 0.0), hover))
        sim.step(240)  # 1 s: the motors settle within ~0.1 s
        v0 = sim.state().vel_enu_m_s[2]
        sim.step(120)
        acc = (sim.state().vel_enu_m_s[2] - v0) / 0.5
    assert acc == pytest.approx(expect_acc_z, abs=0.02)
