"""Clocks: wall-clock time for real flight, virtual time for the lockstep simulator.

Both give mission time in seconds from their start. The control loop only ever calls ``now()`` and
``sleep_until()``, so the same loop code flies a real vehicle at 40 Hz and a simulated one as fast as
the CPU allows.
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from collections.abc import Callable

from flowdrone_app.core.clock import Clock

__all__ = ["AutopilotClock", "Clock", "VirtualClock", "WallClock"]


class VirtualClock:
    """Time that jumps to each deadline at once. Lockstep: the sim advances its physics to ``now()``.

    ``sleep_until`` hands the event loop to the other tasks (the log writer, the dashboard, the web
    page's senders: all paced by wall time) at least every ``yield_period_s`` of wall time, and at the
    first call; between those it returns at once. A simulated flight ticks every ~0.2 ms, so the others
    still run within a millisecond of wall time, while the ~4 us a round trip through the loop costs is
    not paid on every tick. ``yield_period_s=0`` yields on every call.
    """

    virtual = True

    def __init__(self, start_s: float = 0.0, yield_period_s: float = 0.001) -> None:
        if not (math.isfinite(yield_period_s) and 0.0 <= yield_period_s <= 1.0):
            raise ValueError(f"yield_period_s must be within 0 .. 1 s, got {yield_period_s}")
        self._now = start_s
        self.yield_period_s = yield_period_s
        self._next_yield_wall_s = -math.inf  # the first call yields

    def now(self) -> float:
        return self._now

    async def sleep_until(self, t_s: float) -> None:
        # yield first (when due), so other tasks see the loop's last tick before time moves on
        if time.perf_counter() >= self._next_yield_wall_s:
            await asyncio.sleep(0)
            self._next_yield_wall_s = time.perf_counter() + self.yield_period_s
        if t_s > self._now:
            self._now = t_s


class WallClock:
    """Monotonic wall-clock time from construction (or ``restart()``).

    ``sleep_until`` sleeps in the event loop until ``spin_s`` before the deadline, then yields to the
    loop in a tight loop until it: the loop's timer wakes up to a millisecond late (epoll's resolution,
    plus the scheduler), so the last stretch is spun to keep the control tick's jitter well under a
    millisecond. Other tasks still run while it spins; the cost is about ``spin_s`` of CPU per tick.
    """

    virtual = False

    def __init__(self, spin_s: float = 0.0015) -> None:
        if spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        self.spin_s = spin_s
        self._t0 = time.monotonic()

    def restart(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    async def sleep_until(self, t_s: float) -> None:
        delay = t_s - self.now()
        if delay > self.spin_s:
            await asyncio.sleep(delay - self.spin_s)
        await asyncio.sleep(0)
        while self.now() < t_s:
            await asyncio.sleep(0)


class AutopilotClock:
    """The autopilot's time, followed from its telemetry: PX4 SITL at a speed factor runs ahead of the wall.

    Until :meth:`follow` is given a source, time runs at ``rate_hint`` times the wall from construction.
    A source returns the newest ``(autopilot_s, monotonic_s)``: an autopilot timestamp and when it
    arrived here (``time.monotonic()``). From then on ``now()`` is the newest autopilot time, carried
    forward at the rate the autopilot's clock was seen to run against the wall over the last
    ``window_s`` (``rate_hint`` until that span is seen), offset so that time never jumps at the switch
    and never runs backwards. ``sleep_until`` sleeps the wall time that corresponds. ``now()`` reads only
    stored samples and the monotonic clock: the loop's watchdog thread may call it too.
    """

    virtual = False
    RATE_RANGE = (0.05, 50.0)

    def __init__(self, rate_hint: float = 1.0, spin_s: float = 0.0015, window_s: float = 2.0) -> None:
        lo, hi = self.RATE_RANGE
        if not (math.isfinite(rate_hint) and lo <= rate_hint <= hi):
            raise ValueError(f"rate_hint must be within {lo} .. {hi}, got {rate_hint}")
        if not (math.isfinite(window_s) and 0.2 <= window_s <= 60.0):
            raise ValueError(f"window_s must be within 0.2 .. 60 s, got {window_s}")
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"spin_s must be >= 0, got {spin_s}")
        self.rate_hint = rate_hint
        self.spin_s = spin_s
        self.window_s = window_s
        self._mono0 = time.monotonic()
        self._source: Callable[[], tuple[float, float] | None] | None = None
        self._offset_s = 0.0  # autopilot time - this clock's time
        self._samples: collections.deque[tuple[float, float]] = collections.deque()
        self._last_s = 0.0

    def follow(self, source: Callable[[], tuple[float, float] | None]) -> None:
        """From now on, the autopilot's time (see the class); the first sample sets the offset."""
        self._source = source
        self._offset_s = math.nan

    def rate(self) -> float:
        """How fast the autopilot's clock runs against the wall, as last seen."""
        s = self._samples
        if len(s) >= 2 and s[-1][1] - s[0][1] >= min(0.5, self.window_s):
            r = (s[-1][0] - s[0][0]) / (s[-1][1] - s[0][1])
            lo, hi = self.RATE_RANGE
            return min(max(r, lo), hi)
        return self.rate_hint

    def _poll(self) -> None:
        """The source's newest sample into the window (a reboot of the autopilot starts it over)."""
        sample = self._source() if self._source is not None else None
        if sample is None:
            return
        ap_s, mono_s = float(sample[0]), float(sample[1])
        if not (math.isfinite(ap_s) and math.isfinite(mono_s)):
            return
        s = self._samples
        if s and ap_s < s[-1][0] - 1.0:  # the autopilot's time started over: follow it, without a jump
            s.clear()
            self._offset_s = math.nan
        if not s or (ap_s > s[-1][0] and mono_s > s[-1][1]):
            s.append((ap_s, mono_s))
            while len(s) > 2 and s[-1][1] - s[1][1] >= self.window_s:
                s.popleft()

    def now(self) -> float:
        mono = time.monotonic()
        self._poll()
        if self._samples:
            ap_s, at_mono = self._samples[-1]
            ahead = ap_s + (mono - at_mono) * self.rate()
            if math.isnan(self._offset_s):
                self._offset_s = ahead - max(self._last_s, (mono - self._mono0) * self.rate_hint)
            t = ahead - self._offset_s
        else:
            t = (mono - self._mono0) * self.rate_hint
        if t < self._last_s:
            return self._last_s
        self._last_s = t
        return t

    async def sleep_until(self, t_s: float) -> None:
        while True:
            wall_s = (t_s - self.now()) / self.rate()
            if wall_s <= 0:
                return
            await asyncio.sleep(wall_s - self.spin_s if wall_s > self.spin_s else 0)
