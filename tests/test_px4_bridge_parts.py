"""The PX4 simulator bridge's parts that need no PX4: the sensors against the truth (units, frames, noise,
the magnetic field PX4's model expects), the motors driven in PX4's order, PX4's airframe parameters, the
truth metric, the options and the campaign backend.

Flights through a real PX4 SITL build are in ``test_px4_bridge.py`` (skipped where no build is found).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from px4_sitl_support import fake_build

from flowdrone_app.cli import main
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.metrics import truth_comparison
from flowdrone_app.core.types import VehicleState
from sim.build import true_quadrotor_params
from sim.px4_onboard import MOTOR_POSITIONS_FRD_UNIT, MOTOR_SPIN_CCW, RateGains
from sim.px4_sitl.bridge import BridgeOptions, px4_airframe_params
from sim.px4_sitl.sensors import (
    GRAVITY_M_S2,
    HOME,
    MAG_DECLINATION_DEG,
    MAG_INCLINATION_DEG,
    MAG_STRENGTH_GAUSS,
    SensorErrors,
    SensorModel,
    earth_field_ned_gauss,
    isa_pressure_pa,
    rotmat_ned_frd,
)

PERFECT = SensorErrors().scaled(0.0)


def _state(
    pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), rate=(0.0, 0.0, 0.0)
) -> VehicleState:
    return VehicleState(
        t_s=0.0,
        pos_enu_m=np.array(pos, dtype=float),
        vel_enu_m_s=np.array(vel, dtype=float),
        quat_enu_flu=quat_from_euler(*rpy),
        rate_flu_rad_s=np.array(rate, dtype=float),
    )


def _sensors(errors: SensorErrors = PERFECT, seed: int = 0) -> SensorModel:
    return SensorModel(np.random.default_rng(seed), errors)


# --- frames and the Earth's field ------------------------------------------------------------------
def test_the_body_frame_of_a_vehicle_facing_east_is_frd_in_ned():
    """ENU yaw 0 faces East: its body x (forward) is NED (0, 1, 0), its body z (down) NED down."""
    r = rotmat_ned_frd(quat_from_euler(0.0, 0.0, 0.0))
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(r @ [0, 1, 0], [-1, 0, 0], atol=1e-12)  # its right is South
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, 1], atol=1e-12)
    north = rotmat_ned_frd(quat_from_euler(0.0, 0.0, math.pi / 2))  # ENU yaw 90 deg faces North
    np.testing.assert_allclose(north, np.eye(3), atol=1e-12)


def test_the_earth_field_is_px4s_world_magnetic_model_at_home():
    b = earth_field_ned_gauss()
    assert np.linalg.norm(b) == pytest.approx(MAG_STRENGTH_GAUSS, rel=1e-12)
    assert math.degrees(math.atan2(b[1], b[0])) == pytest.approx(MAG_DECLINATION_DEG)
    assert math.degrees(math.atan2(b[2], math.hypot(b[0], b[1]))) == pytest.approx(MAG_INCLINATION_DEG)
    # PX4 v1.15.2's tables at 47.4 N, 8.5 E (its SITL home): ~3.35 deg east, ~63 deg down, ~0.48 gauss
    assert HOME[:2] == (47.397742, 8.545594) and 0.47 < MAG_STRENGTH_GAUSS < 0.50


# --- the IMU -----------------------------------------------------------------------------------------
def test_an_imu_at_rest_reads_gravity_up_and_no_rotation():
    imu = _sensors().imu(_state(), np.zeros(3), 0.004)
    np.testing.assert_allclose(imu.accel_frd_m_s2, [0.0, 0.0, -GRAVITY_M_S2], atol=1e-12)  # FRD: up is -z
    np.testing.assert_allclose(imu.gyro_frd_rad_s, 0.0, atol=1e-12)


def test_a_rolled_imu_sees_gravity_along_its_right_axis_and_its_rates_in_frd():
    """Rolled 30 deg right side down (FRD roll +30 deg): the specific force points up, world -z in NED,
    which in the body is toward its left (-y in FRD) and up (-z)."""
    roll = math.radians(30.0)
    st = _state(rpy=(roll, 0.0, 0.0), rate=(0.1, 0.2, 0.3))
    imu = _sensors().imu(st, np.zeros(3), 0.004)
    np.testing.assert_allclose(
        imu.accel_frd_m_s2, [0.0, -GRAVITY_M_S2 * math.sin(roll), -GRAVITY_M_S2 * math.cos(roll)], atol=1e-9
    )
    np.testing.assert_allclose(imu.gyro_frd_rad_s, [0.1, -0.2, -0.3], atol=1e-12)


def test_an_accelerating_imu_reads_the_specific_force():
    """Level, accelerating 2 m/s^2 East (forward, facing East) and 1 m/s^2 up."""
    imu = _sensors().imu(_state(), np.array([2.0, 0.0, 1.0]), 0.004)
    np.testing.assert_allclose(imu.accel_frd_m_s2, [2.0, 0.0, -(GRAVITY_M_S2 + 1.0)], atol=1e-12)


def test_the_imu_noise_is_gazebos_density_at_250_hz():
    model = _sensors(SensorErrors(), seed=3)
    st = _state()
    samples = np.array([model.imu(st, np.zeros(3), 0.004).gyro_frd_rad_s for _ in range(4000)])
    white = np.std(np.diff(samples, axis=0), axis=0) / math.sqrt(2)  # the slow bias cancels in differences
    expected = SensorErrors().imu.gyro_noise_density / math.sqrt(0.004)  # 0.0054 rad/s
    np.testing.assert_allclose(white, expected, rtol=0.08)
    bias = samples.mean(axis=0)  # the turn-on bias: 0.0087 rad/s sigma, fixed for the flight
    assert np.all(np.abs(bias) < 5 * SensorErrors().imu.gyro_turn_on_sigma)


# --- magnetometer, barometer, GPS --------------------------------------------------------------------
def test_the_magnetometer_of_a_vehicle_facing_north_reads_the_ned_field():
    st = _state(rpy=(0.0, 0.0, math.pi / 2))
    np.testing.assert_allclose(_sensors().mag_gauss(st, 0.01), earth_field_ned_gauss(), atol=1e-12)
    east = _sensors().mag_gauss(_state(), 0.01)  # facing East: the field's north part is on body -y (left)
    b = earth_field_ned_gauss()
    np.testing.assert_allclose(east, [b[1], -b[0], b[2]], atol=1e-12)


def test_the_barometer_follows_the_standard_atmosphere_at_homes_altitude():
    p_hpa, alt, temp = _sensors().baro(_state(pos=(0.0, 0.0, 2.0)))
    assert p_hpa == pytest.approx(isa_pressure_pa(490.0) / 100.0)
    assert 950.0 < p_hpa < 960.0  # ~955 hPa at 490 m
    assert alt == pytest.approx(490.0, abs=1e-6)
    assert temp == pytest.approx(15.0 - 0.0065 * 490.0)
    p0, _, _ = _sensors().baro(_state())
    assert (p0 - p_hpa) * 100.0 == pytest.approx(2.0 * 1.17 * GRAVITY_M_S2, rel=0.01)  # rho g dh (ISA, 490 m)


def test_the_gps_reports_the_position_on_a_flat_earth_around_home():
    fix = _sensors().gps(_state(pos=(100.0, 200.0, 3.0), vel=(1.0, 2.0, 0.5)), 0.1)
    assert fix.lat_deg - HOME[0] == pytest.approx(math.degrees(200.0 / 6_371_000.0), rel=1e-9)
    east_deg = math.degrees(100.0 / (6_371_000.0 * math.cos(math.radians(HOME[0]))))
    assert fix.lon_deg - HOME[1] == pytest.approx(east_deg, rel=1e-9)
    assert fix.alt_amsl_m == pytest.approx(HOME[2] + 3.0)
    np.testing.assert_allclose(fix.vel_ned_m_s, [2.0, 1.0, -0.5], atol=1e-12)


def test_the_gps_wander_is_gazebos_millimetres_or_a_receivers_decimetres():
    def spread(errors: SensorErrors) -> float:
        model = _sensors(errors, seed=5)
        st = _state()
        east = [model.gps(st, 0.1) for _ in range(3000)]  # 300 s at 10 Hz
        return float(
            np.std([(f.lon_deg - HOME[1]) for f in east])
            * math.radians(1.0)
            * 6_371_000.0
            * math.cos(math.radians(HOME[0]))
        )

    assert spread(SensorErrors()) < 0.02
    assert 0.1 < spread(SensorErrors().with_gps_wander(0.3)) < 0.6
    with pytest.raises(ValueError, match="GPS wander"):
        SensorErrors().with_gps_wander(float("nan"))
    with pytest.raises(ValueError, match="noise scale"):
        SensorErrors().scaled(11.0)


# --- the motors, in PX4's order ------------------------------------------------------------------------
def _motor_sim():
    from sim.quadrotor import QuadrotorSim

    cfg = FlowdroneConfig()
    return QuadrotorSim(
        true_quadrotor_params(cfg),
        RateGains.from_params(cfg.sim.rate_loop.model_dump()),
        physics_rate_hz=250.0,
    )


def test_the_motors_at_hover_output_hold_the_vehicle_still():
    with _motor_sim() as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 5.0]), rotors_at_hover=True)
        u = sim.hover_thrust_norm
        sim.set_motor_outputs((u, u, u, u))
        sim.step(250)
        st = sim.state()
        assert abs(st.pos_enu_m[2] - 5.0) < 0.01 and np.linalg.norm(st.rate_flu_rad_s) < 1e-6


@pytest.mark.parametrize(
    ("boost", "axis", "sign", "what"),
    [
        ((0, 3), 0, -1, "motors 1 and 4 (the right side) lift it: it rolls left (FLU x negative)"),
        ((0, 2), 1, -1, "motors 1 and 3 (the front) lift it: it pitches nose up (FLU y negative)"),
        ((0, 1), 2, -1, "motors 1 and 2 (counter-clockwise) spin faster: it yaws clockwise (FLU z negative)"),
    ],
)
def test_the_motors_are_in_px4s_quad_x_order(boost, axis, sign, what):
    """PX4's quad-X: 1 front right CCW, 2 rear left CCW, 3 front left CW, 4 rear right CW."""
    with _motor_sim() as sim:
        sim.reset(pos_enu_m=np.array([0.0, 0.0, 5.0]), rotors_at_hover=True)
        u = [sim.hover_thrust_norm] * 4
        for i in boost:
            u[i] += 0.05
        sim.set_motor_outputs(tuple(u))  # type: ignore[arg-type]
        sim.step(25)
        rate = sim.state().rate_flu_rad_s
        assert sign * rate[axis] > 0.02, what
        assert abs(rate[[i for i in range(3) if i != axis]]).max() < 0.2 * abs(rate[axis]), what


def test_motor_outputs_must_be_four_finite_numbers_and_are_clipped_to_0_1():
    with _motor_sim() as sim:
        for bad in ((0.5, 0.5, 0.5), (0.5, math.nan, 0.5, 0.5)):
            with pytest.raises(ValueError, match="motor outputs"):
                sim.set_motor_outputs(bad)  # type: ignore[arg-type]
        sim.set_motor_outputs((2.0, -1.0, 0.5, 0.5))
        assert sim.motor_outputs == (1.0, 0.0, 0.5, 0.5)
        sim.reset()
        assert sim.motor_outputs is None  # the onboard loop flies it again


def test_px4s_airframe_parameters_describe_the_simulated_x500():
    cfg = FlowdroneConfig()
    p = px4_airframe_params(cfg)
    for i, (pos, spin) in enumerate(zip(MOTOR_POSITIONS_FRD_UNIT, MOTOR_SPIN_CCW, strict=True)):
        assert p[f"CA_ROTOR{i}_PX"] == pytest.approx(pos[0] * cfg.vehicle.arm_length_m)
        assert p[f"CA_ROTOR{i}_PY"] == pytest.approx(pos[1] * cfg.vehicle.arm_length_m)
        assert math.copysign(1, p[f"CA_ROTOR{i}_KM"]) == spin  # PX4: KM > 0 is counter-clockwise
    assert p["MPC_THR_HOVER"] == pytest.approx(0.499, abs=1e-3)
    assert p["MC_ROLLRATE_P"] == cfg.sim.rate_loop.MC_ROLLRATE_P


# --- the truth metric ------------------------------------------------------------------------------------
def test_the_truth_metric_takes_the_true_trajectory_over_the_missions_ticks():
    t = np.arange(0.0, 50.0, 0.02)
    truth = np.column_stack([0.1 * np.sin(t), np.zeros_like(t), np.ones_like(t)])
    ticks = np.arange(0.0, 30.0, 0.025)
    t0 = 12.0
    seen = np.column_stack([np.zeros_like(ticks) + 0.05, np.zeros_like(ticks), np.ones_like(ticks)])
    judged = truth_comparison(t, truth, t0, ticks, seen, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert judged.metrics.max_error_m == pytest.approx(0.1, abs=1e-3)
    assert judged.samples == len(ticks)
    assert judged.estimate_error_rms_m[0] == pytest.approx(math.sqrt(0.05**2 + 0.1**2 / 2), rel=0.05)
    with pytest.raises(ValueError, match="the truth covers"):
        truth_comparison(t, truth, 40.0, ticks, seen, np.zeros(3), np.array([1.0, 0.0, 0.0]))


# --- options ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("speed_factor", 20.0, "speed factor"),
        ("speed_factor", math.nan, "speed factor"),
        ("instance", 10, "instance"),
        ("sensor_noise", -1.0, "noise scale"),
        ("gps_wander_m", 50.0, "GPS wander"),
        ("seed", -1, "seed"),
    ],
)
def test_bridge_options_are_checked(field, value, message):
    with pytest.raises(ValueError, match=message):
        BridgeOptions(**{field: value}).validated()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--px4-physics", "sih"], "only --backend px4-sitl"),
        (["--controller", "px4-hold"], "PX4's own position controller flies only in PX4"),
        (
            ["--backend", "px4-sitl", "--px4-physics", "sih", "--px4-sensor-noise", "2"],
            "only --px4-physics flowdrone",
        ),
        (["--backend", "px4-sitl", "--px4-gps-wander-m", "9"], "--px4-gps-wander-m"),
        (["--backend", "px4-sitl", "--px4-sensor-noise", "inf"], "--px4-sensor-noise"),
    ],
)
def test_bad_bridge_options_exit_2_naming_the_option(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.setenv("FLOWDRONE_PX4_BUILD", str(fake_build(tmp_path / "build")))
    assert main(["fly", "--log-dir", str(tmp_path / "logs"), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


def test_a_px4_sitl_campaign_flies_one_flight_at_a_time(tmp_path):
    from flowdrone_app.campaign.runner import run_campaign
    from flowdrone_app.campaign.spec import load_campaign

    campaign = load_campaign("missions/campaigns/px4_sitl.toml")
    assert len(campaign.flights) == 7 * 4 * 5
    flight = campaign.flights[0]
    assert flight.backend == "px4-sitl" and flight.px4 == {
        "speed_factor": 4.0,
        "sensor_noise": 1.0,
        "gps_wander_m": None,
        "build": None,
    }
    assert flight.as_dict()["backend"] == "px4-sitl"
    lockstep = load_campaign("missions/campaigns/px4_sitl_lockstep.toml")
    assert "backend" not in lockstep.flights[0].as_dict()  # the lockstep records stay as they were
    # the same cells (PX4's own Hold flies only through PX4)
    assert [f.id for f in lockstep.flights] == [f.id for f in campaign.flights if f.controller != "px4-hold"]
    with pytest.raises(ConfigError, match="one flight at a time"):
        run_campaign("missions/campaigns/px4_sitl.toml", tmp_path / "out", jobs=2)


def test_the_sih_sensor_stall_is_told_from_other_failures(tmp_path):
    """The test support's sign of PX4 SIH's own stall: the stale-baro check after arming, in a SIH log."""
    from px4_sitl_support import SIH_STALL_SIGN, sih_stalls

    def log(name: str, *lines: str) -> None:
        (tmp_path / name).mkdir()
        (tmp_path / name / "px4_console.log").write_text("\n".join(lines) + "\n")

    log(
        "stalled",
        "INFO  [simulator_sih] Simulation loop",
        "INFO  [commander] Armed by external command",
        SIH_STALL_SIGN,
    )
    log("before-arming", "INFO  [simulator_sih] Simulation loop", SIH_STALL_SIGN, "Armed by external command")
    log(
        "bridge", "INFO  [simulator_mavlink] Simulator connected", "Armed by external command", SIH_STALL_SIGN
    )
    assert sih_stalls(tmp_path) == [tmp_path / "stalled" / "px4_console.log"]
