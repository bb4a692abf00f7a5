"""Typed values that flow between the parts of FlowDrone.

Every field carries its frame and unit in its name (see :mod:`flowdrone_app.core.frames`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flowdrone_app.core.kinematics import Kinematics
from flowdrone_app.core.slot_init import slot_init


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class VehicleState:
    """State estimate of the vehicle, world ENU, body FLU."""

    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    quat_enu_flu: np.ndarray  # (w, x, y, z), body FLU -> world ENU
    rate_flu_rad_s: np.ndarray  # body angular velocity in FLU
    _kinematics: Kinematics | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def kinematics(self) -> Kinematics:
        """Rotation, Euler angles, tilt and world-frame rate, derived once per state (``core.kinematics``)."""
        kin = self._kinematics
        if kin is None:
            kin = Kinematics.of(self.quat_enu_flu, self.rate_flu_rad_s)
            object.__setattr__(self, "_kinematics", kin)
        return kin

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in rad."""
        return self.kinematics.euler_rad

    def is_finite(self) -> bool:
        """Position, velocity, attitude and body rate all finite. Plain floats (this runs every tick): a
        finite sum proves every value finite; else (a NaN, an inf, a sum that overflows) each is looked at."""
        values = (
            *self.pos_enu_m.tolist(),
            *self.vel_enu_m_s.tolist(),
            *self.quat_enu_flu.tolist(),
            *self.rate_flu_rad_s.tolist(),
        )
        return math.isfinite(sum(values)) or all(map(math.isfinite, values))


@dataclass(frozen=True, slots=True)
class PositionSetpoint:
    """Hover or waypoint setpoint, world ENU. Yaw is from East, counter-clockwise."""

    pos_enu_m: np.ndarray
    yaw_rad: float = 0.0
    vel_ff_enu_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc_ff_enu_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class RateThrustCommand:
    """What the companion computer sends the autopilot: body rates (FLU) and collective thrust (N).

    Converted once to what PX4 takes, FRD rad/s and a normalized thrust 0..1 (``core.px4_units``), by
    whichever backend sends it (MAVSDK's ``AttitudeRate`` then carries the rates in deg/s).
    """

    rate_flu_rad_s: np.ndarray
    thrust_n: float

    def is_finite(self) -> bool:
        """Rates and thrust all finite (a finite sum proves it; else each is looked at, as above)."""
        values = (*self.rate_flu_rad_s.tolist(), float(self.thrust_n))
        return math.isfinite(sum(values)) or all(map(math.isfinite, values))


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class WindEstimate:
    """Wind as the controllers see it.

    ``wind_enu_m_s`` is the wind in the world frame; ``air_rel_flu_m_s`` the air velocity relative to
    the vehicle in the body frame (what the MAST measures). ``valid`` is False when the source cannot
    be trusted (stale, NaN, saturated): controllers must then not use the values.
    """

    t_s: float
    wind_enu_m_s: np.ndarray
    air_rel_flu_m_s: np.ndarray
    valid: bool
    source: str  # "truth" | "sensor" | "sensor-physical" | "none"
    reason: str = ""
    raw_wind_enu_m_s: np.ndarray | None = None  # latest unfiltered sample, world frame
    history_enu_m_s: np.ndarray | None = None  # (5, 3): filtered now and 4 earlier, 5 ticks apart


N_CHANNELS = 5  # the MAST's hot-wire channels
SAMPLE_RATE_HZ = 1000.0  # the DAQ's rate per channel


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class DaqBlock:
    """MAST samples acquired since the previous block. ``volts`` is (n, 5); ``t_s`` (n,) mission time."""

    seq: int
    t_s: np.ndarray
    volts: np.ndarray
    overrun: bool = False
    truth_air_rel_flu_m_s: np.ndarray | None = None  # simulator only: the true relative air per sample
    truth_wind_enu_m_s: np.ndarray | None = None  # simulator only: the true wind per sample

    @property
    def n(self) -> int:
        return len(self.t_s)


NO_WIND_ESTIMATE = WindEstimate(
    t_s=0.0,
    wind_enu_m_s=np.zeros(3),
    air_rel_flu_m_s=np.zeros(3),
    valid=False,
    source="none",
    reason="no wind source",
)
