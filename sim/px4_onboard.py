"""What the Pixhawk runs below the offboard interface: PX4's body-rate controller and control allocation.

Input is exactly what MAVSDK's offboard attitude-rate setpoint gives a real PX4: body rates in FRD
(rad/s on the wire) and a normalized collective thrust 0..1. Output is one normalized command per
motor, 0..1, which the motor model turns into a rotor speed.

Motor numbering and geometry: PX4's quadrotor X as the Holybro X500 V2 airframe (4019_x500_v2) sets it,
FRD: 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW), 4 rear-right (CW), the four rotors on
the diagonals at equal distance (CA_ROTOR0..3_PX/PY = +-0.25, CA_ROTORn_KM = +0.05 for CCW, -0.05 for CW;
a CCW rotor's reaction torque yaws the body to the right, +z FRD). The SITL model (4001_gz_x500) puts the
rotors on a slightly uneven rectangle (0.13 x 0.22 / 0.20 m); this module follows the symmetric 4019. The
thrust curve is PX4's THR_MDL_FAC = 1 (thrust proportional to the command), so normalized thrust maps
linearly to newtons.

Control allocation (PX4 v1.15 control_allocator, MC_AIRMODE = 0; CA_METHOD auto, which a multirotor
resolves to sequential desaturation with normalize_rpy, in ActuatorEffectivenessMultirotor):

* the mix is the pseudo-inverse of ActuatorEffectivenessRotors::computeEffectivenessMatrix's matrix,
  normalized as ControlAllocationPseudoInverse::updateControlAllocationMatrixScale does (roll and pitch
  columns by sqrt(|col|^2 / (n_nonzero / 2)), the larger of the two for both; yaw by its column's
  maximum; thrust by the mean of its column's magnitudes). For this symmetric quad-X that gives each
  motor +-1/sqrt(2) = +-0.707 per unit roll or pitch torque, +-1 per unit yaw torque, 1 per unit thrust:
  the factors in ``MIX_FACTORS``;
* ControlAllocationSequentialDesaturation::mixAirmodeDisabled: roll, pitch and thrust mixed; thrust may
  only be lowered to unsaturate (never raised); then roll, then pitch are reduced; yaw is added last
  (mixYaw) with 15 % headroom above full thrust before yaw is reduced, and thrust is lowered (only) to
  pay for that headroom; the result is clipped to [0, 1] (clipActuatorSetpoint);
* ControlAllocator::publish_control_allocator_status: the unallocated torque is the setpoint minus what
  the clipped commands produce, and MulticopterRateControl turns it into per-axis, per-direction
  saturation flags (none while its norm^2 < 1e-6, "torque setpoint achieved"; else positive where it is
  above FLT_EPSILON, negative where below -FLT_EPSILON). The rate controller's integrator (rate_control.cpp,
  updateIntegral) then stops integrating only in the saturated direction of the saturated axis. The
  flags reach the next rate-loop step, as PX4's uORB status reaches the next rate-controller cycle.

The torque setpoint is not clamped before allocation (PX4 clamps it only with MC_BAT_SCALE_EN); a
non-finite torque is replaced by 0 (MulticopterRateControl::Run).

This runs at the physics rate (240 Hz, 7200 times in one 30 s mission), so it is written on plain
floats: numpy's per-call overhead on 3-vectors would cost more than the arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from flowdrone_app.core.slot_init import slot_init

_D = 1.0 / math.sqrt(2.0)
MOTOR_POSITIONS_FRD_UNIT = np.array([[_D, _D, 0.0], [-_D, -_D, 0.0], [_D, -_D, 0.0], [-_D, _D, 0.0]])
MOTOR_SPIN_CCW = np.array([1.0, 1.0, -1.0, -1.0])  # +1: counter-clockwise seen from above
# PX4's normalized mix (see the module docstring). Per motor: (roll, pitch, yaw) factors, FRD torques;
# every motor takes +1 per unit of normalized collective thrust.
MIX_ROLL_PITCH = _D  # sqrt(0.5): PX4's normalized roll/pitch share per motor for a symmetric quad-X
MIX_FACTORS: tuple[tuple[float, float, float], ...] = (
    (-_D, _D, 1.0),
    (_D, -_D, 1.0),
    (_D, _D, -1.0),
    (-_D, -_D, -1.0),
)
_ROLL = tuple(f[0] for f in MIX_FACTORS)  # desaturation vectors: the normalized mix's columns
_PITCH = tuple(f[1] for f in MIX_FACTORS)
_YAW = tuple(f[2] for f in MIX_FACTORS)
_THRUST_Z = (-1.0, -1.0, -1.0, -1.0)  # FRD thrust column: a motor command raises thrust along -z
_YAW_MAX = 1.0 + (1.0 - 0.0) * 0.15  # mixYaw: actuator max raised by 15 % of the range for yaw
TORQUE_ACHIEVED_NORM_SQ = 1e-6  # ControlAllocator: torque_setpoint_achieved when |unallocated|^2 < this
FLT_EPSILON = float(np.finfo(np.float32).eps)  # MulticopterRateControl's per-axis saturation threshold
_I_FACTOR_SCALE = math.radians(400.0)  # PX4: the I gain fades for rate errors near 400 deg/s
_NO_SATURATION = (False, False, False)
_ZERO_TORQUE = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class RateGains:
    """PX4 rate-controller gains per axis (roll, pitch, yaw), FRD."""

    p: tuple[float, float, float]
    i: tuple[float, float, float]
    d: tuple[float, float, float]
    int_lim: tuple[float, float, float]

    @classmethod
    def from_params(cls, params: Mapping[str, float]) -> RateGains:
        def axis(suffix: str) -> tuple[float, float, float]:
            r, pt, y = (float(params[f"MC_{a}RATE_{suffix}"]) for a in ("ROLL", "PITCH", "YAW"))
            return (r, pt, y)

        lim = (float(params["MC_RR_INT_LIM"]), float(params["MC_PR_INT_LIM"]), float(params["MC_YR_INT_LIM"]))
        return cls(p=axis("P"), i=axis("I"), d=axis("D"), int_lim=lim)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class RateController:
    """PX4 MulticopterRateControl + RateControl: PID on body rates (FRD) -> normalized torques.

    The torques are not clamped (PX4 allocates them as they are). The integrator stops growing in the
    direction the allocator reported saturated (:meth:`set_saturation_status`, PX4's setSaturationStatus).
    """

    def __init__(self, gains: RateGains, dterm_cutoff_hz: float = 30.0) -> None:
        self.gains = gains
        self.dterm_cutoff_hz = dterm_cutoff_hz
        self.reset()

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._rate_prev: Sequence[float] | None = None
        self._rate_dot = [0.0, 0.0, 0.0]
        self.saturation_positive: tuple[bool, bool, bool] = _NO_SATURATION
        self.saturation_negative: tuple[bool, bool, bool] = _NO_SATURATION

    def set_saturation_status(self, positive: Sequence[bool], negative: Sequence[bool]) -> None:
        """Per axis (roll, pitch, yaw): the allocator could not give more (positive) / less (negative)."""
        self.saturation_positive = (bool(positive[0]), bool(positive[1]), bool(positive[2]))
        self.saturation_negative = (bool(negative[0]), bool(negative[1]), bool(negative[2]))

    def step(
        self, rate_sp_frd: Sequence[float], rate_frd: Sequence[float], dt_s: float, saturated: bool = False
    ) -> tuple[float, float, float]:
        """One PX4 rate-controller cycle. ``saturated`` True freezes every axis both ways for this step
        (on top of the flags of :meth:`set_saturation_status`)."""
        g = self.gains
        rd = self._rate_dot
        if self._rate_prev is not None:
            prev = self._rate_prev
            alpha = dt_s / (dt_s + 1.0 / (2 * math.pi * self.dterm_cutoff_hz))
            rd[0] += alpha * ((rate_frd[0] - prev[0]) / dt_s - rd[0])
            rd[1] += alpha * ((rate_frd[1] - prev[1]) / dt_s - rd[1])
            rd[2] += alpha * ((rate_frd[2] - prev[2]) / dt_s - rd[2])
        self._rate_prev = (rate_frd[0], rate_frd[1], rate_frd[2])
        e0 = rate_sp_frd[0] - rate_frd[0]
        e1 = rate_sp_frd[1] - rate_frd[1]
        e2 = rate_sp_frd[2] - rate_frd[2]
        integ = self.integral
        t0 = g.p[0] * e0 + integ[0] - g.d[0] * rd[0]
        t1 = g.p[1] * e1 + integ[1] - g.d[1] * rd[1]
        t2 = g.p[2] * e2 + integ[2] - g.d[2] * rd[2]
        check = t0 + t1 + t2
        if check - check != 0.0:  # MulticopterRateControl publishes 0 for a non-finite torque
            t0, t1, t2 = (t if math.isfinite(t) else 0.0 for t in (t0, t1, t2))
        if saturated:
            return (t0, t1, t2)
        # rate_control.cpp updateIntegral: no further integration towards a saturated direction
        sp, sn = self.saturation_positive, self.saturation_negative
        if sp is not _NO_SATURATION or sn is not _NO_SATURATION:
            if (sp[0] and e0 > 0.0) or (sn[0] and e0 < 0.0):
                e0 = 0.0
            if (sp[1] and e1 > 0.0) or (sn[1] and e1 < 0.0):
                e1 = 0.0
            if (sp[2] and e2 > 0.0) or (sn[2] and e2 < 0.0):
                e2 = 0.0
        gi, lim = g.i, g.int_lim
        for a, err in ((0, e0), (1, e1), (2, e2)):
            x = err / _I_FACTOR_SCALE
            i_factor = 1.0 - x * x
            if i_factor < 0.0:
                i_factor = 0.0
            v = integ[a] + i_factor * gi[a] * err * dt_s
            if v - v == 0.0:  # PX4 (rate_control.cpp): a NaN (or inf) never reaches the integrator
                la = lim[a]
                integ[a] = -la if v < -la else la if v > la else v
        return (t0, t1, t2)


def _desaturation_gain(u: list[float], d: Sequence[float], u_max: float) -> float:
    """ControlAllocationSequentialDesaturation::computeDesaturationGain, actuator range [0, u_max].

    Every vector used here has |d_i| >= 0.707, so PX4's skip of weak actuators (|d_i| < 0.2) never applies.
    """
    k_min = 0.0
    k_max = 0.0
    for ui, di in zip(u, d, strict=True):
        if ui < 0.0:
            k = (0.0 - ui) / di
        elif ui > u_max:
            k = (u_max - ui) / di
        else:
            continue
        if k < k_min:
            k_min = k
        if k > k_max:
            k_max = k
    return k_min + k_max


def _desaturate(u: list[float], d: Sequence[float], u_max: float, increase_only: bool) -> list[float]:
    """ControlAllocationSequentialDesaturation::desaturateActuators (``increase_only``: only a gain >= 0;
    along the thrust column that only ever lowers thrust)."""
    if min(u) >= 0.0 and max(u) <= u_max:  # nothing saturated: PX4's gains are both 0
        return u
    gain = _desaturation_gain(u, d, u_max)
    if increase_only and gain < 0.0:
        return u
    u = [u[0] + gain * d[0], u[1] + gain * d[1], u[2] + gain * d[2], u[3] + gain * d[3]]
    gain = 0.5 * _desaturation_gain(u, d, u_max)
    return [u[0] + gain * d[0], u[1] + gain * d[1], u[2] + gain * d[2], u[3] + gain * d[3]]


def allocate(
    torque_norm_frd: Sequence[float], thrust_norm: float
) -> tuple[list[float], tuple[float, float, float], float]:
    """PX4's quad-X control allocation with MC_AIRMODE = 0 (module docstring).

    Returns (motor commands in [0, 1], unallocated torque (roll, pitch, yaw) = setpoint - achieved,
    unallocated thrust = setpoint - achieved: positive where the thrust was lowered). Both are exactly 0
    where no motor reached a limit (the mix is then exact).
    """
    roll, pitch, yaw = torque_norm_frd
    r = MIX_ROLL_PITCH * roll
    p = MIX_ROLL_PITCH * pitch
    u1, u2, u3, u4 = thrust_norm - r + p, thrust_norm + r - p, thrust_norm + r + p, thrust_norm - r - p
    if 0.0 <= u1 <= 1.0 and 0.0 <= u2 <= 1.0 and 0.0 <= u3 <= 1.0 and 0.0 <= u4 <= 1.0:
        u1, u2, u3, u4 = u1 + yaw, u2 + yaw, u3 - yaw, u4 - yaw  # mixYaw
        if 0.0 <= u1 <= 1.0 and 0.0 <= u2 <= 1.0 and 0.0 <= u3 <= 1.0 and 0.0 <= u4 <= 1.0:
            return [u1, u2, u3, u4], _ZERO_TORQUE, 0.0
        u = [u1, u2, u3, u4]
    else:  # mixAirmodeDisabled
        u = _desaturate([u1, u2, u3, u4], _THRUST_Z, 1.0, True)
        u = _desaturate(u, _ROLL, 1.0, False)
        u = _desaturate(u, _PITCH, 1.0, False)
        u = [u[0] + yaw, u[1] + yaw, u[2] - yaw, u[3] - yaw]  # mixYaw
    u = _desaturate(u, _YAW, _YAW_MAX, False)
    u = _desaturate(u, _THRUST_Z, 1.0, True)
    u1, u2, u3, u4 = (
        _clamp(u[0], 0.0, 1.0),
        _clamp(u[1], 0.0, 1.0),
        _clamp(u[2], 0.0, 1.0),
        _clamp(u[3], 0.0, 1.0),
    )
    # what the clipped commands produce: the normalized mix's inverse (its columns are orthogonal)
    s12, d12, s34, d34 = u1 + u2, u1 - u2, u3 + u4, u3 - u4
    unallocated = (
        roll - (d34 - d12) * (0.5 * MIX_ROLL_PITCH),
        pitch - (d12 + d34) * (0.5 * MIX_ROLL_PITCH),
        yaw - (s12 - s34) * 0.25,
    )
    return [u1, u2, u3, u4], unallocated, thrust_norm - (s12 + s34) * 0.25


def saturation_flags(
    unallocated_torque: Sequence[float],
) -> tuple[tuple[bool, bool, bool], tuple[bool, bool, bool]]:
    """MulticopterRateControl: unallocated torque -> (positive, negative) saturation flags per axis."""
    x, y, z = unallocated_torque
    if x * x + y * y + z * z < TORQUE_ACHIEVED_NORM_SQ:
        return _NO_SATURATION, _NO_SATURATION
    return (x > FLT_EPSILON, y > FLT_EPSILON, z > FLT_EPSILON), (
        x < -FLT_EPSILON,
        y < -FLT_EPSILON,
        z < -FLT_EPSILON,
    )


def mix(torque_norm_frd: Sequence[float], thrust_norm: float) -> tuple[list[float], bool]:
    """:func:`allocate`, reduced to (motor commands in [0, 1], whether the demand was not achieved:
    PX4's torque_setpoint_achieved or thrust_setpoint_achieved false)."""
    u, (x, y, z), t = allocate(torque_norm_frd, thrust_norm)
    return u, x * x + y * y + z * z >= TORQUE_ACHIEVED_NORM_SQ or t * t >= TORQUE_ACHIEVED_NORM_SQ


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class OnboardCommand:
    """The offboard attitude-rate setpoint as PX4 receives it (MAVLink SET_ATTITUDE_TARGET)."""

    rate_frd_rad_s: tuple[float, float, float]
    thrust_norm: float

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self.rate_frd_rad_s) and math.isfinite(self.thrust_norm)


class Px4Onboard:
    """Rate loop + control allocation, stepped at the physics rate."""

    def __init__(self, gains: RateGains) -> None:
        self.rate_controller = RateController(gains)
        self.unallocated_torque: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        self.rate_controller.reset()
        self.unallocated_torque = (0.0, 0.0, 0.0)

    def step(self, cmd: OnboardCommand, rate_frd: Sequence[float], dt_s: float) -> list[float]:
        rc = self.rate_controller
        torque = rc.step(cmd.rate_frd_rad_s, rate_frd, dt_s)
        u, unallocated, _ = allocate(torque, _clamp(cmd.thrust_norm, 0.0, 1.0))
        self.unallocated_torque = unallocated
        if unallocated is _ZERO_TORQUE:
            rc.saturation_positive = rc.saturation_negative = _NO_SATURATION
        else:
            rc.saturation_positive, rc.saturation_negative = saturation_flags(unallocated)
        return u
