"""The control loop's dead-man switch, in a thread of its own.

MAVSDK re-sends the last offboard setpoint every 50 ms by itself: a control loop that hangs (a blocking
call, a coroutine that never returns, an event loop starved by something else) would leave the vehicle
flying a stale command. The watchdog cannot be a coroutine, since a stalled event loop would stall it
too: it is a daemon thread that the loop kicks every tick. When no kick came for one period plus the
margin, it calls ``on_trip(reason)`` once from its own thread (the vehicle's ``emergency_stop``: stop
offboard, which is Hold on PX4, then land), and the loop, if it ever resumes, sees ``tripped`` and
ends the flight.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class LoopWatchdog:
    def __init__(
        self,
        period_s: float,
        margin_s: float,
        on_trip: Callable[[str], None],
        poll_s: float | None = None,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        if period_s <= 0 or margin_s <= 0:
            raise ValueError(f"LoopWatchdog: period and margin must be > 0, got {period_s}, {margin_s}")
        self.period_s = period_s
        self.margin_s = margin_s
        self.on_trip = on_trip
        self.poll_s = poll_s if poll_s is not None else min(0.01, margin_s / 4)
        self._now = monotonic
        self._last_kick = 0.0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.tripped: str | None = None  # the reason, once tripped
        self.worst_gap_s = 0.0  # longest time between kicks seen (s)

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("LoopWatchdog already started")
        self._last_kick = self._now()
        self._thread = threading.Thread(target=self._run, name="flowdrone-loop-watchdog", daemon=True)
        self._thread.start()

    def kick(self) -> None:
        """The loop is alive (call once per tick)."""
        now = self._now()
        gap = now - self._last_kick
        if gap > self.worst_gap_s:
            self.worst_gap_s = gap
        self._last_kick = now

    def stop(self) -> None:
        """Disarm (the loop ended normally); idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        limit = self.period_s + self.margin_s
        while not self._stop.wait(self.poll_s):
            late = self._now() - self._last_kick
            if late > limit:
                self.tripped = (
                    f"control loop stalled: no tick for {late * 1e3:.0f} ms "
                    f"(period {self.period_s * 1e3:.0f} ms + margin {self.margin_s * 1e3:.0f} ms)"
                )
                self.on_trip(self.tripped)
                return
