"""What the Pixhawk runs below the offboard interface: PX4's body-rate controller and the mixer.

Input is exactly what MAVSDK's offboard attitude-rate setpoint gives a real PX4: body rates in FRD
(rad/s on the wire) and a normalized collective thrust 0..1. Output is one normalized command per
motor, 0..1, which the motor model turns into a rotor speed.

Motor numbering and geometry follow PX4's quadrotor X (FRD): 1 front-right (CCW), 2 rear-left (CCW),
3 front-left (CW), 4 rear-right (CW). The thrust curve is PX4's THR_MDL_FAC = 1 (thrust proportional to
the command), so normalized thrust maps linearly to newtons.

This runs at the physics rate (240 Hz, 7200 times in one 30 s mission), so it is written on plain
floats: numpy's per-call overhead on 3-vectors would cost more than the arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

_D = 1.0 / math.sqrt(2.0)
MOTOR_POSITIONS_FRD_UNIT = np.array([[_D, _D, 0.0], [-_D, -_D, 0.0], [_D, -_D, 0.0], [-_D, _D, 0.0]])
MOTOR_SPIN_CCW = np.array([1.0, 1.0, -1.0, -1.0])  # +1: counter-clockwise seen from above
# Mixing (FRD torques, unit-normalized like PX4's allocation: a full normalized torque moves the
# motors over half their range). Per motor: (roll, pitch, yaw) factors.
MIX_FACTORS: tuple[tuple[float, float, float], ...] = (
    (-0.5, 0.5, 0.5),
    (0.5, -0.5, 0.5),
    (0.5, 0.5, -0.5),
    (-0.5, -0.5, -0.5),
)
_I_FACTOR_SCALE = math.radians(400.0)  # PX4: the I gain fades for rate errors near 400 deg/s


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
    """PX4 MulticopterRateControl: PID on body rates (FRD) -> normalized torques in [-1, 1]."""

    def __init__(self, gains: RateGains, dterm_cutoff_hz: float = 30.0) -> None:
        self.gains = gains
        self.dterm_cutoff_hz = dterm_cutoff_hz
        self.reset()

    def reset(self) -> None:
        self.integral = [0.0, 0.0, 0.0]
        self._rate_prev: Sequence[float] | None = None
        self._rate_dot = [0.0, 0.0, 0.0]

    def step(
        self, rate_sp_frd: Sequence[float], rate_frd: Sequence[float], dt_s: float, saturated: bool
    ) -> tuple[float, float, float]:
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
        torque = (
            _clamp(g.p[0] * e0 + integ[0] - g.d[0] * rd[0], -1.0, 1.0),
            _clamp(g.p[1] * e1 + integ[1] - g.d[1] * rd[1], -1.0, 1.0),
            _clamp(g.p[2] * e2 + integ[2] - g.d[2] * rd[2], -1.0, 1.0),
        )
        if not saturated:
            for a, err in ((0, e0), (1, e1), (2, e2)):
                i_factor = max(0.0, 1.0 - (err / _I_FACTOR_SCALE) ** 2)
                lim = g.int_lim[a]
                updated = integ[a] + i_factor * g.i[a] * err * dt_s
                if math.isfinite(updated):  # PX4 (rate_control.cpp): a NaN never reaches the integrator
                    integ[a] = _clamp(updated, -lim, lim)
        return torque


def mix(torque_norm_frd: Sequence[float], thrust_norm: float) -> tuple[list[float], bool]:
    """Quad-X mixer with PX4-style desaturation: roll/pitch first, then thrust, yaw last.

    Returns (motor commands in [0, 1], whether the mix saturated).
    """
    roll, pitch, yaw = torque_norm_frd
    # MIX_FACTORS written out: motors 1..4
    r1 = 0.5 * (pitch - roll)
    r2 = -r1
    r3 = 0.5 * (roll + pitch)
    r4 = -r3
    hi = abs(r1) if abs(r1) > abs(r3) else abs(r3)
    lo = -hi
    saturated = False
    if hi - lo > 1.0:  # roll/pitch alone exceed the range: scale them down, centred
        scale = 1.0 / (hi - lo)
        r1, r2, r3, r4 = r1 * scale, r2 * scale, r3 * scale, r4 * scale
        shift = 0.5
        saturated = True
    else:
        shift = thrust_norm
        if hi + shift > 1.0:
            shift = 1.0 - hi
            saturated = True
        elif lo + shift < 0.0:
            shift = -lo
            saturated = True
    u1, u2, u3, u4 = r1 + shift, r2 + shift, r3 + shift, r4 + shift
    # yaw gets only the room that is left
    room = min(1.0 - max(u1, u2, u3, u4), min(u1, u2, u3, u4))
    peak = 0.5 * abs(yaw)
    if peak > room:
        yaw *= max(room, 0.0) / peak
        saturated = True
    y = 0.5 * yaw
    return [
        _clamp(u1 + y, 0.0, 1.0),
        _clamp(u2 + y, 0.0, 1.0),
        _clamp(u3 - y, 0.0, 1.0),
        _clamp(u4 - y, 0.0, 1.0),
    ], saturated


@dataclass(frozen=True, slots=True)
class OnboardCommand:
    """The offboard attitude-rate setpoint as PX4 receives it (MAVLink SET_ATTITUDE_TARGET)."""

    rate_frd_rad_s: tuple[float, float, float]
    thrust_norm: float

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self.rate_frd_rad_s) and math.isfinite(self.thrust_norm)


class Px4Onboard:
    """Rate loop + mixer, stepped at the physics rate."""

    def __init__(self, gains: RateGains) -> None:
        self.rate_controller = RateController(gains)
        self._saturated = False

    def reset(self) -> None:
        self.rate_controller.reset()
        self._saturated = False

    def step(self, cmd: OnboardCommand, rate_frd: Sequence[float], dt_s: float) -> list[float]:
        torque = self.rate_controller.step(cmd.rate_frd_rad_s, rate_frd, dt_s, self._saturated)
        u, self._saturated = mix(torque, _clamp(cmd.thrust_norm, 0.0, 1.0))
        return u
