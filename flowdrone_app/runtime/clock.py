"""Clocks: wall-clock time for real flight, virtual time for the lockstep simulator.

Both give mission time in seconds from their start. The control loop only ever calls ``now()`` and
``sleep_until()``, so the same loop code flies a real vehicle at 40 Hz and a simulated one as fast as
the CPU allows.
"""

from __future__ import annotations

import asyncio
import time

from flowdrone_app.core.clock import Clock

__all__ = ["Clock", "VirtualClock", "WallClock"]


class VirtualClock:
    """Time that jumps to each deadline at once. Lockstep: the sim advances its physics to ``now()``."""

    virtual = True

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = start_s

    def now(self) -> float:
        return self._now

    async def sleep_until(self, t_s: float) -> None:
        # yield first, so other tasks see the loop's last tick before time moves on
        await asyncio.sleep(0)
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
