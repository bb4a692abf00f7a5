"""DAQ backends: sources of the MAST's five voltages at 1 kHz, behind one Protocol.

Each source is an async context manager; ``read_new()`` returns every sample acquired since the last
call as one :class:`DaqBlock` (possibly empty), without blocking the control loop. Implementations:

* :class:`~flowdrone_app.backends.daq_mcc118.Mcc118Daq`: the MCC118 HAT on the Pi (``daqhats``);
* ``sim.daq.SimDaq``: synthetic MAST voltages from the simulator (lockstep with its clock);
* :class:`ReplayDaq`: a recording made by :class:`DaqRecorder` during an earlier flight.

The recording format (``<flight>.daq.npy``) is a standard ``.npy`` float64 array with one row per
sample and the columns of :data:`RECORD_COLUMNS`: mission time, block number, the five voltages and
the block's flags (bit 0: overrun, samples were lost before this block). It is written as the flight
goes, its header's row count kept right at every flush; if the flight dies in between,
:func:`load_recording` recovers the complete rows from the file size. A disk that fills stops the
recording, never the flight (:attr:`DaqRecorder.storage` says what was lost).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import os
import threading
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Protocol, Self

import numpy as np
from numpy.lib import format as npformat

from flowdrone_app.core.storage import DiskRecord
from flowdrone_app.core.clock import Clock
from flowdrone_app.core.types import N_CHANNELS, SAMPLE_RATE_HZ, DaqBlock

__all__ = [  # the DAQ vocabulary lives in the core (the estimator reads blocks too); re-exported here
    "N_CHANNELS",
    "SAMPLE_RATE_HZ",
    "DaqBlock",
    "DaqError",
    "DaqRecorder",
    "DaqSource",
    "ReplayDaq",
    "load_recording",
    "samples_between",
    "write_all",
]
RECORD_COLUMNS = ("t_s", "block", "v1", "v2", "v3", "v4", "v5", "flags")
FLAG_OVERRUN = 1
SAMPLE_RATE_TOLERANCE = 0.05  # a recording's rate (median sample spacing) may be off by this fraction

log = logging.getLogger(__name__)


class DaqError(RuntimeError):
    """The DAQ cannot be used (library or board missing, bad recording); the message says why."""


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
    """Appends every block to ``<path>`` (.npy, float64, columns :data:`RECORD_COLUMNS`).

    Blocks are buffered and written at :meth:`flush` (the logger's period); each flush writes whole rows
    and then rewrites the fixed 128-byte header with the row count, so the file is a valid ``.npy`` of the
    rows in it at any time. A disk that fails (full, say) stops the recording, not the flight: nothing
    here raises for the disk; :attr:`storage` says why, from when and how many samples were lost.
    """

    _HEADER_LEN = 128
    _ROW_BYTES = 8 * len(RECORD_COLUMNS)
    _MAX_BUFFERED_ROWS = 20_000  # written at once past this, should flush() not come (20 s at 1 kHz)

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows = 0  # complete rows in the file (what its header says)
        self._lost_in_append = 0  # samples appended after the stop (the appending thread only)
        self._lost_in_flush = 0  # samples whose write failed, or taken after the stop (under the lock)
        self._fd: int | None = None
        self._buf: list[tuple[np.ndarray, int, np.ndarray, bool]] = []  # (t_s, seq, volts, overrun)
        self._buf_rows = 0
        self._lock = threading.Lock()  # append and flush may run in different threads
        self._disk = DiskRecord("DAQ recording", str(path))
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
            self._write_header()
        except OSError as exc:
            if self._fd is not None:
                with contextlib.suppress(OSError):
                    os.close(self._fd)
                self._fd = None
            with contextlib.suppress(OSError):
                path.unlink()
            self._stop(exc, "cannot create the recording: ")

    def _header(self) -> bytes:
        header = {"descr": "<f8", "fortran_order": False, "shape": (self.rows, len(RECORD_COLUMNS))}
        text = repr(header).encode("latin1")
        magic = b"\x93NUMPY\x01\x00"
        pad = self._HEADER_LEN - len(magic) - 2 - len(text) - 1
        blob = magic + (self._HEADER_LEN - len(magic) - 2).to_bytes(2, "little") + text + b" " * pad + b"\n"
        assert len(blob) == self._HEADER_LEN
        return blob

    def _write_header(self) -> None:
        """The header at offset 0: rewriting it never needs disk space."""
        assert self._fd is not None
        write_all(self._fd, self._header(), 0)

    def append(self, block: DaqBlock) -> None:
        """Queues the block for the next :meth:`flush` (its arrays are kept, not copied: a block is never
        changed once delivered; the rows are assembled at the flush, for all queued blocks at once)."""
        n = len(block.t_s)
        if n == 0:
            return
        if self._disk.stopped:
            self._lost_in_append += n
            return
        if block.volts.shape != (n, N_CHANNELS) or block.t_s.ndim != 1:  # here, not at the flush
            shapes = f"t_s {block.t_s.shape}, volts {block.volts.shape}"
            raise ValueError(f"DAQ block {block.seq}: {shapes}, expected ({n},) and ({n}, {N_CHANNELS})")
        with self._lock:
            self._buf.append((block.t_s, block.seq, block.volts, block.overrun))
            self._buf_rows += n
        if self._buf_rows >= self._MAX_BUFFERED_ROWS:
            self.flush()

    def _rows(self) -> np.ndarray:
        """The queued blocks as one (n, 8) array of :data:`RECORD_COLUMNS` (under the lock)."""
        buf = self._buf
        lengths = [len(t) for t, _seq, _v, _o in buf]
        rows = np.empty((sum(lengths), len(RECORD_COLUMNS)), dtype="<f8")
        rows[:, 0] = np.concatenate([t for t, _seq, _v, _o in buf])
        rows[:, 1] = np.repeat([seq for _t, seq, _v, _o in buf], lengths)
        rows[:, 2:7] = np.concatenate([v for _t, _seq, v, _o in buf])
        rows[:, 7] = np.repeat([FLAG_OVERRUN if o else 0 for _t, _seq, _v, o in buf], lengths)
        return rows

    def flush(self) -> None:
        """Write the buffered rows, whole rows only, and the header's new row count."""
        with self._lock:
            if not self._buf:
                return
            rows = self._rows()
            self._buf, self._buf_rows = [], 0
            if self._disk.stopped or self._fd is None:
                self._lost_in_flush += len(rows)
                return
            data = rows.tobytes()
            start = self._HEADER_LEN + self.rows * self._ROW_BYTES
            try:
                write_all(self._fd, data, start)
            except OSError as exc:
                written = getattr(exc, "written", 0)
                complete = written // self._ROW_BYTES
                extra = ""
                try:
                    os.ftruncate(self._fd, start + complete * self._ROW_BYTES)  # a partial row goes
                except OSError as exc2:
                    extra = f"; the partial row could not be cut off: {exc2.strerror}"
                self.rows += complete
                self._lost_in_flush += len(rows) - complete
                if complete:
                    self._disk.last_t = float(rows[complete - 1, 0])
                self._disk.stop_t = float(rows[complete, 0])
                self._stop(exc, suffix=extra)
                self._header_best_effort()
                return
            self.rows += len(rows)
            self._disk.last_t = float(rows[-1, 0])
            try:
                self._write_header()
            except OSError as exc:
                self._disk.stop_t = float(rows[-1, 0])
                self._stop(exc, "cannot update the header: ")

    def _header_best_effort(self) -> None:
        if self._fd is None:
            return
        try:
            self._write_header()
        except OSError as exc:
            self._disk.reason = f"{self._disk.reason}; the header could not be updated: {exc.strerror}"

    def _stop(self, exc: OSError, prefix: str = "", suffix: str = "") -> None:
        log.error("%s, %d samples in the file", self._disk.stop(exc, prefix, suffix), self.rows)

    @property
    def rows_lost(self) -> int:
        """Samples appended that are not in the file (the recording had stopped, or their write failed)."""
        return self._lost_in_append + self._lost_in_flush

    @property
    def storage(self) -> dict[str, Any]:
        """What reached the disk, with the keys of ``FlightLog.storage`` (rows are samples): ``ok``,
        ``reason``, ``errno``, ``logging_stopped_at_t_s`` (mission time of the first sample lost),
        ``last_logged_t_s``, ``rows_written`` (in the file, and in its header), ``rows_lost``."""
        return self._disk.status(self.rows, self.rows_lost)

    def close(self) -> None:
        """Write what is buffered and close; never raises for the disk."""
        self.flush()
        with self._lock:
            if self._fd is None:
                return
            fd, self._fd = self._fd, None
        try:
            os.close(fd)
        except OSError as exc:
            if not self._disk.stopped:
                self._stop(exc, "closing: ")


def write_all(fd: int, data: bytes, offset: int | None = None) -> int:
    """Write ``data`` (at ``offset``, else at the file position); returns the bytes written. On an error
    after a short write, the OSError carries ``written``: how many bytes did reach the file. The DAQ
    recording and the flight log both write through it."""
    view = memoryview(data)
    done = 0
    try:
        while done < len(view):
            n = os.write(fd, view[done:]) if offset is None else os.pwrite(fd, view[done:], offset + done)
            if n <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            done += n
    except OSError as exc:
        exc.written = done  # type: ignore[attr-defined]
        raise
    return done


def _bad(path: Path, what: str) -> DaqError:
    return DaqError(f"DAQ recording {path}: {what}")


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def load_recording(path: Path) -> np.ndarray:
    """Rows (n, 8) of a DAQ recording, checked; recovers the rows of a recording cut short by a crash.

    The real ``.npy`` header is read (versions 1.0 and 2.0): float64 little-endian (``<f8``), C order,
    2-D with the :data:`RECORD_COLUMNS` columns. The rows are the complete rows the file holds, whatever
    the header's row count says (0 or too many: the recorder died before updating it; a partial last row
    is dropped). Then: ``t_s`` finite and strictly increasing (one time per sample), at
    :data:`SAMPLE_RATE_HZ` within 5 % (median spacing); ``block`` whole numbers >= 0, never decreasing;
    ``flags`` whole numbers >= 0; voltages finite or NaN (a NaN is a recorded sensor fault, which the
    estimator flags; an infinity no ADC gives: the file is damaged). Raises :class:`DaqError` naming the
    file and what is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise DaqError(f"DAQ recording {path} does not exist")
    width = len(RECORD_COLUMNS)
    try:
        with path.open("rb") as fh:
            shape = _read_header(path, fh)
            data = fh.read()
    except OSError as exc:
        raise _bad(path, f"cannot read: {exc.strerror or exc}") from None
    n = len(data) // (8 * width)
    if n == 0:
        raise _bad(path, "recording holds no samples")
    if shape[0] != n:
        log.info("DAQ recording %s: the header says %d samples, %d are in the file", path, shape[0], n)
    rows = np.frombuffer(data, dtype="<f8", count=n * width).reshape(n, width).copy()
    _check_rows(path, rows)
    return rows


def _read_header(path: Path, fh: BinaryIO) -> tuple[int, ...]:
    """The shape in the ``.npy`` header, checked to be a recording's; leaves ``fh`` at the data."""
    try:
        version = npformat.read_magic(fh)
    except ValueError:
        raise _bad(path, "not a DAQ recording (.npy magic missing)") from None
    readers = {(1, 0): npformat.read_array_header_1_0, (2, 0): npformat.read_array_header_2_0}
    if version not in readers:
        raise _bad(path, f".npy format version {version[0]}.{version[1]} is not supported")
    try:
        shape, fortran, dtype = readers[version](fh)
    except ValueError as exc:
        raise _bad(path, f"not a DAQ recording (bad .npy header: {exc})") from None
    width = len(RECORD_COLUMNS)
    if dtype != np.dtype("<f8"):
        raise _bad(path, f"data type {dtype.str}, a DAQ recording is float64 (<f8)")
    if fortran:
        raise _bad(path, "stored in Fortran (column-major) order, a DAQ recording is C order")
    if len(shape) != 2:
        raise _bad(path, f"shape {shape}, a DAQ recording is 2-D (samples x {width} columns)")
    if shape[1] != width:
        raise _bad(path, f"{shape[1]} columns, a DAQ recording has {width} ({', '.join(RECORD_COLUMNS)})")
    return shape


def _check_rows(path: Path, rows: np.ndarray) -> None:
    t, block, volts, flags = rows[:, 0], rows[:, 1], rows[:, 2:7], rows[:, 7]
    if not np.isfinite(t).all():
        raise _bad(path, f"t_s is not finite at row {_first(~np.isfinite(t))}")
    dt = np.diff(t)
    if (dt <= 0).any():
        k = _first(dt <= 0) + 1
        raise _bad(path, f"t_s does not increase at row {k} ({t[k - 1]!r} then {t[k]!r})")
    if len(dt):
        rate = 1.0 / float(np.median(dt))
        if abs(rate / SAMPLE_RATE_HZ - 1.0) > SAMPLE_RATE_TOLERANCE:
            raise _bad(path, f"sampled at {rate:.4g} Hz, a MAST recording is {SAMPLE_RATE_HZ:.0f} Hz")
    for name, col in (("block", block), ("flags", flags)):
        bad = ~np.isfinite(col) | (col < 0) | (col != np.floor(col))
        if bad.any():
            k = _first(bad)
            raise _bad(path, f"{name} is not a whole number >= 0 at row {k} ({col[k]!r})")
    if (np.diff(block) < 0).any():
        k = _first(np.diff(block) < 0) + 1
        raise _bad(path, f"block numbers go back at row {k} ({int(block[k - 1])} then {int(block[k])})")
    inf = np.isinf(volts)
    if inf.any():
        k, c = np.argwhere(inf)[0]
        raise _bad(path, f"v{c + 1} is infinite at row {k} (NaN marks a sensor fault; an infinity is damage)")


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


_GRID_SAMPLES = 1 << 16  # the first 65 s of the default rate's instants, made once (0.5 MB)
_grid: np.ndarray | None = None


def samples_between(t_prev_s: float, t_now_s: float, rate_hz: float = SAMPLE_RATE_HZ) -> np.ndarray:
    """Sample instants k / rate in (t_prev, t_now] (the hardware clock's grid). At the default rate,
    within the first ``_GRID_SAMPLES``, they are copied from a grid computed once: the same k / rate,
    bit for bit, without a division per sample each tick."""
    global _grid
    k0 = math.floor(t_prev_s * rate_hz + 1e-9) + 1
    k1 = math.floor(t_now_s * rate_hz + 1e-9)
    if rate_hz == SAMPLE_RATE_HZ and 0 <= k0 <= k1 < _GRID_SAMPLES:  # (a negative index would wrap)
        if _grid is None:
            _grid = np.arange(_GRID_SAMPLES) / SAMPLE_RATE_HZ
        return _grid[k0 : k1 + 1].copy()
    return np.arange(k0, k1 + 1) / rate_hz
