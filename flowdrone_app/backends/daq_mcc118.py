"""``Mcc118Daq``: the MAST on an MCC118 DAQ HAT, through MCC's ``daqhats`` library (Raspberry Pi only).

``daqhats`` is imported when the DAQ is entered, never at import time, so everything else runs on
machines without it. A continuous scan of channels 0-4 runs at 1 kHz in the board's own buffer; an
acquisition coroutine drains it every ``poll_period_s`` with a non-blocking read
(``a_in_scan_read_numpy(-1, 0)``: all available samples), timestamps the samples on the hardware's
sample clock, and queues them for the control loop's ``read_new()``. A hardware or buffer overrun
(samples lost) is carried on the next block and counted, never hidden.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
from types import ModuleType, TracebackType
from typing import Any, Self

import numpy as np

from flowdrone_app.backends.daq import N_CHANNELS, SAMPLE_RATE_HZ, DaqBlock, DaqError
from flowdrone_app.core.clock import Clock

READ_ALL_AVAILABLE = -1


def import_daqhats() -> ModuleType:
    try:
        return importlib.import_module("daqhats")
    except ImportError as exc:  # the library, or its C library libdaqhats.so.1, is missing
        raise DaqError(
            f"the MCC118 DAQ needs MCC's daqhats library ({exc}); on the Raspberry Pi install MCC's "
            "daqhats (C library and 'pip install daqhats'), or fly with --daq sim / --daq replay:FILE"
        ) from None


class Mcc118Daq:
    name = "mcc118"

    def __init__(
        self,
        clock: Clock,
        address: int = 0,
        channels: tuple[int, ...] = (0, 1, 2, 3, 4),
        rate_hz: float = SAMPLE_RATE_HZ,
        buffer_samples: int = 10_000,
        poll_period_s: float = 0.005,
    ) -> None:
        if len(channels) != N_CHANNELS:
            raise ValueError(f"the MAST has {N_CHANNELS} elements; got channels {channels}")
        self.clock = clock
        self.address = address
        self.channels = channels
        self.rate_hz = rate_hz
        self.buffer_samples = buffer_samples
        self.poll_period_s = poll_period_s
        self.overruns = 0
        self._board: Any = None
        self._task: asyncio.Task[None] | None = None
        self._pending: list[np.ndarray] = []
        self._pending_overrun = False
        self._samples_read = 0
        self._seq = 0
        self._t0 = 0.0
        self._t_mission0: float | None = None

    async def __aenter__(self) -> Self:
        hats = import_daqhats()
        try:
            boards = hats.hat_list(filter_by_id=hats.HatIDs.MCC_118)
        except Exception as exc:  # libdaqhats present but the HAT EEPROMs unreadable, etc.
            raise DaqError(f"cannot list DAQ HATs: {exc}") from None
        if not any(b.address == self.address for b in boards):
            found = ", ".join(str(b.address) for b in boards) or "none"
            raise DaqError(f"no MCC118 board at address {self.address} (MCC118 boards found: {found})")
        self._board = hats.mcc118(self.address)
        mask = sum(1 << c for c in self.channels)
        try:
            self._board.a_in_scan_start(mask, self.buffer_samples, self.rate_hz, hats.OptionFlags.CONTINUOUS)
        except Exception as exc:
            raise DaqError(f"MCC118 at address {self.address}: cannot start the scan: {exc}") from None
        self._t0 = self.clock.now()
        self._task = asyncio.create_task(self._acquire(), name="daq-acquisition")
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._board is not None:
            with contextlib.suppress(Exception):
                self._board.a_in_scan_stop()
            with contextlib.suppress(Exception):
                self._board.a_in_scan_cleanup()
            self._board = None

    def start(self) -> None:
        """Mission time 0 now; samples keep their hardware timing relative to it."""
        self._t_mission0 = self.clock.now()

    def _drain(self) -> None:
        result = self._board.a_in_scan_read_numpy(READ_ALL_AVAILABLE, 0)
        if result.hardware_overrun or result.buffer_overrun:
            self._pending_overrun = True
            self.overruns += 1
        data = np.asarray(result.data, dtype=float)
        if data.size:
            self._pending.append(data.reshape(-1, N_CHANNELS))
        if not result.running and not (result.hardware_overrun or result.buffer_overrun):
            raise DaqError(f"MCC118 at address {self.address}: the scan stopped")

    async def _acquire(self) -> None:
        while True:
            self._drain()
            await asyncio.sleep(self.poll_period_s)

    async def read_new(self) -> DaqBlock:
        if self._board is None:
            raise DaqError("Mcc118Daq used outside 'async with'")
        if self._task is not None and self._task.done() and self._task.exception() is not None:
            raise self._task.exception()  # type: ignore[misc]
        self._drain()
        volts = np.concatenate(self._pending) if self._pending else np.zeros((0, N_CHANNELS))
        self._pending.clear()
        k0 = self._samples_read
        self._samples_read += len(volts)
        # hardware-clocked: sample k was taken at scan start + k / rate
        t_mission0 = self._t_mission0 if self._t_mission0 is not None else self._t0
        t = self._t0 - t_mission0 + np.arange(k0 + 1, k0 + len(volts) + 1) / self.rate_hz
        block = DaqBlock(seq=self._seq, t_s=t, volts=volts, overrun=self._pending_overrun)
        self._pending_overrun = False
        self._seq += 1
        return block
