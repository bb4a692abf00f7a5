"""The flight envelope: what no controller, learned or mis-set, may fly the vehicle out of.

PX4's geofence and failure-detector thinking, checked every control tick on the state estimate, before
the controller runs (pure: values in, a verdict out):

* **Controller envelope** (``FDE_*``: FlowDrone's, PX4 has no such layer). Position error from the
  setpoint (predicted ``FDE_LOOKAHEAD`` seconds ahead from the velocity away from it: its growth), tilt,
  body rate and an altitude floor. A controller other than the baseline that leaves it hands control to
  the unclipped PX4 baseline at once, for the rest of the flight (latched, as PX4's failsafes are). The
  baseline, or whoever is in charge, then has ``FDE_RECOVER_T`` seconds to bring the vehicle back inside.
* **Hard limits** (PX4's names and meanings): ``GF_MAX_HOR_DIST`` from the hover point, ``GF_MAX_VER_DIST``
  above home, ``FD_FAIL_R`` / ``FD_FAIL_P`` held for ``FD_FAIL_R_TTRI`` / ``FD_FAIL_P_TTRI``, a state
  estimate that is not finite, or no recovery within ``FDE_RECOVER_T``: the flight ends, and a real vehicle
  is put in Hold, then Land.

Tilt and body rate are checked as they are: their tick-to-tick growth in turbulence is too noisy to
predict from (measured in normal flights: a 0.5 s lookahead on the body rate read 250-280 deg/s where the
rate itself never passed 52 deg/s). The position error's growth comes from the velocity estimate, which is
smooth, and is what catches a flyaway early.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from flowdrone_app.core.types import PositionSetpoint, VehicleState


@dataclass(frozen=True, slots=True)
class EnvelopeLimits:
    max_hor_dist_m: float  # GF_MAX_HOR_DIST
    max_ver_dist_m: float  # GF_MAX_VER_DIST
    fail_roll_rad: float  # FD_FAIL_R
    fail_pitch_rad: float  # FD_FAIL_P
    fail_roll_ttri_s: float  # FD_FAIL_R_TTRI
    fail_pitch_ttri_s: float  # FD_FAIL_P_TTRI
    max_pos_err_m: float  # FDE_POS_ERR
    max_tilt_rad: float  # FDE_TILT
    max_rate_rad_s: float  # FDE_RATE
    min_alt_m: float  # FDE_MIN_ALT
    lookahead_s: float  # FDE_LOOKAHEAD
    recover_s: float  # FDE_RECOVER_T

    @classmethod
    def from_params(cls, p: Mapping[str, float]) -> EnvelopeLimits:
        """From the PX4-style parameters of ``EnvelopeConfig`` (degrees where PX4 uses degrees)."""
        return cls(
            max_hor_dist_m=p["GF_MAX_HOR_DIST"],
            max_ver_dist_m=p["GF_MAX_VER_DIST"],
            fail_roll_rad=math.radians(p["FD_FAIL_R"]),
            fail_pitch_rad=math.radians(p["FD_FAIL_P"]),
            fail_roll_ttri_s=p["FD_FAIL_R_TTRI"],
            fail_pitch_ttri_s=p["FD_FAIL_P_TTRI"],
            max_pos_err_m=p["FDE_POS_ERR"],
            max_tilt_rad=math.radians(p["FDE_TILT"]),
            max_rate_rad_s=math.radians(p["FDE_RATE"]),
            min_alt_m=p["FDE_MIN_ALT"],
            lookahead_s=p["FDE_LOOKAHEAD"],
            recover_s=p["FDE_RECOVER_T"],
        )


@dataclass(frozen=True, slots=True)
class EnvelopeVerdict:
    """One tick's verdict. ``outside``: the reason the vehicle is outside the controller envelope ("" when
    inside): a controller other than the baseline must hand control back. ``terminate``: the reason the
    flight must end now (Hold, then Land), "" when it may go on."""

    outside: str = ""
    terminate: str = ""


INSIDE = EnvelopeVerdict()


@dataclass
class FlightEnvelope:
    """Checks each tick's state against the limits; remembers what happened for the flight's result."""

    limits: EnvelopeLimits
    home_alt_m: float = 0.0  # the altitude GF_MAX_VER_DIST and FDE_MIN_ALT count from (ENU z of home)
    widened: tuple[str, ...] = ()  # the limits set wider than their defaults (warned of in the result)
    events: list[dict[str, Any]] = field(default_factory=list)
    first_left: str = ""
    first_left_t_s: float | None = None
    ticks_outside: int = 0
    terminated: str = ""
    terminated_t_s: float | None = None
    handed_back: str = ""  # why the policy monitor (core.policy_monitor) handed a policy back
    handed_back_t_s: float | None = None
    _outside_since: float | None = None
    _roll_since: float | None = None
    _pitch_since: float | None = None

    MAX_EVENTS = 50  # a flight that goes in and out every tick still gets a readable sidecar

    def reset(self) -> None:
        self.events.clear()
        self.first_left, self.first_left_t_s, self.ticks_outside, self.terminated = "", None, 0, ""
        self.terminated_t_s = None
        self.handed_back, self.handed_back_t_s = "", None
        self._outside_since = self._roll_since = self._pitch_since = None

    @property
    def left(self) -> bool:
        return self.first_left_t_s is not None

    def _event(self, t_s: float, kind: str, text: str) -> None:
        if len(self.events) < self.MAX_EVENTS:
            self.events.append({"t_s": round(t_s, 3), "kind": kind, "text": text})

    def _terminate(self, t_s: float, reason: str) -> EnvelopeVerdict:
        self.terminated, self.terminated_t_s = reason, t_s
        self._event(t_s, "envelope-terminate", reason)
        return EnvelopeVerdict(outside=reason, terminate=reason)

    def note_handed_back(self, t_s: float, reason: str) -> None:
        """The policy monitor handed the policy back (what it commanded, not where the vehicle is): the
        flight's result says so as it says the envelope was left."""
        if not self.handed_back:
            self.handed_back, self.handed_back_t_s = reason, t_s
            self._event(t_s, "policy-handed-back", reason)

    def end(self, t_s: float, reason: str) -> str:
        """The flight must end for ``reason`` (found outside the envelope's own checks: a late command
        link); returns it, as the termination's reason."""
        if not self.terminated:
            self._terminate(t_s, reason)
        return self.terminated

    def check(self, t_s: float, state: VehicleState, setpoint: PositionSetpoint) -> EnvelopeVerdict:
        lim = self.limits
        if not state.is_finite():
            return self._terminate(t_s, "state estimate not finite")
        p, v, sp = state.pos_enu_m.tolist(), state.vel_enu_m_s.tolist(), setpoint.pos_enu_m.tolist()
        ex, ey, ez = p[0] - sp[0], p[1] - sp[1], p[2] - sp[2]
        hor = math.hypot(ex, ey)
        alt = p[2] - self.home_alt_m
        if hor > lim.max_hor_dist_m:
            return self._terminate(
                t_s, f"GF_MAX_HOR_DIST: {hor:.2f} m from the hover point (limit {lim.max_hor_dist_m:g} m)"
            )
        if alt > lim.max_ver_dist_m:
            return self._terminate(
                t_s, f"GF_MAX_VER_DIST: {alt:.2f} m above home (limit {lim.max_ver_dist_m:g} m)"
            )
        kin = state.kinematics
        if not 0.9 < kin.quat_norm < 1.1:
            return self._terminate(t_s, f"attitude estimate not a unit quaternion (norm {kin.quat_norm:.3g})")
        roll, pitch, _yaw = kin.euler_rad
        tilt = kin.tilt_rad
        self._roll_since = _held(self._roll_since, abs(roll) > lim.fail_roll_rad, t_s)
        self._pitch_since = _held(self._pitch_since, abs(pitch) > lim.fail_pitch_rad, t_s)
        if self._roll_since is not None and t_s - self._roll_since >= lim.fail_roll_ttri_s:
            return self._terminate(
                t_s,
                f"FD_FAIL_R: roll {math.degrees(roll):.0f} deg for {t_s - self._roll_since:.2f} s "
                f"(limit {math.degrees(lim.fail_roll_rad):.0f} deg)",
            )
        if self._pitch_since is not None and t_s - self._pitch_since >= lim.fail_pitch_ttri_s:
            return self._terminate(
                t_s,
                f"FD_FAIL_P: pitch {math.degrees(pitch):.0f} deg for {t_s - self._pitch_since:.2f} s "
                f"(limit {math.degrees(lim.fail_pitch_rad):.0f} deg)",
            )
        outside = self._controller_envelope(state, setpoint, ex, ey, ez, v, tilt, alt)
        if not outside:
            if self._outside_since is not None:
                self._event(t_s, "envelope-inside", "back inside the controller envelope")
            self._outside_since = None
            return INSIDE
        self.ticks_outside += 1
        if self._outside_since is None:
            self._outside_since = t_s
            self._event(t_s, "envelope-left", outside)
            if self.first_left_t_s is None:
                self.first_left, self.first_left_t_s = outside, t_s
        if t_s - self._outside_since >= lim.recover_s:
            return self._terminate(
                t_s, f"FDE_RECOVER_T: not back inside within {lim.recover_s:g} s ({outside})"
            )
        return EnvelopeVerdict(outside=outside)

    def _controller_envelope(
        self,
        state: VehicleState,
        setpoint: PositionSetpoint,
        ex: float,
        ey: float,
        ez: float,
        v: list[float],
        tilt: float,
        alt: float,
    ) -> str:
        lim = self.limits
        err = math.sqrt(ex * ex + ey * ey + ez * ez)
        if err > 1e-9:
            vff = setpoint.vel_ff_enu_m_s.tolist()
            growth = max(0.0, (ex * (v[0] - vff[0]) + ey * (v[1] - vff[1]) + ez * (v[2] - vff[2])) / err)
        else:
            growth = 0.0
        predicted = err + growth * lim.lookahead_s
        if predicted > lim.max_pos_err_m:
            return (
                f"FDE_POS_ERR: position error {err:.2f} m growing {growth:.1f} m/s, "
                f"{predicted:.2f} m in {lim.lookahead_s:g} s (limit {lim.max_pos_err_m:g} m)"
            )
        if tilt > lim.max_tilt_rad:
            return (
                f"FDE_TILT: tilt {math.degrees(tilt):.0f} deg "
                f"(limit {math.degrees(lim.max_tilt_rad):.0f} deg)"
            )
        r = state.rate_flu_rad_s.tolist()
        rate = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
        if rate > lim.max_rate_rad_s:
            return (
                f"FDE_RATE: body rate {math.degrees(rate):.0f} deg/s "
                f"(limit {math.degrees(lim.max_rate_rad_s):.0f} deg/s)"
            )
        if alt < lim.min_alt_m:
            return f"FDE_MIN_ALT: {alt:.2f} m above home (floor {lim.min_alt_m:g} m)"
        return ""

    def summary(self) -> dict[str, Any]:
        """What the flight's result says of the envelope."""
        return {
            "left": self.left,
            "first_left_at_s": None if self.first_left_t_s is None else round(self.first_left_t_s, 6),
            "first_reason": self.first_left or None,
            "ticks_outside": self.ticks_outside,
            "terminated": self.terminated or None,
            "terminated_at_s": None if self.terminated_t_s is None else round(self.terminated_t_s, 6),
            "handed_back": self.handed_back or None,
            "handed_back_at_s": None if self.handed_back_t_s is None else round(self.handed_back_t_s, 6),
            "events": list(self.events),
            "widened": list(self.widened),
        }


def _held(since: float | None, exceeded: bool, t_s: float) -> float | None:
    """The time a condition has held since (None when it does not hold now)."""
    if not exceeded:
        return None
    return t_s if since is None else since
