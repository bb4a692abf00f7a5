"""What every part that keeps time needs of a clock: mission time in seconds, and a way to wait for it.

Only the Protocol lives here, low in the layers, so that the backends and the simulator can take a clock
without reaching up into the runtime; the clocks themselves (``VirtualClock`` for the lockstep simulator,
``WallClock`` for real flight) are ``flowdrone_app.runtime.clock``'s.
"""

from __future__ import annotations

from typing import Protocol


class Clock(Protocol):
    virtual: bool  # True: time jumps to each deadline (lockstep simulation); False: the wall's

    def now(self) -> float: ...

    async def sleep_until(self, t_s: float) -> None: ...
