"""Clocks: wall-clock time for real flight, virtual time for the lockstep simulator.

Both give mission time in seconds from their start. The control loop only ever calls ``now()`` and
``sleep_until()``, so the same loop code flies a real vehicle at 40 Hz and a simulated one as fast as
the CPU allows.
"""

from __future__ import annotations

import asyncio
import math
import time

from flowdrone_app.core.clock import Clock

__all__ = ["Clock", "VirtualClock", "WallClock"]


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
