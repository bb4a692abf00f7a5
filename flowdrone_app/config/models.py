"""Configuration models. Every constant is a named field with its unit and its source.

Controller gains keep their PX4 parameter names (PositionControl / AttitudeControl /
MulticopterRateControl); their defaults are the authors' X500 values (``defaults/controller.toml``).

Every number is finite (``allow_inf_nan=False``) and in a physical range; the PX4 parameters' ranges are
PX4 v1.15's parameter metadata, widened only where the authors' values sit outside it. The safety
settings (``link``, ``envelope``) are bounded on both sides: no value switches a protection off.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

GRAVITY_M_S2 = 9.80665  # PX4 CONSTANTS_ONE_G

Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


def In(lo: float, hi: float, *, open_lo: bool = False, open_hi: bool = False) -> Any:
    """A float in [lo, hi] (or open at either end): ``Annotated[float, In(0, 2)]``."""
    return Field(
        gt=lo if open_lo else None,
        ge=None if open_lo else lo,
        lt=hi if open_hi else None,
        le=None if open_hi else hi,
    )


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)


class AeroConfig(_Strict):
    """Drag of Craig, Yeo & Paley 2020 (bluff body + rotor induced), from the relative air velocity."""

    air_density_kg_m3: Annotated[float, In(0.5, 1.5)] = Field(1.225, description="sea level to ~6 km")
    frontal_area_m2: Annotated[float, In(0.0, 2.0, open_lo=True)] = Field(
        0.08, description="bluff-body reference area A: the X500 with its payload and the MAST, from the side"
    )
    drag_coeff: Annotated[float, In(0.0, 3.0, open_lo=True)] = Field(1.0, description="bluff-body C_d")
    induced_drag: bool = True
    inflow_ratio: Annotated[float, In(0.0, 0.5, open_lo=True)] = Field(0.075, description="lambda_0")
    blade_root_pitch_deg: Annotated[float, In(-45.0, 45.0)] = Field(16.0, description="theta_0")
    blade_twist_deg: Annotated[float, In(-45.0, 45.0)] = Field(-6.6, description="theta_tw")
    n_blades: int = Field(2, ge=1, le=8)
    blade_chord_m: Annotated[float, In(0.0, 0.2, open_lo=True)] = Field(
        0.030, description="c, scaled to the X500's 10-inch propellers"
    )
    blade_radius_m: Annotated[float, In(0.0, 1.0, open_lo=True)] = Field(
        0.127, description="rbar, scaled to the X500's 10-inch propellers"
    )
    lift_slope_per_rad: Annotated[float, In(0.0, 10.0, open_lo=True)] = Field(
        2 * math.pi, description="C_l_alpha"
    )


class VehicleConfig(_Strict):
    """The airframe (Holybro X500 class) and its rotors."""

    name: str = "x500"
    mass_kg: Annotated[float, In(0.1, 30.0)] = Field(
        1.8, description="authors' controller config (their URDF says 1.21 kg)"
    )
    inertia_kg_m2: Annotated[
        list[Annotated[float, In(0.0, 10.0, open_lo=True)]], Field(min_length=3, max_length=3)
    ] = Field(default_factory=lambda: [0.020, 0.020, 0.038])
    arm_length_m: Annotated[float, In(0.02, 2.0)] = Field(
        0.25, description="centre to motor, 500 mm wheelbase / 2"
    )
    thrust_coeff_n_s2: Annotated[float, In(0.0, 1e-3, open_lo=True)] = Field(
        8.75e-6, description="k_f: rotor thrust = k_f * omega^2"
    )
    torque_coeff_nm_s2: Annotated[float, In(0.0, 1e-4, open_lo=True)] = Field(
        1.40e-7, description="k_m: rotor drag torque = k_m * omega^2"
    )
    motor_time_constant_s: Annotated[float, In(0.001, 0.5)] = Field(
        0.02, description="first-order motor speed response"
    )
    max_rpm: Annotated[float, In(100.0, 60000.0)] = Field(9600.0, description="authors' config")
    min_rpm: Annotated[float, In(0.0, 60000.0)] = Field(1000.0, description="idle speed when armed")
    hover_thrust_norm: Annotated[float, In(0.05, 0.95)] | None = Field(
        None, description="MPC_THR_HOVER (PX4 range 0.1-0.8); None derives it from the rotor model"
    )
    aero: AeroConfig = Field(default_factory=AeroConfig)

    @model_validator(mode="after")
    def _check(self) -> VehicleConfig:
        if any(i <= 0 for i in self.inertia_kg_m2):
            raise ValueError(f"inertia_kg_m2 must be positive, got {self.inertia_kg_m2}")
        if self.min_rpm >= self.max_rpm:
            raise ValueError(f"min_rpm ({self.min_rpm}) must be below max_rpm ({self.max_rpm})")
        if self.max_thrust_n <= self.mass_kg * GRAVITY_M_S2:
            raise ValueError(
                f"the rotors cannot lift the vehicle: max thrust {self.max_thrust_n:.1f} N "
                f"<= weight {self.mass_kg * GRAVITY_M_S2:.1f} N (thrust_coeff_n_s2, max_rpm, mass_kg)"
            )
        return self

    @property
    def max_omega_rad_s(self) -> float:
        return self.max_rpm * 2 * math.pi / 60

    @property
    def min_omega_rad_s(self) -> float:
        return self.min_rpm * 2 * math.pi / 60

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust of all four rotors at full speed."""
        return 4 * self.thrust_coeff_n_s2 * self.max_omega_rad_s**2

    @property
    def hover_thrust(self) -> float:
        """Normalized hover thrust (MPC_THR_HOVER), configured or derived from the rotor model."""
        if self.hover_thrust_norm is not None:
            return self.hover_thrust_norm
        return self.mass_kg * GRAVITY_M_S2 / self.max_thrust_n

    def thrust_n_to_norm(self, thrust_n: float) -> float:
        """Collective thrust in newtons -> PX4 normalized thrust, through the hover calibration."""
        return thrust_n / (self.mass_kg * GRAVITY_M_S2) * self.hover_thrust


class ObserverConfig(_Strict):
    """The disturbance observer (``core.disturbance_observer``) of the controllers that use one."""

    cutoff_hz: Annotated[float, In(0.1, 20.0)] = Field(
        8.0, description="low-pass of the external-force estimate (docs/RESULTS.md: how it was chosen)"
    )
    max_accel_m_s2: Annotated[float, In(0.0, 30.0, open_lo=True)] = Field(
        8.0, description="bound of the estimate: beyond any wind the vehicle can hover in"
    )
    # The thrust effectiveness (mass or thrust off nominal) is PX4's hover-thrust estimate's
    # (controller.MPC_USE_HTE), not the observer's own.


class ControllerConfig(_Strict):
    """PX4 position and attitude controller (runs on the companion computer), PX4 parameter names."""

    profile: Literal["px4", "paper"] = Field(
        "px4",
        description="px4: PX4 v1.15's semantics, MPC_*_VEL_*_ACC as accelerations (m/s^2 per m/s), what a "
        "real PX4 beside the app does; paper: the authors' Python port (bobzwik's Quadcopter_SimCon), the "
        "same gain values giving newtons, i.e. a velocity loop 1/mass as stiff",
    )
    MPC_XY_P: Annotated[float, In(0.0, 2.0)] = 0.95
    MPC_Z_P: Annotated[float, In(0.0, 1.5)] = 1.0
    MPC_XY_VEL_P_ACC: Annotated[float, In(0.0, 5.0)] = Field(1.8, description="PX4 range 1.2-5")
    MPC_XY_VEL_I_ACC: Annotated[float, In(0.0, 60.0)] = 0.4
    MPC_XY_VEL_D_ACC: Annotated[float, In(0.0, 2.0)] = Field(0.01, description="PX4 range 0.1-2")
    MPC_Z_VEL_P_ACC: Annotated[float, In(0.0, 15.0)] = Field(4.0, description="PX4 range 2-15")
    MPC_Z_VEL_I_ACC: Annotated[float, In(0.0, 3.0)] = Field(2.0, description="PX4 range 0.2-3")
    MPC_Z_VEL_D_ACC: Annotated[float, In(0.0, 2.0)] = 0.0
    MPC_XY_VEL_MAX: Annotated[float, In(0.0, 20.0, open_lo=True)] = Field(12.0, description="m/s")
    MPC_Z_VEL_MAX_UP: Annotated[float, In(0.5, 8.0)] = Field(3.0, description="m/s")
    MPC_Z_VEL_MAX_DN: Annotated[float, In(0.5, 4.0)] = Field(1.5, description="m/s")
    MPC_TILTMAX_AIR: Annotated[float, In(20.0, 89.0)] = Field(45.0, description="deg")
    MPC_THR_MIN: Annotated[float, In(0.05, 0.5)] = 0.12
    MPC_THR_MAX: Annotated[float, In(0.0, 1.0, open_lo=True)] = 1.0
    MPC_THR_XY_MARG: Annotated[float, In(0.0, 0.5)] = 0.3
    MPC_VELD_LP: Annotated[float, In(0.0, 10.0, open_lo=True)] = Field(
        5.0, description="Hz, low-pass of the velocity derivative"
    )
    MC_ROLL_P: Annotated[float, In(0.0, 12.0)] = 6.5
    MC_PITCH_P: Annotated[float, In(0.0, 12.0)] = 6.5
    MC_YAW_P: Annotated[float, In(0.0, 5.0)] = 2.8
    MC_YAW_WEIGHT: Annotated[float, In(0.0, 1.0)] = 0.4
    MC_ROLLRATE_MAX: Annotated[float, In(0.0, 1800.0, open_lo=True)] = Field(220.0, description="deg/s")
    MC_PITCHRATE_MAX: Annotated[float, In(0.0, 1800.0, open_lo=True)] = Field(220.0, description="deg/s")
    MC_YAWRATE_MAX: Annotated[float, In(0.0, 1800.0, open_lo=True)] = Field(200.0, description="deg/s")
    MPC_USE_HTE: bool = Field(
        True,
        description="PX4's hover-thrust estimator sets the hover thrust in flight (PX4's default); false: "
        "MPC_THR_HOVER throughout",
    )
    HTE_HT_NOISE: Annotated[float, In(0.0001, 1.0)] = Field(0.0036, description="normalized thrust/s")
    HTE_ACC_GATE: Annotated[float, In(1.0, 10.0)] = Field(3.0, description="innovation gate, SD")
    HTE_HT_ERR_INIT: Annotated[float, In(0.0, 1.0)] = Field(0.1, description="initial uncertainty")
    HTE_VXY_THR: Annotated[float, In(1.0, 20.0)] = Field(10.0, description="m/s")
    HTE_VZ_THR: Annotated[float, In(1.0, 10.0)] = Field(2.0, description="m/s")
    HTE_THR_RANGE: Annotated[float, In(0.01, 0.4)] = Field(0.2, description="normalized thrust")
    observer: ObserverConfig = Field(default_factory=ObserverConfig)

    @model_validator(mode="after")
    def _check(self) -> ControllerConfig:
        if self.MPC_THR_MIN >= self.MPC_THR_MAX:
            raise ValueError(
                f"MPC_THR_MIN ({self.MPC_THR_MIN}) must be below MPC_THR_MAX ({self.MPC_THR_MAX})"
            )
        return self


class RateLoopConfig(_Strict):
    """PX4 body-rate controller and mixer: what the Pixhawk runs (simulated in ``sim/``)."""

    MC_ROLLRATE_P: Annotated[float, In(0.01, 0.5)] = 0.15
    MC_ROLLRATE_I: Annotated[float, In(0.0, 5.0)] = 0.2
    MC_ROLLRATE_D: Annotated[float, In(0.0, 0.01)] = 0.003
    MC_PITCHRATE_P: Annotated[float, In(0.01, 0.6)] = 0.15
    MC_PITCHRATE_I: Annotated[float, In(0.0, 5.0)] = 0.2
    MC_PITCHRATE_D: Annotated[float, In(0.0, 0.01)] = 0.003
    MC_YAWRATE_P: Annotated[float, In(0.0, 0.6)] = 0.2
    MC_YAWRATE_I: Annotated[float, In(0.0, 5.0)] = 0.1
    MC_YAWRATE_D: Annotated[float, In(0.0, 0.01)] = 0.0
    MC_RR_INT_LIM: Annotated[float, In(0.0, 1.0)] = 0.3
    MC_PR_INT_LIM: Annotated[float, In(0.0, 1.0)] = 0.3
    MC_YR_INT_LIM: Annotated[float, In(0.0, 1.0)] = 0.3


class SimConfig(_Strict):
    physics_rate_hz: Annotated[float, In(100.0, 2000.0)] = 240.0
    control_rate_hz: Annotated[float, In(10.0, 250.0)] = Field(
        40.0, description="the paper's 40 Hz; PX4 offboard needs >= 2 Hz, the controllers were tuned at 40"
    )
    seed: int = Field(0, ge=0, le=2**63 - 1)
    drag: bool = True
    drag_scale: Annotated[float, In(0.1, 5.0)] = Field(
        1.0,
        description="the simulated vehicle's true drag / the nominal model (controllers keep the nominal)",
    )
    mass_scale: Annotated[float, In(0.5, 2.0)] = Field(
        1.0,
        description="the simulated vehicle's true mass / vehicle.mass_kg (inertia kept; controllers keep "
        "the nominal mass and hover thrust): a payload, a different battery",
    )
    thrust_scale: Annotated[float, In(0.5, 1.5)] = Field(
        1.0,
        description="the simulated rotors' true thrust per command / nominal (vehicle.thrust_coeff_n_s2; "
        "controllers keep the nominal): worn propellers, a sagging battery",
    )
    rate_loop: RateLoopConfig = Field(default_factory=RateLoopConfig)
    estimate_errors: Literal["none", "ekf2", "ekf2-position", "ekf2-attitude", "ekf2-rates", "ekf2-delay"] = (
        Field(
            "none",
            description="what the lockstep backend's controllers read: the true state, or an EKF2-like "
            "estimate (core.estimate_errors: the errors measured through PX4 SITL; ekf2-*: one part of "
            "them); the flight is judged on the truth",
        )
    )
    estimate_errors_scale: Annotated[float, In(0.25, 4.0)] = Field(
        1.0, description="the estimate model's sizes (offsets, wander, noise) times this; its delay kept"
    )

    @model_validator(mode="after")
    def _check(self) -> SimConfig:
        from flowdrone_app.core.estimate_errors import ESTIMATE_MODELS

        delay_s = max(ESTIMATE_MODELS[self.estimate_errors].delay_s)
        if delay_s > 1.0 / self.control_rate_hz + 1e-12:
            raise ValueError(
                f"estimate_errors {self.estimate_errors!r} delays the estimate by {delay_s * 1000:g} ms, "
                f"more than one tick at control_rate_hz {self.control_rate_hz:g}: at most "
                f"{1.0 / delay_s:g} Hz with it"
            )
        ratio = self.physics_rate_hz / self.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
            raise ValueError(
                f"physics_rate_hz ({self.physics_rate_hz}) must be a whole multiple of "
                f"control_rate_hz ({self.control_rate_hz})"
            )
        return self

    @property
    def physics_steps_per_tick(self) -> int:
        return round(self.physics_rate_hz / self.control_rate_hz)


class GustConfig(_Strict):
    """The paper's step-like gust (Low, Slope, High with a dip), its randomized ranges.

    Each range is [low, high]; a flight draws one value from each with its seeded generator.
    """

    base_speed_m_s: Annotated[list[Annotated[float, In(0.0, 30.0)]], Field(min_length=2, max_length=2)] = [
        0.0,
        0.0,
    ]
    slope_m_s2: Annotated[
        list[Annotated[float, In(0.0, 100.0, open_lo=True)]], Field(min_length=2, max_length=2)
    ] = [5.0, 10.0]
    dip_depth_m_s: Annotated[list[Annotated[float, In(0.0, 30.0)]], Field(min_length=2, max_length=2)] = [
        0.5,
        1.5,
    ]
    dip_duration_s: Annotated[list[Annotated[float, In(0.0, 60.0)]], Field(min_length=2, max_length=2)] = [
        0.3,
        1.0,
    ]
    dip_start_after_high_s: Annotated[
        list[Annotated[float, In(0.0, 600.0)]], Field(min_length=2, max_length=2)
    ] = [2.0, 10.0]
    turbulence_m_s: Annotated[float, In(0.0, 10.0)] = Field(
        0.25, description="std of the Ornstein-Uhlenbeck component"
    )
    turbulence_time_s: Annotated[float, In(0.01, 60.0)] = Field(
        0.5, description="correlation time of the turbulence"
    )

    @model_validator(mode="after")
    def _ordered(self) -> GustConfig:
        for name in (
            "base_speed_m_s",
            "slope_m_s2",
            "dip_depth_m_s",
            "dip_duration_s",
            "dip_start_after_high_s",
        ):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: range [{lo}, {hi}] has low > high")
        return self


class MissionConfig(_Strict):
    """The paper's 30 s hover-gust protocol."""

    name: Literal["hover-gust"] = "hover-gust"
    setpoint_enu_m: Annotated[
        list[Annotated[float, In(-1000.0, 1000.0)]], Field(min_length=3, max_length=3)
    ] = Field(default_factory=lambda: [0.0, 0.0, 1.0], description="m ENU from home; z above home")
    setpoint_yaw_rad: Annotated[float, In(-2 * math.pi, 2 * math.pi)] = 0.0
    calm_time_s: Annotated[float, In(0.0, 600.0)] = 12.0
    gust_time_s: Annotated[float, In(0.0, 600.0)] = 18.0
    peak_speed_m_s: Annotated[float, In(0.0, 30.0)] = 5.0
    direction_deg: Annotated[float, In(-360.0, 360.0)] = Field(
        0.0, description="direction the wind blows toward, from +X (East), CCW"
    )
    initial_offset_m: Annotated[float, In(0.0, 1.0)] = Field(
        0.05, description="max start offset from the setpoint, per axis"
    )
    gust: GustConfig = Field(default_factory=GustConfig)

    @model_validator(mode="after")
    def _check(self) -> MissionConfig:
        if self.duration_s < 1.0:
            raise ValueError(
                f"calm_time_s + gust_time_s = {self.duration_s} s: a mission must last at least 1 s"
            )
        return self

    @property
    def duration_s(self) -> float:
        return self.calm_time_s + self.gust_time_s


class LinkConfig(_Strict):
    """The companion computer's link to the autopilot (``--backend mavsdk``) and its safety margins."""

    url: str = Field(
        "udpin://0.0.0.0:14540",
        description="MAVSDK connection URL (PX4 SITL's offboard port; serial:///dev/...)",
    )
    mast_url: str = Field(
        "udp://127.0.0.1:14600",
        description="where the MAST samples arrive from a simulated vehicle (--daq udp)",
    )
    connect_timeout_s: Annotated[float, In(0.5, 600.0)] = Field(
        10.0, description="wait this long for an autopilot's heartbeat"
    )
    ready_timeout_s: Annotated[float, In(0.5, 600.0)] = Field(
        90.0,
        description="wait this long for health (local position, home, armable): PX4 v1.15 SITL needs "
        "37-38 s from boot (EKF2 waiting for GPS quality), a real vehicle with a GPS cold start longer",
    )
    ready_hold_s: Annotated[float, In(0.0, 120.0)] = Field(
        15.0,
        description="the health must hold this long, unbroken, before arming: EKF2 first reports healthy "
        "while still converging (in PX4 SITL its height drifts ~1 m in the 10 s after; armed then, PX4's "
        "takeoff can climb in the estimate only)",
    )
    takeoff_timeout_s: Annotated[float, In(1.0, 300.0)] = Field(
        60.0, description="reach the hover point and settle there within this, from the takeoff command"
    )
    land_timeout_s: Annotated[float, In(1.0, 600.0)] = Field(
        30.0, description="be on the ground and disarmed within this"
    )
    hover_tolerance_m: Annotated[float, In(0.01, 1.0)] = Field(
        0.5,
        description="how close to the hover point (from where the vehicle armed, not the estimator's "
        "origin) offboard may start",
    )
    settle_speed_m_s: Annotated[float, In(0.02, 0.5)] = Field(
        0.4,
        description="still enough to start offboard: the low-passed velocity's magnitude below this "
        "(in a PX4 SITL Hold EKF2's velocity has |v| p50 0.38 m/s raw, 0.28 m/s low-passed at 2 s, p90 "
        "0.37 m/s; the vehicle itself wanders 0.2 m/s: SIH's IMU noise)",
    )
    settle_time_s: Annotated[float, In(0.2, 10.0)] = Field(
        1.0, description="at the hover point and still for this long before offboard starts"
    )
    settle_filter_s: Annotated[float, In(0.05, 5.0)] = Field(
        2.0, description="time constant of the low-pass on position and velocity for the settle test"
    )
    stall_margin_s: Annotated[float, In(0.005, 1.0)] = Field(
        0.1,
        description="a control tick later than its deadline by this stops offboard (Hold) and lands "
        "(PX4's own offboard loss, COM_OF_LOSS_T, is 1 s: the margin stays below it)",
    )
    link_lost_s: Annotated[float, In(0.05, 5.0)] = Field(
        0.5, description="telemetry older than this: the link is lost"
    )
    follow_autopilot_time: bool = Field(
        False,
        description="run the control loop and the mission's waits on the autopilot's clock (its telemetry "
        "time stamps) instead of the wall: for a PX4 SITL started with PX4_SIM_SPEED_FACTOR > 1 "
        "(--backend px4-sitl always does)",
    )
    telemetry_rate_hz: Annotated[float, In(5.0, 500.0)] = Field(
        50.0, description="rate asked of the autopilot for state telemetry"
    )


class EnvelopeConfig(_Strict):
    """The flight envelope every controller flies inside (``core/envelope.py``).

    ``GF_*`` and ``FD_FAIL_*`` are PX4's geofence and failure-detector parameters with PX4's meaning
    (GF_MAX_HOR_DIST counts from the mission's hover point here, PX4's from home); breaching one ends the
    flight (a real vehicle: Hold, then Land). ``FDE_*`` are FlowDrone's controller envelope: leaving it
    hands a learned or model-based controller's authority back to the PX4 baseline at once, and whoever
    is in charge must be back inside within ``FDE_RECOVER_T``. Defaults from 72 normal flights (four
    controllers; 5, 7 and 9 m/s gusts, turbulence 1 m/s, 225 deg, drag x1.3): the largest position error
    of a flight that did not diverge 2.3 m (baseline, 9 m/s), tilt 43 deg (wind-aware, 9 m/s), body rate
    52 deg/s, lowest altitude 0.66 m. Every limit is bounded: none can be switched off (PX4's 0 = off is
    not accepted).
    """

    GF_MAX_HOR_DIST: Annotated[float, In(0.5, 20.0)] = Field(
        5.0, description="m, horizontal distance from the hover point"
    )
    GF_MAX_VER_DIST: Annotated[float, In(0.5, 20.0)] = Field(5.0, description="m above home")
    FD_FAIL_R: Annotated[float, In(20.0, 70.0)] = Field(60.0, description="deg, PX4's default")
    FD_FAIL_P: Annotated[float, In(20.0, 70.0)] = Field(60.0, description="deg, PX4's default")
    FD_FAIL_R_TTRI: Annotated[float, In(0.02, 1.0)] = Field(0.3, description="s, PX4's default")
    FD_FAIL_P_TTRI: Annotated[float, In(0.02, 1.0)] = Field(0.3, description="s, PX4's default")
    FDE_POS_ERR: Annotated[float, In(0.2, 5.0)] = Field(
        2.5, description="m, position error from the setpoint, FDE_LOOKAHEAD ahead"
    )
    FDE_TILT: Annotated[float, In(10.0, 55.0)] = Field(50.0, description="deg")
    FDE_RATE: Annotated[float, In(30.0, 220.0)] = Field(150.0, description="deg/s, body rate magnitude")
    FDE_MIN_ALT: Annotated[float, In(0.2, 100.0)] = Field(0.3, description="m above home, the floor")
    FDE_LOOKAHEAD: Annotated[float, In(0.25, 2.0)] = Field(
        0.5, description="s, how far ahead the position error's growth is projected"
    )
    FDE_RECOVER_T: Annotated[float, In(0.5, 10.0)] = Field(
        5.0, description="s, to be back inside the controller envelope after leaving it"
    )
    # the policy monitor (core/policy_monitor.py): what a learned residual may command
    FDE_SAT: Annotated[float, In(0.7, 0.9)] = Field(
        0.85, description="every output held at this fraction of its limit or more for 0.75 s: handed back"
    )
    FDE_CHATTER: Annotated[float, In(0.2, 0.8)] = Field(
        0.4, description="rate outputs' mean change per tick over 0.5 s at or above this: handed back"
    )

    @model_validator(mode="after")
    def _check(self) -> EnvelopeConfig:
        if self.FDE_POS_ERR + ENVELOPE_STOP_ROOM_M > self.GF_MAX_HOR_DIST:
            raise ValueError(
                f"FDE_POS_ERR ({self.FDE_POS_ERR} m) must be at least {ENVELOPE_STOP_ROOM_M:g} m below "
                f"GF_MAX_HOR_DIST ({self.GF_MAX_HOR_DIST} m): the baseline must get control back, and room "
                "to stop, before the geofence ends the flight"
            )
        if self.FDE_TILT >= min(self.FD_FAIL_R, self.FD_FAIL_P):
            raise ValueError(
                f"FDE_TILT ({self.FDE_TILT} deg) must be below FD_FAIL_R ({self.FD_FAIL_R}) and "
                f"FD_FAIL_P ({self.FD_FAIL_P})"
            )
        if self.FDE_MIN_ALT >= self.GF_MAX_VER_DIST:
            raise ValueError(
                f"FDE_MIN_ALT ({self.FDE_MIN_ALT} m) must be below GF_MAX_VER_DIST ({self.GF_MAX_VER_DIST} m)"
            )
        return self

    def widened(self) -> list[str]:
        """Every limit set wider than its default (less protective), as "NAME = value (default d)": the
        flight's summary and sidecar warn of each."""
        out = []
        for name, info in type(self).model_fields.items():
            value, default = getattr(self, name), info.default
            wider = value < default if name in LOWER_IS_WIDER else value > default
            if wider:
                out.append(f"{name} = {value:g} (default {default:g})")
        return out


# the controller envelope's edge and the geofence: the room the baseline has to stop a vehicle handed back
# at the edge (docs/RELIABILITY.md: a policy that evades the
# policy monitor, handed back at FDE_POS_ERR 5 m, went 1.3 m past it)
ENVELOPE_STOP_ROOM_M = 2.0
# limits where a smaller number protects less
LOWER_IS_WIDER = frozenset({"FDE_MIN_ALT", "FDE_LOOKAHEAD"})


class FlowdroneConfig(_Strict):
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    mission: MissionConfig = Field(default_factory=MissionConfig)
    link: LinkConfig = Field(default_factory=LinkConfig)
    envelope: EnvelopeConfig = Field(default_factory=EnvelopeConfig)

    @model_validator(mode="after")
    def _check(self) -> FlowdroneConfig:
        env, sp = self.envelope, self.mission.setpoint_enu_m
        margin = 0.2  # m: the hover point is not on a limit
        if not env.FDE_MIN_ALT + margin <= sp[2] <= env.GF_MAX_VER_DIST - margin:
            raise ValueError(
                f"mission.setpoint_enu_m z = {sp[2]} m must be between envelope.FDE_MIN_ALT + {margin} "
                f"({env.FDE_MIN_ALT + margin:g} m) and envelope.GF_MAX_VER_DIST - {margin} "
                f"({env.GF_MAX_VER_DIST - margin:g} m) above home"
            )
        if self.mission.initial_offset_m * math.sqrt(3) >= env.FDE_POS_ERR:
            raise ValueError(
                f"mission.initial_offset_m = {self.mission.initial_offset_m} m would start the flight "
                f"outside the envelope (FDE_POS_ERR {env.FDE_POS_ERR} m)"
            )
        if self.controller.MPC_TILTMAX_AIR > env.FD_FAIL_R or self.controller.MPC_TILTMAX_AIR > env.FD_FAIL_P:
            raise ValueError(
                f"controller.MPC_TILTMAX_AIR ({self.controller.MPC_TILTMAX_AIR} deg) above the failure "
                f"detector's FD_FAIL_R/FD_FAIL_P ({env.FD_FAIL_R}/{env.FD_FAIL_P} deg): PX4 itself would "
                "command a tilt that ends the flight"
            )
        return self
