"""The live telemetry's pub/sub hub: :class:`TelemetryHub` keeps the latest
:class:`~flowdrone_app.core.telemetry_snapshot.TelemetrySnapshot` and hands every one to each observer's
:class:`Subscription`. The observers (the terminal dashboard, the web server) read ``hub.latest`` or
iterate over ``hub.subscribe()``.

Nothing here does I/O or may stop the flight: :meth:`TelemetryHub.publish` is synchronous, O(1) per
subscriber, never blocks and never raises; a slow subscriber loses its oldest snapshots (counted in
``Subscription.dropped``), never the loop's time. The hub lives on the event loop's thread: publish
from the control-loop coroutine, not from another thread. Imports the standard library (asyncio) and
``core.telemetry_snapshot`` only.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from types import TracebackType

from flowdrone_app.core.telemetry_snapshot import TelemetrySnapshot


class Subscription:
    """One observer's view of the hub: an async iterator over the snapshots published since it began.

    Its buffer holds ``maxsize`` snapshots; when the observer lags, the oldest are dropped (counted in
    :attr:`dropped`, or in :attr:`skipped` for a ``conflate`` subscription, one that only ever wants
    the newest). Iteration ends when the hub is closed (after the buffered ones) or this
    subscription is closed. Use as ``async with hub.subscribe() as sub: async for snap in sub: ...``;
    leaving the block (also by cancellation) unsubscribes.
    """

    def __init__(self, hub: TelemetryHub, maxsize: int, conflate: bool = False) -> None:
        if maxsize < 1:
            raise ValueError(f"subscription maxsize must be >= 1, got {maxsize}")
        self._hub = hub
        self._buf: deque[TelemetrySnapshot] = deque(maxlen=maxsize)
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self.conflate = conflate
        self.dropped = 0  # lost because this observer lagged
        self.skipped = 0  # passed over on purpose (get_latest(), or overwritten when conflating)
        self.received = 0

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def pending(self) -> int:
        return len(self._buf)

    def _push(self, snap: TelemetrySnapshot) -> None:
        if len(self._buf) == self._buf.maxlen:
            if self.conflate:
                self.skipped += 1
            else:
                self.dropped += 1
        self._buf.append(snap)
        self._wake()

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    async def _wait(self) -> None:
        while not self._buf:
            if self._closed or self._hub.closed:
                raise StopAsyncIteration
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None

    async def get(self) -> TelemetrySnapshot:
        """The next snapshot (waits for one); StopAsyncIteration once the hub or this is closed."""
        await self._wait()
        self.received += 1
        return self._buf.popleft()

    async def get_latest(self) -> TelemetrySnapshot:
        """The newest snapshot (waits for one), passing over any older ones still buffered."""
        await self._wait()
        self.skipped += len(self._buf) - 1
        snap = self._buf[-1]
        self._buf.clear()
        self.received += 1
        return snap

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> TelemetrySnapshot:
        return await self.get()

    def close(self) -> None:
        """Unsubscribe (idempotent); a pending ``get()`` ends with StopAsyncIteration."""
        if self._closed:
            return
        self._closed = True
        self._hub._remove(self)
        self._buf.clear()
        self._wake()

    async def __aenter__(self) -> Subscription:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class TelemetryHub:
    """The latest snapshot and a fan-out to subscribers. See the module docstring for the rules."""

    def __init__(self, queue_size: int = 8) -> None:
        self.queue_size = queue_size
        self._latest: TelemetrySnapshot | None = None
        self._latest_wall_s = math.nan
        self._subs: list[Subscription] = []
        self._closed = False
        self.published = 0
        self.publish_errors = 0
        self.dropped_closed = 0  # drops of subscribers that have since gone

    @property
    def latest(self) -> TelemetrySnapshot | None:
        return self._latest

    @property
    def latest_age_s(self) -> float:
        """Wall seconds since the latest snapshot was published (NaN before the first)."""
        return time.monotonic() - self._latest_wall_s

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)

    @property
    def dropped(self) -> int:
        """Snapshots lost by lagging subscribers, current and gone."""
        return self.dropped_closed + sum(s.dropped for s in self._subs)

    def publish(self, snapshot: TelemetrySnapshot) -> None:
        """Make ``snapshot`` the latest and hand it to every subscriber. Never blocks, never raises."""
        try:
            self._latest = snapshot
            self._latest_wall_s = time.monotonic()
            self.published += 1
            for sub in self._subs:
                sub._push(snapshot)
        except Exception:  # an observer's problem must never reach the control loop
            self.publish_errors += 1

    def subscribe(
        self, maxsize: int | None = None, *, conflate: bool = False, with_latest: bool = False
    ) -> Subscription:
        """A new subscription (registered at once) with a buffer of ``maxsize`` (default ``queue_size``).

        ``conflate``: the observer only wants the newest snapshot; overwritten ones are not drops.
        ``with_latest``: start with the latest snapshot already published, if any.
        """
        sub = Subscription(self, maxsize or self.queue_size, conflate)
        if self._closed:
            sub._closed = True
            return sub
        self._subs.append(sub)
        if with_latest and self._latest is not None:
            sub._push(self._latest)
        return sub

    def _remove(self, sub: Subscription) -> None:
        try:
            self._subs.remove(sub)
        except ValueError:
            return
        self.dropped_closed += sub.dropped

    def close(self) -> None:
        """The flight is over: subscribers get what is buffered, then their iteration ends."""
        self._closed = True
        for sub in self._subs:
            sub._wake()
