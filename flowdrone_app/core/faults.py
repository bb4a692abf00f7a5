"""Faults injected on purpose, for drills and tests, as PX4's MAV_CMD_INJECT_FAILURE names them.

A fault is ``TARGET:TYPE@T:S``: from mission time T for S seconds, TARGET fails in the manner TYPE.
PX4's failure types (``FAILURE_TYPE``): off, stuck, garbage, wrong, slow, delayed, intermittent. What
each means for each target:

========== ====================================================================================
target     types
========== ====================================================================================
mast0-4    one MAST channel: off (0 V), stuck (holds its last value), garbage (uniform noise over
mast       the ADC range), wrong (+0.3 V offset), slow (a 0.2 s low-pass), delayed (0.1 s late),
           intermittent (NaN half the time, in 50 ms bursts); ``mast`` is all five at once
daq        the acquisition: off (no blocks arrive), delayed (blocks arrive 0.1 s late), intermittent
           (every other tick's block is lost), overrun (blocks flagged as overrun by the board)
policy     the learned residual: off (it raises, as a crashed process would), garbage (NaN and
           infinite actions), wrong (its largest action, every axis), slow (30 ms a call, over the
           residual controller's 10 ms budget)
estimator  the wind estimate: off (invalid), stuck (holds the last estimate), garbage (1e3 m/s),
           wrong (3 m/s added against the gust axis, marked valid: what only the envelope bounds)
link       the MAVLink link of ``flowdrone sim-vehicle``: off (it drops the setpoints), delayed
           (they reach its rate loop 0.3 s late), intermittent (every other one dropped)
loop       the control loop: slow (its thread blocks for S seconds: the watchdog's drill)
========== ====================================================================================

``stall@T:S`` is the older spelling of ``loop:slow@T:S``. Pure: values in, values out.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

# a plain decimal number of seconds: float() would also take "14_0" (140), "nan", "inf" and " 1e3"
_SECONDS = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")

FAILURE_TYPES = ("off", "stuck", "garbage", "wrong", "slow", "delayed", "intermittent")

TARGET_TYPES: dict[str, tuple[str, ...]] = {
    **{f"mast{i}": FAILURE_TYPES for i in range(5)},
    "mast": FAILURE_TYPES,
    "daq": ("off", "delayed", "intermittent", "overrun"),
    "policy": ("off", "garbage", "wrong", "slow"),
    "estimator": ("off", "stuck", "garbage", "wrong"),
    "link": ("off", "delayed", "intermittent"),
    "loop": ("slow",),
}

MAX_FAULT_S = 600.0  # a mission's length at most
LINK_DELAY_S = 0.3  # link:delayed: how late each setpoint reaches the rate loop (both simulated vehicles)


class FaultSpecError(ValueError):
    """A fault that cannot be parsed or does not exist; the message says what is accepted."""


@dataclass(frozen=True, slots=True)
class Fault:
    target: str
    kind: str
    at_s: float
    for_s: float

    @property
    def channel(self) -> int | None:
        """The MAST channel of a ``mastN`` fault; None for every other target (``mast``: all)."""
        return int(self.target[4:]) if self.target.startswith("mast") and self.target != "mast" else None

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.at_s + self.for_s

    @property
    def text(self) -> str:
        return f"{self.target}:{self.kind}@{self.at_s:g}:{self.for_s:g}"

    @classmethod
    def parse(cls, text: str) -> Fault:
        usage = (
            f"--inject-fault {text!r}: expected TARGET:TYPE@T:S (from mission time T s for S s), "
            f"e.g. mast2:stuck@12:5 or policy:off@14:2 (stall@T:S: loop:slow@T:S); "
            f"targets {', '.join(TARGET_TYPES)}"
        )
        head, at_sign, when = text.strip().partition("@")
        if not at_sign:
            raise FaultSpecError(usage)
        if head == "stall":  # the watchdog drill's older name
            head = "loop:slow"
        target, colon, kind = head.partition(":")
        if not colon or target not in TARGET_TYPES:
            raise FaultSpecError(usage)
        if kind not in TARGET_TYPES[target]:
            raise FaultSpecError(
                f"--inject-fault {text!r}: {target} fails as {', '.join(TARGET_TYPES[target])}; not {kind!r}"
            )
        at_text, colon, for_text = when.partition(":")
        if not (_SECONDS.fullmatch(at_text) and _SECONDS.fullmatch(for_text)):
            raise FaultSpecError(usage)
        at_s, for_s = float(at_text), float(for_text)
        if not colon or not (math.isfinite(at_s) and math.isfinite(for_s)):
            raise FaultSpecError(usage)
        if not 0.0 <= at_s <= MAX_FAULT_S or not 0.0 < for_s <= MAX_FAULT_S:
            raise FaultSpecError(
                f"--inject-fault {text!r}: T must be in [0, {MAX_FAULT_S:g}] s "
                f"and S in (0, {MAX_FAULT_S:g}] s"
            )
        return cls(target, kind, at_s, for_s)


# the controllers that fly a learned policy: a policy:* drill has nothing to fail in the others (the MAST,
# the DAQ and the estimator run, and are logged, whoever flies)
POLICY_CONTROLLERS = frozenset({"wind-aware", "wind-unaware"})


def never_fires_in(fault: Fault, mission_s: float, *, virtual_clock: bool) -> str:
    """Why ``fault`` cannot fire in a mission of ``mission_s`` seconds ("" when it can): a drill that never
    fires reports a pass it has not earned."""
    if fault.at_s >= mission_s:
        return f"starts at {fault.at_s:g} s, when the mission ({mission_s:g} s) is over: it would never fire"
    if fault.target == "loop" and virtual_clock:
        return (
            "the loop watchdog runs on a real-time clock only (a blocked thread does not move virtual "
            "time): add --realtime, or fly over MAVLink"
        )
    return ""


def never_fires_for(fault: Fault, controller: str) -> str:
    """Why ``fault`` has nothing to fail in a flight of ``controller`` ("" when it has)."""
    if fault.target == "policy" and controller not in POLICY_CONTROLLERS:
        return (
            f"the {controller} controller flies no learned policy (those that do: "
            f"{', '.join(sorted(POLICY_CONTROLLERS))})"
        )
    return ""


def faults_for(faults: tuple[Fault, ...] | list[Fault], *targets: str) -> tuple[Fault, ...]:
    """The faults aimed at any of ``targets`` (a prefix ``mast`` matches every channel)."""
    return tuple(
        f
        for f in faults
        if any(f.target == t or (t == "mast" and f.target.startswith("mast")) for t in targets)
    )
