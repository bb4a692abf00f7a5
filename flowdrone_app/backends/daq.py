"""DAQ backends: sources of the MAST's five voltages at 1 kHz, behind one Protocol.

Each source is an async context manager; ``read_new()`` returns every sample acquired since the last
call as one :class:`DaqBlock` (possibly empty), without blocking the control loop. Implementations:

* :class:`~flowdrone_app.backends.daq_mcc118.Mcc118Daq`: the MCC118 HAT on the Pi (``daqhats``);
* ``sim.daq.SimDaq``: synthetic MAST voltages from the simulator (lockstep with its clock);
* :class:`ReplayDaq`: a recording made by :class:`DaqRecorder` during an earlier flight.

The recording format (``<flight>.daq.npy``) is a standard ``.npy`` float64 array with one row per
sample and the columns of :data:`RECORD_COLUMNS`: mission time, block number, the five voltages and
the block's flags (bit 0: overrun, samples were lost before this block). It is written as the flight
goes; if the flight dies before the header is finalized, :func:`load_recording` recovers the rows
from the file size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Protocol, Self

import numpy as np

from flowdrone_app.runtime.clock import Clock

N_CHANNELS = 5
SAMPLE_RATE_HZ = 1000.0
RECORD_COLUMNS = ("t_s", "block", "v1", "v2", "v3", "v4", "v5", "flags")
FLAG_OVERRUN = 1


class DaqError(RuntimeError):
    """The DAQ cannot be used (library or board missing, bad recording); the message says why."""


@dataclass(frozen=True, slots=True)
class DaqBlock:
    """Samples acquired since the previous block. ``volts`` is (n, 5); ``t_s`` (n,) mission time."""

    seq: int
    t_s: np.ndarray
    volts: np.ndarray
    overrun: bool = False
    truth_air_rel_flu_m_s: np.ndarray | None = None  # simulator only: the true relative air per sample
    truth_wind_enu_m_s: np.ndarray | None = None  # simulator only: the true wind per sample

    @property
    def n(self) -> int:
        return len(self.t_s)


class DaqSource(Protocol):
    name: str

    async def __aenter__(self) -> Self: ...

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...

    def start(self) -> None:
        """Mission time 0 is now: align timestamps with the clock's ``now()``."""

    async def read_new(self) -> DaqBlock:
        """Everything acquired since the last call (never blocks the control loop)."""


class DaqRecorder:
    """Appends every block to ``<path>`` (.npy, float64, columns :data:`RECORD_COLUMNS`)."""

    _HEADER_LEN = 128

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows = 0
        self._fh = path.open("wb")
        self._write_header()

    def _write_header(self) -> None:
        header = {"descr": "<f8", "fortran_order": False, "shape": (self.rows, len(RECORD_COLUMNS))}
        text = repr(header).encode("latin1")
        magic = b"\x93NUMPY\x01\x00"
        pad = self._HEADER_LEN - len(magic) - 2 - len(text) - 1
        blob = magic + (self._HEADER_LEN - len(magic) - 2).to_bytes(2, "little") + text + b" " * pad + b"\n"
        assert len(blob) == self._HEADER_LEN
        pos = self._fh.tell()
        self._fh.seek(0)
        self._fh.write(blob)
        self._fh.seek(max(pos, self._HEADER_LEN))

    def append(self, block: DaqBlock) -> None:
        if block.n == 0:
            return
        rows = np.empty((block.n, len(RECORD_COLUMNS)))
        rows[:, 0] = block.t_s
        rows[:, 1] = block.seq
        rows[:, 2:7] = block.volts
        rows[:, 7] = FLAG_OVERRUN if block.overrun else 0
        self._fh.write(rows.astype("<f8").tobytes())
        self.rows += block.n

    def flush(self) -> None:
        if not self._fh.closed:
            self._fh.flush()

    def close(self) -> None:
        if self._fh.closed:
            return
        self._write_header()
        self._fh.close()


def load_recording(path: Path) -> np.ndarray:
    """Rows (n, 8) of a DAQ recording; recovers the rows of a recording cut short by a crash."""
    if not path.is_file():
        raise DaqError(f"DAQ recording {path} does not exist")
    raw = path.read_bytes()
    if not raw.startswith(b"\x93NUMPY"):
        raise DaqError(f"{path}: not a DAQ recording (.npy magic missing)")
    header_len = DaqRecorder._HEADER_LEN
    data = raw[header_len:]
    width = len(RECORD_COLUMNS)
    n = len(data) // (8 * width)
    if n == 0:
        raise DaqError(f"{path}: recording holds no samples")
    return np.frombuffer(data[: n * 8 * width], dtype="<f8").reshape(n, width).copy()


class ReplayDaq:
    """Plays back a recording block by block, each when the clock reaches its last sample."""

    name = "replay"

    def __init__(self, path: Path, clock: Clock) -> None:
        self.path = Path(path)
        self.clock = clock
        self._rows: np.ndarray | None = None
        self._t0 = 0.0

    async def __aenter__(self) -> Self:
        rows = load_recording(self.path)
        blocks = rows[:, 1]
        cuts = np.flatnonzero(np.diff(blocks)) + 1
        self._blocks = np.split(rows, cuts)
        self._next = 0
        self._rows = rows
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._rows = None

    def start(self) -> None:
        self._t0 = self.clock.now()

    async def read_new(self) -> DaqBlock:
        now = self.clock.now() - self._t0
        out = []
        while self._next < len(self._blocks) and self._blocks[self._next][-1, 0] <= now + 1e-9:
            out.append(self._blocks[self._next])
            self._next += 1
        if not out:
            return DaqBlock(seq=-1, t_s=np.zeros(0), volts=np.zeros((0, N_CHANNELS)))
        rows = np.concatenate(out)
        return DaqBlock(
            seq=int(rows[-1, 1]),
            t_s=rows[:, 0].copy(),
            volts=rows[:, 2:7].copy(),
            overrun=bool(np.any(rows[:, 7].astype(int) & FLAG_OVERRUN)),
        )


def samples_between(t_prev_s: float, t_now_s: float, rate_hz: float = SAMPLE_RATE_HZ) -> np.ndarray:
    """Sample instants k / rate in (t_prev, t_now] (the hardware clock's grid)."""
    k0 = math.floor(t_prev_s * rate_hz + 1e-9) + 1
    k1 = math.floor(t_now_s * rate_hz + 1e-9)
    return np.arange(k0, k1 + 1) / rate_hz
