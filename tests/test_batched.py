"""The batched twins (``*_batched.py``, ``sim.wind.BatchedGusts``) against the single-vehicle code they
mirror: controller, physics, wind.

Measured agreement (pybullet 3.2.7, numpy 2.4, float64, this machine):
* controller vs ``Px4Controller``: 6e-14 worst over 300 random states x 6 steps (asserted at 1e-9);
* mixer vs ``px4_onboard.mix``: bit for bit;
* open-loop physics vs ``QuadrotorSim`` over 48 steps: <= 2e-15 in position, velocity, attitude and body
  rates, 1e-13 rad/s in the rotor speeds (~900 rad/s) (asserted at 1e-9 and 1e-7);
* closed loop, 10 s through a 5 m/s step gust: positions within 8e-16 m, the maximum X error (0.757 m)
  equal to 1e-16 relative (asserted at 1e-9 m and 1e-9 relative).
"""

import math

import numpy as np
import pytest

from flowdrone_app.config import load_config
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.types import PositionSetpoint, VehicleState
from flowdrone_app.config.builders import build_batched_px4, build_px4
from flowdrone_app.core.batch import as_mask
from flowdrone_app.core.px4_control_batched import BatchedPx4Controller
from sim.px4_onboard_batched import mix_rows
from sim.quadrotor_batched import BatchedQuadSim, build_batched_quadrotor
from sim.wind import BatchedGusts, GustRanges
from sim.build import build_quadrotor
from sim.px4_onboard import OnboardCommand, mix
from sim.quadrotor import GRAVITY_M_S2
from sim.wind import ConstantWind, StepGust

TOL = 1e-9


def _random_states(rng, n):
    """Vehicle states from hover to wild: large position errors saturate the thrust and the tilt."""
    scale = rng.choice([0.05, 2.0, 40.0], size=(n, 1))
    pos = np.array([0.0, 0.0, 1.0]) + rng.normal(size=(n, 3)) * scale
    vel = rng.normal(size=(n, 3)) * rng.choice([0.1, 3.0], size=(n, 1))
    q = rng.normal(size=(n, 4))
    near = rng.random(n) < 0.6
    q[near] = np.array([1.0, 0.0, 0.0, 0.0]) + 0.2 * q[near]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[:3] = [quat_from_euler(math.pi, 0.0, 0.0), quat_from_euler(0.0, 0.0, 2.0), [1.0, 0.0, 0.0, 0.0]]
    pos[:3] = [0.0, 0.0, 1.0]  # upside down at the setpoint (opposite tilt), pure yaw error, hover
    pos[3] = [0.0, 0.0, 60.0]  # far above: minimum thrust
    pos[4] = [0.0, 0.0, -60.0]  # far below: maximum thrust
    return pos, vel, q


def _assert_outputs_match(single, batched, ctls, bc):
    for i, o in enumerate(single):
        assert np.abs(o.rate_sp_flu_rad_s - batched.rate_sp_flu_rad_s[i]).max() < TOL
        assert abs(o.thrust_n - batched.thrust_n[i]) < TOL
        assert np.abs(o.acc_sp_enu_m_s2 - batched.acc_sp_enu_m_s2[i]).max() < TOL
        assert np.abs(o.vel_sp_enu_m_s - batched.vel_sp_enu_m_s[i]).max() < TOL
        assert np.abs(o.quat_sp_enu_flu - batched.quat_sp_enu_flu[i]).max() < TOL
        assert np.abs(np.array(ctls[i].vel_int) - bc.vel_int_enu_m_s2[i]).max() < TOL


def test_controller_matches_px4_controller_over_random_states(cfg, rng):
    n, dt = 300, 1.0 / cfg.sim.control_rate_hz
    bc = build_batched_px4(cfg, n)
    ctls = [build_px4(cfg) for _ in range(n)]
    sp = np.array([0.0, 0.0, 1.0]) + rng.normal(size=(n, 3)) * 0.5
    yaw = rng.uniform(-math.pi, math.pi, n)
    vff = np.where(rng.random((n, 1)) < 0.3, rng.normal(size=(n, 3)), 0.0)
    aff = np.where(rng.random((n, 1)) < 0.3, rng.normal(size=(n, 3)), 0.0)
    seen_max = seen_min = seen_tilt = 0
    for _ in range(6):  # consecutive steps: the integrator and the derivative filter carry over
        pos, vel, q = _random_states(rng, n)
        out = bc.step(pos, vel, q, sp, yaw, dt, vel_ff_enu_m_s=vff, acc_ff_enu_m_s2=aff)
        single = [
            ctls[i].step(
                VehicleState(0.0, pos[i], vel[i], q[i], np.zeros(3)),
                PositionSetpoint(sp[i], float(yaw[i]), vff[i], aff[i]),
                dt,
            )
            for i in range(n)
        ]
        _assert_outputs_match(single, out, ctls, bc)
        seen_max += int((out.thrust_n >= bc.thr_max_n - 1e-9).sum())
        seen_min += int((out.thrust_n <= bc.thr_min_n + 1e-9).sum())
        bz = 1 - 2 * (out.quat_sp_enu_flu[:, 1] ** 2 + out.quat_sp_enu_flu[:, 2] ** 2)
        seen_tilt += int((bz <= math.cos(math.radians(cfg.controller.MPC_TILTMAX_AIR)) + 1e-9).sum())
    assert seen_max > 50 and seen_min >= 6 and seen_tilt > 50  # the saturated branches were exercised


def test_controller_reset_of_a_subset(cfg, rng):
    n, dt = 8, 0.025
    a, b = build_batched_px4(cfg, n), build_batched_px4(cfg, n)
    pos, vel, q = _random_states(rng, n)
    for c in (a, b):
        c.step(pos, vel, q, np.array([0.0, 0.0, 1.0]), 0.0, dt)
    mask = as_mask(np.array([1, 4]), n)
    a.reset(mask)
    assert np.all(a.vel_int_enu_m_s2[mask] == 0.0)
    fresh = build_batched_px4(cfg, n)
    pos2, vel2, q2 = _random_states(rng, n)
    oa = a.step(pos2, vel2, q2, np.array([0.0, 0.0, 1.0]), 0.0, dt)
    ob = b.step(pos2, vel2, q2, np.array([0.0, 0.0, 1.0]), 0.0, dt)
    of = fresh.step(pos2, vel2, q2, np.array([0.0, 0.0, 1.0]), 0.0, dt)
    assert np.array_equal(oa.rate_sp_flu_rad_s[~mask], ob.rate_sp_flu_rad_s[~mask])
    assert np.array_equal(oa.acc_sp_enu_m_s2[mask], of.acc_sp_enu_m_s2[mask])


def _pybullet_and_batched(cfg, n=1, wind=None):
    return build_quadrotor(cfg, wind), build_batched_quadrotor(cfg, n)


@pytest.mark.parametrize(
    ("rate_frd", "thrust", "euler", "vel", "rate_flu"),
    [
        ((0.3, -0.2, 0.4), 0.6, (0.2, -0.3, 0.25), (1.0, -2.0, 0.5), (0.5, -0.3, 0.8)),
        ((5.0, -4.0, 3.0), 1.5, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),  # saturated mixer
        ((0.0, 0.0, 0.0), 0.0, (0.6, 0.1, -2.0), (3.0, 0.0, -1.0), (-2.0, 1.5, 0.2)),  # idle motors
    ],
)
def test_open_loop_physics_matches_pybullet(cfg, rate_frd, thrust, euler, vel, rate_flu):
    wind = ConstantWind((3.0, -1.0, 0.5))
    q0 = quat_from_euler(*euler)
    sim, bs = _pybullet_and_batched(cfg, 2, wind)
    with sim:
        sim.reset(
            pos_enu_m=np.array([0.1, 0.2, 5.0]),
            quat_enu_flu=q0,
            vel_enu_m_s=np.array(vel),
            rate_flu_rad_s=np.array(rate_flu),
        )
        sim.set_command(OnboardCommand(rate_frd, thrust))
        sim.step(48)
        st, omega = sim.state(), sim.omega_rad_s
    bs.reset(None, [0.1, 0.2, 5.0], q0, vel, rate_flu)
    bs.set_command(np.tile(rate_frd, (2, 1)), np.full(2, thrust))
    bs.step(48, wind.velocities_enu_m_s)
    for i in range(2):
        assert np.abs(bs.pos_enu_m[i] - st.pos_enu_m).max() < TOL
        assert np.abs(bs.vel_enu_m_s[i] - st.vel_enu_m_s).max() < TOL
        assert np.abs(bs.quat_enu_flu[i] - st.quat_enu_flu).max() < TOL
        assert np.abs(bs.rate_flu_rad_s[i] - st.rate_flu_rad_s).max() < TOL
        assert np.abs(bs.omega_rotor_rad_s[i] - omega).max() < 1e-7  # ~900 rad/s: 1e-16 relative
    assert bs.t_s == pytest.approx(st.t_s)


def _fly_pybullet(cfg, gust, pos0, q0, ticks):
    ctl = build_px4(cfg)
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    dt = 1.0 / cfg.sim.control_rate_hz
    norm = cfg.vehicle.thrust_n_to_norm(1.0)
    out = []
    with build_quadrotor(cfg, gust) as sim:
        sim.reset(pos_enu_m=pos0, quat_enu_flu=q0)
        for _ in range(ticks):
            st = sim.state()
            out.append(st.pos_enu_m)
            o = ctl.step(st, sp, dt)
            r = o.rate_sp_flu_rad_s
            sim.set_command(OnboardCommand((r[0], -r[1], -r[2]), o.thrust_n * norm))
            sim.step(cfg.sim.physics_steps_per_tick)
    return np.array(out)


def _fly_batched(cfg, gusts, pos0, q0, ticks, n):
    sim, ctl = build_batched_quadrotor(cfg, n), build_batched_px4(cfg, n)
    dt = 1.0 / cfg.sim.control_rate_hz
    norm = cfg.vehicle.thrust_n_to_norm(1.0)
    sim.reset(None, pos0, q0)
    out = []
    for _ in range(ticks):
        out.append(sim.pos_enu_m.copy())
        o = ctl.step(sim.pos_enu_m, sim.vel_enu_m_s, sim.quat_enu_flu, np.array([0.0, 0.0, 1.0]), 0.0, dt)
        sim.set_command(o.rate_sp_flu_rad_s * [1.0, -1.0, -1.0], o.thrust_n * norm)
        sim.step(cfg.sim.physics_steps_per_tick, gusts.velocities_enu_m_s)
    return np.array(out)  # (ticks, n, 3)


def test_closed_loop_gust_flight_matches_pybullet(cfg):
    gust = StepGust(
        start_s=2.0,
        base_m_s=0.0,
        top_m_s=5.0,
        slope_m_s2=7.5,
        dip_start_after_high_s=3.0,
        dip_depth_m_s=1.0,
        dip_duration_s=0.6,
        turbulence=None,
    )
    pos0, q0 = np.array([0.04, -0.03, 0.98]), quat_from_euler(0.05, -0.04, 0.1)
    ticks = round(10.0 * cfg.sim.control_rate_hz)
    ref = _fly_pybullet(cfg, gust, pos0, q0, ticks)
    got = _fly_batched(cfg, BatchedGusts.from_step_gust(gust, 3), pos0, q0, ticks, n=3)
    assert np.array_equal(got[:, 0], got[:, 2])  # the vehicles of a batch do not interact
    err = np.abs(got[:, 0] - ref).max()
    assert err < TOL, f"positions differ by {err:.2e} m"
    max_x_ref, max_x = np.abs(ref[:, 0]).max(), np.abs(got[:, 0, 0]).max()
    assert max_x_ref > 0.3  # the gust really pushed the vehicle
    assert max_x == pytest.approx(max_x_ref, rel=TOL)


def test_hover_equilibrium_with_per_vehicle_mass(cfg):
    bs = build_batched_quadrotor(cfg, 3)
    bs.set_scales(mass_scale=np.array([0.8, 1.0, 1.2]))
    bs.reset()
    assert bs.hover_thrust_norm[1] == pytest.approx(cfg.vehicle.hover_thrust)
    bs.set_command(np.zeros((3, 3)), bs.hover_thrust_norm)
    bs.step(240)
    assert np.linalg.norm(bs.pos_enu_m - [0.0, 0.0, 1.0], axis=1).max() < 0.005
    assert np.linalg.norm(bs.vel_enu_m_s, axis=1).max() < 0.01
    bs.set_command(np.zeros((3, 3)), np.full(3, cfg.vehicle.hover_thrust))  # nominal thrust, true masses
    bs.step(240)
    vz = bs.vel_enu_m_s[:, 2]
    assert vz[0] > 0.5 and abs(vz[1]) < 0.01 and vz[2] < -0.5


def test_free_fall_matches_bullet():
    cfg = load_config(overrides=["vehicle.min_rpm=0", "sim.drag=false"])
    sim, bs = _pybullet_and_batched(cfg, 2)
    with sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 20.0]), rotors_at_hover=False)
        sim.set_command(OnboardCommand((0.0, 0.0, 0.0), 0.0))
        sim.step(240)
        st = sim.state()
    bs.reset(None, [0.0, 0.0, 20.0], rotors_at_hover=False)
    bs.set_command(np.zeros((2, 3)), np.zeros(2))
    bs.step(240)
    dt = 1.0 / 240
    assert bs.vel_enu_m_s[:, 2] == pytest.approx(-GRAVITY_M_S2, abs=1e-9)
    # semi-implicit Euler: z = z0 - g dt^2 (1 + 2 + ... + 240)
    assert bs.pos_enu_m[:, 2] == pytest.approx(20.0 - GRAVITY_M_S2 * dt * dt * 240 * 241 / 2, abs=1e-9)
    assert np.abs(bs.pos_enu_m[0] - st.pos_enu_m).max() < TOL
    assert np.abs(bs.vel_enu_m_s[0] - st.vel_enu_m_s).max() < TOL
    assert not bs.crashed.any()


def test_motor_saturation_matches_pybullet(cfg):
    bs = build_batched_quadrotor(cfg, 3)
    bs.reset(None, [0.0, 0.0, 50.0])
    bs.set_command(np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), np.array([1.5, 1.0, 0.0]))
    bs.step(120)
    w = bs.omega_rotor_rad_s
    v = cfg.vehicle
    assert (w <= v.max_omega_rad_s + 1e-9).all() and (w >= v.min_omega_rad_s - 1e-9).all()
    assert w[0].max() == pytest.approx(v.max_omega_rad_s, rel=1e-3)
    assert w[1] == pytest.approx(np.full(4, v.max_omega_rad_s), rel=1e-3)  # full thrust
    assert w[2] == pytest.approx(np.full(4, v.min_omega_rad_s), rel=1e-3)  # no thrust: idle speed
    with build_quadrotor(cfg) as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 50.0]))
        sim.set_command(OnboardCommand((5.0, 0.0, 0.0), 1.5))
        sim.step(120)
        assert np.abs(w[0] - sim.omega_rad_s).max() < 1e-7
        assert np.abs(bs.rate_flu_rad_s[0] - sim.state().rate_flu_rad_s).max() < TOL


def test_mixer_matches_px4_onboard_mix(rng):
    n = 4000
    torque = rng.uniform(-1.0, 1.0, (3, n)) * rng.choice([0.05, 0.5, 1.0], n)  # inside and beyond the range
    thrust = np.clip(rng.uniform(-0.1, 1.1, n), 0.0, 1.0)  # the onboard loop clamps the thrust to [0, 1]
    u, saturated = mix_rows(torque, thrust)
    want = [mix(tuple(torque[:, i]), float(thrust[i])) for i in range(n)]
    assert np.array_equal(u.T, np.array([w[0] for w in want]))  # bit for bit
    assert np.array_equal(saturated, [w[1] for w in want])
    assert 0.2 < saturated.mean() < 0.9


def test_drag_scale_multiplies_the_drag(cfg):
    wind = ConstantWind((5.0, 0.0, 0.0))
    bs = build_batched_quadrotor(cfg, 3)
    bs.set_scales(drag_scale=np.array([0.0, 1.0, 2.0]))
    bs.reset()
    bs.set_command(np.zeros((3, 3)), bs.hover_thrust_norm)
    bs.step(1, wind.velocities_enu_m_s)
    vx = bs.vel_enu_m_s[:, 0]
    assert vx[0] == 0.0 and vx[1] > 0.0
    assert vx[2] == pytest.approx(2 * vx[1], rel=1e-12)


def test_non_finite_command_is_refused(cfg):
    bs = build_batched_quadrotor(cfg, 2)
    with pytest.raises(ValueError, match="non-finite"):
        bs.set_command(np.array([[math.nan, 0.0, 0.0], [0.0, 0.0, 0.0]]), np.full(2, 0.5))


def _tick(sim: BatchedQuadSim, ctl: BatchedPx4Controller, gusts: BatchedGusts, cfg) -> None:
    o = ctl.step(sim.pos_enu_m, sim.vel_enu_m_s, sim.quat_enu_flu, np.array([0.0, 0.0, 1.0]), 0.0, 0.025)
    sim.set_command(o.rate_sp_flu_rad_s * [1.0, -1.0, -1.0], o.thrust_n * cfg.vehicle.thrust_n_to_norm(1.0))
    sim.step(cfg.sim.physics_steps_per_tick, gusts.velocities_enu_m_s)


def test_reset_of_a_subset_leaves_the_others_untouched(cfg, rng):
    n = 6
    gusts = BatchedGusts(n)
    gusts.resample(None, rng, GustRanges(start_s=(0.2, 0.6), top_m_s=(3.0, 6.0)))
    runs = [(build_batched_quadrotor(cfg, n), build_batched_px4(cfg, n)) for _ in range(3)]
    pos0 = np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.1, 0.1, (n, 3))
    mask = np.array([True, False, True, False, False, False])
    for sim, ctl in runs[:2]:
        sim.reset(None, pos0)
        for _ in range(20):
            _tick(sim, ctl, gusts, cfg)
    sim_a, ctl_a = runs[0]
    sim_a.reset(mask, [0.0, 0.0, 1.0])  # vehicles 0 and 2 start again, their clocks at 0
    ctl_a.reset(mask)
    sim_f = runs[2][0]  # a fresh batch started at that moment
    sim_f.reset(None, [0.0, 0.0, 1.0])
    assert np.array_equal(sim_a.t_s[mask], [0.0, 0.0]) and (sim_a.t_s[~mask] > 0.4).all()
    for _ in range(20):
        for sim, ctl in runs:
            _tick(sim, ctl, gusts, cfg)
    sim_b = runs[1][0]
    for name in ("pos_enu_m", "vel_enu_m_s", "quat_enu_flu", "rate_flu_rad_s", "omega_rotor_rad_s"):
        a, b, f = getattr(sim_a, name), getattr(sim_b, name), getattr(sim_f, name)
        assert np.array_equal(a[~mask], b[~mask]), name  # untouched, bit for bit
        assert np.array_equal(a[mask], f[mask]), name  # and the reset ones are as good as new


def test_gusts_match_step_gust(rng):
    n = 40
    ranges = GustRanges(
        start_s=(1.0, 3.0),
        base_m_s=(0.0, 1.0),
        top_m_s=(0.5, 6.0),
        slope_m_s2=(5.0, 10.0),
        direction_deg=(-180.0, 180.0),
        dip_depth_m_s=(0.5, 1.5),
        dip_duration_s=(0.3, 1.0),
        dip_start_after_high_s=(0.5, 2.0),
        end_s=(6.0, 9.0),
    )
    gusts = BatchedGusts(n)
    gusts.resample(None, rng, ranges)
    times = np.linspace(0.0, 10.0, 1001)
    for i in range(n):
        g = StepGust(
            start_s=gusts.start_s[i],
            base_m_s=gusts.base_m_s[i],
            top_m_s=gusts.top_m_s[i],
            slope_m_s2=gusts.slope_m_s2[i],
            direction_deg=gusts.direction_deg[i],
            dip_start_after_high_s=gusts.dip_start_after_high_s[i],
            dip_depth_m_s=gusts.dip_depth_m_s[i],
            dip_duration_s=gusts.dip_duration_s[i],
            end_s=gusts.end_s[i],
        )
        want = np.array([g.velocity_enu_m_s(float(t)) for t in times[::10]])
        got = np.array([gusts.velocities_enu_m_s(np.full(n, t))[i] for t in times[::10]])
        assert np.abs(got - want).max() < 1e-12
    # each vehicle at its own time
    t = rng.uniform(0.0, 10.0, n)
    speeds = np.linalg.norm(gusts.velocities_enu_m_s(t), axis=1)
    assert speeds == pytest.approx(gusts.speeds_m_s(t), abs=1e-12)


def test_gust_turbulence_scales_with_the_mean_speed(rng):
    n = 4000
    gusts = BatchedGusts(n)
    gusts.resample(
        None,
        rng,
        GustRanges(
            start_s=(1.0, 1.0),
            top_m_s=(5.0, 5.0),
            slope_m_s2=(10.0, 10.0),
            turbulence_m_s=0.25,
            turbulence_time_s=0.5,
        ),
    )
    for _ in range(40):
        gusts.advance_turbulence(0.025, rng)
    calm = gusts.velocities_enu_m_s(np.zeros(n))
    assert np.all(calm == 0.0)  # still air stays still
    high = gusts.velocities_enu_m_s(np.full(n, 5.0))[:, 0]
    assert high.mean() == pytest.approx(5.0, abs=0.02)
    assert high.std() == pytest.approx(0.25, rel=0.1)
    half = gusts.velocities_enu_m_s(np.full(n, 1.25))[:, 0]  # Slope at 2.5 m/s: half the turbulence
    assert half.std() == pytest.approx(0.125, rel=0.1)


def test_the_paper_profile_twin_matches_too(rng):
    cfg = load_config([], ["controller.profile=paper"])
    n, dt = 50, 1.0 / cfg.sim.control_rate_hz
    bc = build_batched_px4(cfg, n)
    ctls = [build_px4(cfg) for _ in range(n)]
    sp = np.array([0.0, 0.0, 1.0]) + rng.normal(size=(n, 3)) * 0.5
    yaw = rng.uniform(-math.pi, math.pi, n)
    for _ in range(4):
        pos, vel, q = _random_states(rng, n)
        out = bc.step(pos, vel, q, sp, yaw, dt)
        single = [
            ctls[i].step(
                VehicleState(0.0, pos[i], vel[i], q[i], np.zeros(3)),
                PositionSetpoint(sp[i], float(yaw[i])),
                dt,
            )
            for i in range(n)
        ]
        _assert_outputs_match(single, out, ctls, bc)
