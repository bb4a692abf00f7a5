"""Configuration models. Every constant is a named field with its unit and its source.

Controller gains keep their PX4 parameter names (PositionControl / AttitudeControl /
MulticopterRateControl); their defaults are the authors' X500 values (``defaults/controller.toml``).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

GRAVITY_M_S2 = 9.80665  # PX4 CONSTANTS_ONE_G

Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class AeroConfig(_Strict):
    """Drag of Craig, Yeo & Paley 2020 (bluff body + rotor induced), from the relative air velocity."""

    air_density_kg_m3: Positive = 1.225
    frontal_area_m2: Positive = Field(0.06, description="bluff-body reference area A (calibrated)")
    drag_coeff: Positive = Field(0.8, description="bluff-body C_d")
    induced_drag: bool = True
    inflow_ratio: Positive = Field(0.075, description="lambda_0")
    blade_root_pitch_deg: float = Field(16.0, description="theta_0")
    blade_twist_deg: float = Field(-6.6, description="theta_tw")
    n_blades: int = Field(2, ge=1)
    blade_chord_m: Positive = Field(0.030, description="c, scaled to the X500's 10-inch propellers")
    blade_radius_m: Positive = Field(0.127, description="rbar, scaled to the X500's 10-inch propellers")
    lift_slope_per_rad: Positive = Field(2 * math.pi, description="C_l_alpha")


class VehicleConfig(_Strict):
    """The airframe (Holybro X500 class) and its rotors."""

    name: str = "x500"
    mass_kg: Positive = Field(1.8, description="authors' controller config (their URDF says 1.21 kg)")
    inertia_kg_m2: Vec3 = Field(default_factory=lambda: [0.020, 0.020, 0.038])
    arm_length_m: Positive = Field(0.25, description="centre to motor, 500 mm wheelbase / 2")
    thrust_coeff_n_s2: Positive = Field(8.75e-6, description="k_f: rotor thrust = k_f * omega^2")
    torque_coeff_nm_s2: Positive = Field(1.40e-7, description="k_m: rotor drag torque = k_m * omega^2")
    motor_time_constant_s: Positive = Field(0.02, description="first-order motor speed response")
    max_rpm: Positive = Field(9600.0, description="authors' config")
    min_rpm: NonNegative = Field(1000.0, description="idle speed when armed")
    hover_thrust_norm: Annotated[float, Field(gt=0.0, lt=1.0)] | None = Field(
        None, description="MPC_THR_HOVER; None derives it from the rotor model"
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


class ControllerConfig(_Strict):
    """PX4 position and attitude controller (runs on the companion computer), PX4 parameter names."""

    MPC_XY_P: NonNegative = 0.95
    MPC_Z_P: NonNegative = 1.0
    MPC_XY_VEL_P_ACC: NonNegative = 1.8
    MPC_XY_VEL_I_ACC: NonNegative = 0.4
    MPC_XY_VEL_D_ACC: NonNegative = 0.01
    MPC_Z_VEL_P_ACC: NonNegative = 4.0
    MPC_Z_VEL_I_ACC: NonNegative = 2.0
    MPC_Z_VEL_D_ACC: NonNegative = 0.0
    MPC_XY_VEL_MAX: Positive = Field(12.0, description="m/s")
    MPC_Z_VEL_MAX_UP: Positive = Field(3.0, description="m/s")
    MPC_Z_VEL_MAX_DN: Positive = Field(1.5, description="m/s")
    MPC_TILTMAX_AIR: Annotated[float, Field(gt=0.0, lt=90.0)] = Field(45.0, description="deg")
    MPC_THR_MIN: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.12
    MPC_THR_MAX: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0
    MPC_THR_XY_MARG: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.3
    MPC_VELD_LP: Positive = Field(5.0, description="Hz, low-pass of the velocity derivative")
    MC_ROLL_P: NonNegative = 6.5
    MC_PITCH_P: NonNegative = 6.5
    MC_YAW_P: NonNegative = 2.8
    MC_YAW_WEIGHT: Annotated[float, Field(ge=0.0, le=1.0)] = 0.4
    MC_ROLLRATE_MAX: Positive = Field(220.0, description="deg/s")
    MC_PITCHRATE_MAX: Positive = Field(220.0, description="deg/s")
    MC_YAWRATE_MAX: Positive = Field(200.0, description="deg/s")

    @model_validator(mode="after")
    def _check(self) -> ControllerConfig:
        if self.MPC_THR_MIN >= self.MPC_THR_MAX:
            raise ValueError(
                f"MPC_THR_MIN ({self.MPC_THR_MIN}) must be below MPC_THR_MAX ({self.MPC_THR_MAX})"
            )
        return self


class RateLoopConfig(_Strict):
    """PX4 body-rate controller and mixer: what the Pixhawk runs (simulated in ``sim/``)."""

    MC_ROLLRATE_P: NonNegative = 0.15
    MC_ROLLRATE_I: NonNegative = 0.2
    MC_ROLLRATE_D: NonNegative = 0.003
    MC_PITCHRATE_P: NonNegative = 0.15
    MC_PITCHRATE_I: NonNegative = 0.2
    MC_PITCHRATE_D: NonNegative = 0.003
    MC_YAWRATE_P: NonNegative = 0.2
    MC_YAWRATE_I: NonNegative = 0.1
    MC_YAWRATE_D: NonNegative = 0.0
    MC_RR_INT_LIM: NonNegative = 0.3
    MC_PR_INT_LIM: NonNegative = 0.3
    MC_YR_INT_LIM: NonNegative = 0.3


class SimConfig(_Strict):
    physics_rate_hz: Positive = 240.0
    control_rate_hz: Positive = 40.0
    seed: int = Field(0, ge=0)
    drag: bool = True
    drag_scale: Positive = Field(
        1.0,
        description="the simulated vehicle's true drag / the nominal model (controllers keep the nominal)",
    )
    rate_loop: RateLoopConfig = Field(default_factory=RateLoopConfig)

    @model_validator(mode="after")
    def _check(self) -> SimConfig:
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

    base_speed_m_s: Annotated[list[NonNegative], Field(min_length=2, max_length=2)] = [0.0, 0.0]
    slope_m_s2: Annotated[list[Positive], Field(min_length=2, max_length=2)] = [5.0, 10.0]
    dip_depth_m_s: Annotated[list[NonNegative], Field(min_length=2, max_length=2)] = [0.5, 1.5]
    dip_duration_s: Annotated[list[NonNegative], Field(min_length=2, max_length=2)] = [0.3, 1.0]
    dip_start_after_high_s: Annotated[list[NonNegative], Field(min_length=2, max_length=2)] = [2.0, 10.0]
    turbulence_m_s: NonNegative = Field(0.25, description="std of the Ornstein-Uhlenbeck component")
    turbulence_time_s: Positive = Field(0.5, description="correlation time of the turbulence")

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
    setpoint_enu_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 1.0])
    setpoint_yaw_rad: float = 0.0
    calm_time_s: NonNegative = 12.0
    gust_time_s: NonNegative = 18.0
    peak_speed_m_s: NonNegative = 5.0
    direction_deg: float = Field(0.0, description="direction the wind blows toward, from +X (East), CCW")
    initial_offset_m: NonNegative = Field(0.05, description="max start offset from the setpoint, per axis")
    gust: GustConfig = Field(default_factory=GustConfig)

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
    connect_timeout_s: Positive = Field(10.0, description="wait this long for an autopilot's heartbeat")
    ready_timeout_s: Positive = Field(15.0, description="wait this long for health (position, home, armable)")
    takeoff_timeout_s: Positive = Field(20.0, description="reach the hover point within this")
    land_timeout_s: Positive = Field(30.0, description="be on the ground and disarmed within this")
    hover_tolerance_m: Positive = Field(0.10, description="how close to the hover point offboard may start")
    stall_margin_s: Positive = Field(
        0.1, description="a control tick later than its deadline by this stops offboard (Hold) and lands"
    )
    link_lost_s: Positive = Field(0.5, description="telemetry older than this: the link is lost")
    telemetry_rate_hz: Positive = Field(50.0, description="rate asked of the autopilot for state telemetry")


class FlowdroneConfig(_Strict):
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    mission: MissionConfig = Field(default_factory=MissionConfig)
    link: LinkConfig = Field(default_factory=LinkConfig)
