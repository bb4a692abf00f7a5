"""The flight log: one CSV row per control tick plus a JSON sidecar.

The CSV is numeric only (pandas and PlotJuggler open it; PlotJuggler wants a numeric time column
first). Text-valued fields are codes whose meaning the sidecar records under ``codes``. The sidecar
holds the resolved configuration, the software versions and, once the flight ends, its result.

Rows are buffered by the control loop and written by the logger coroutine every
``FLUSH_PERIOD_S`` of wall time, then flushed to disk: a crash loses at most that much.

The disk is checked before take-off (:func:`check_log_dir`: a folder, writable, with room). A disk that
fails in flight (full, say) stops the logging, not the flight: whole rows only stay in the file and
:attr:`FlightLog.storage`, also written into the sidecar, says why, from when and how many rows were lost.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import functools
import json
import logging
import math
import os
import platform
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flowdrone_app.backends.daq import write_all
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.storage import DiskRecord
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate
from flowdrone_app.runtime.log_format import format_rows

FORMAT_VERSION = 1
FLUSH_PERIOD_S = 0.2
MIN_FREE_BYTES = 1 << 20  # refused below this before take-off (a 30 s flight logs about 2.5 MB)
SIDECAR_RESERVE_BYTES = 64 << 10  # blank room in the sidecar for its final rewrite on a full disk

_logger = logging.getLogger(__name__)

PHASE_CODES = {"calm": 0, "gust": 1}
CONTROLLER_CODES = {
    "baseline": 0,
    "wind-unaware": 1,
    "wind-aware": 2,
    "wind-feedforward": 3,
    "disturbance-observer": 4,
    "wind-model-observer": 5,  # the wind-aware controller's prior flying without its residual
}


def _xyz(prefix: str, unit: str) -> list[tuple[str, str]]:
    return [(f"{prefix}_{axis}_{unit}", unit) for axis in "xyz"]


# (column name, unit): the one place the log layout is defined.
COLUMNS: list[tuple[str, str]] = [
    ("t_s", "s"),
    ("phase", "code"),
    ("in_charge", "code"),
    *_xyz("pos_enu", "m"),
    ("roll_rad", "rad"),
    ("pitch_rad", "rad"),
    ("yaw_rad", "rad"),
    *_xyz("vel_enu", "m_s"),
    *_xyz("rate_flu", "rad_s"),
    *_xyz("sp_pos_enu", "m"),
    *_xyz("cmd_rate_flu", "rad_s"),
    ("cmd_thrust_n", "N"),
    *_xyz("px4_rate_sp_flu", "rad_s"),
    ("px4_thrust_n", "N"),
    ("px4_hover_thrust", "norm"),  # the hover thrust PX4's port flew by (its estimator's, MPC_USE_HTE)
    *_xyz("res_rate_flu", "rad_s"),
    ("res_thrust_n", "N"),
    *_xyz("wind_true_enu", "m_s"),
    *_xyz("wind_est_enu", "m_s"),
    ("wind_est_valid", "bool"),
    *_xyz("wind_raw_enu", "m_s"),
    *_xyz("air_rel_est_flu", "m_s"),
    *_xyz("air_rel_true_flu", "m_s"),
    ("fallback", "bool"),
    ("limited", "bool"),
    ("loop_compute_us", "us"),
]
COLUMN_NAMES = [name for name, _ in COLUMNS]
_N_COLUMNS = len(COLUMN_NAMES)


def software_versions() -> dict[str, str]:
    """The versions the sidecar records (a copy: the lookup is made once per process, ~3 ms)."""
    return dict(_software_versions())


@functools.cache
def _software_versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("flowdrone", "numpy", "pybullet", "pydantic"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


class LogStorageError(ConfigError):
    """The log folder cannot take a flight log (a file, read-only, missing, full); found before take-off.

    A :class:`ConfigError`: the command line exits 2 with the message, which names the folder and why.
    """


def _size(n_bytes: float) -> str:
    return f"{n_bytes / 1e6:.1f} MB"


def _why(exc: OSError) -> str:
    """``"read-only (Read-only file system)"``: what an OSError means for a log folder, and its words."""
    words = exc.strerror or str(exc)
    what = {
        errno.EROFS: "read-only",
        errno.EACCES: "not writable",
        errno.EPERM: "not writable",
        errno.ENOSPC: "full",
        errno.EDQUOT: "over its disk quota",
        errno.EIO: "a disk error",
    }.get(exc.errno or 0, "cannot write there")
    return f"{what} ({words})"


def check_log_dir(log_dir: Path, min_free_bytes: int | None = None) -> bool:
    """Refuse, before anything is written or flown, a log folder that cannot take a flight log; create it
    when only its last folder is missing (as ``mkdir`` without ``-p`` would). Returns whether it was created.

    Refused, with a :class:`LogStorageError` naming the folder and why: a path that is a file (or another
    non-folder, or a link to nothing); a parent folder that does not exist (``/media/usb/logs`` with the
    stick not mounted, its mount point gone: the logs would not be where the operator looks for them); a
    read-only or unwritable folder; less than ``min_free_bytes`` (default :data:`MIN_FREE_BYTES`) free.
    A probe file is written, synced and removed, which catches what the permission bits do not tell root
    (a read-only mount, a disk that fails writes). Nothing is left behind when the folder is refused.
    """
    where = f"--log-dir {log_dir}"
    min_free_bytes = MIN_FREE_BYTES if min_free_bytes is None else min_free_bytes
    target, create = _existing_folder(log_dir, where)
    prefix = where if not create else f"{where}: cannot create it, {target}"
    try:
        st = os.statvfs(target)
    except OSError as exc:
        raise LogStorageError(f"{prefix}: {_why(exc)}") from None
    if st.f_flag & os.ST_RDONLY:
        raise LogStorageError(f"{prefix}: read-only (Read-only file system)")
    if not os.access(target, os.W_OK | os.X_OK):
        raise LogStorageError(f"{prefix}: not writable (Permission denied)")
    free = st.f_bavail * st.f_frsize
    if free < min_free_bytes:
        raise LogStorageError(
            f"{where}: its disk is nearly full ({_size(free)} free; a flight needs at least "
            f"{_size(min_free_bytes)}, a 30 s flight logs about 2.5 MB)"
        )
    if create:
        try:
            log_dir.mkdir()
        except FileExistsError:
            create = False  # made meanwhile by someone else: the probe below judges it
        except OSError as exc:
            raise LogStorageError(f"{prefix}: {_why(exc)}") from None
    try:
        _probe(log_dir)
    except OSError as exc:
        if create:
            with contextlib.suppress(OSError):
                log_dir.rmdir()
        raise LogStorageError(f"{where}: {_why(exc)}") from None
    return create


def _existing_folder(log_dir: Path, where: str) -> tuple[Path, bool]:
    """(the folder to check, whether ``log_dir`` is to be created in it): ``log_dir`` or its parent."""
    if log_dir.is_symlink() and not log_dir.exists():
        raise LogStorageError(f"{where}: is a link to {os.readlink(log_dir)}, which does not exist")
    if log_dir.exists():
        if not log_dir.is_dir():
            kind = "a file" if log_dir.is_file() else "something else"
            raise LogStorageError(f"{where}: is {kind}, not a folder for flight logs")
        return log_dir, False
    parent = log_dir.parent
    if not parent.exists():
        raise LogStorageError(
            f"{where}: its parent folder {parent} does not exist (a drive not mounted?); only the last "
            "folder of the path is created"
        )
    if not parent.is_dir():
        raise LogStorageError(f"{where}: {parent} is not a folder")
    return parent, True


def _probe(folder: Path) -> None:
    """Write, sync and remove a small file in ``folder`` (what the permission bits do not tell root)."""
    probe = folder / f".flowdrone-probe-{os.getpid()}.tmp"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        try:
            write_all(fd, b"flowdrone: can a flight log be written here?\n")
            os.fsync(fd)
        finally:
            os.close(fd)
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()


@dataclass
class FlightLog:
    """A flight log being written. Open with :meth:`create`; rows via :meth:`append`.

    A disk that fails in flight (full, quota, read-only remount, I/O error) never reaches the control
    loop: logging stops for the rest of the flight, the file keeps every complete row written before,
    and :attr:`storage` (also in the sidecar, under ``storage``) says why, from when, and what was lost.
    """

    csv_path: Path
    sidecar_path: Path
    meta: dict[str, Any]
    _fd: int | None = None
    _pending: list[Sequence[float]] | None = None
    rows_written: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _offset: int = 0  # the end of the last complete row in the CSV
    _disk: DiskRecord = field(init=False)  # what reached the disk (set once by the writer when it stops)
    _lost_in_write: int = 0  # rows lost by the writer (under the lock; maybe in the worker thread)
    _lost_in_append: int = 0  # rows lost after the stop (the event loop's thread only)
    _sidecar_state: str = "reserved"
    _closed: bool = False

    def __post_init__(self) -> None:
        self._disk = DiskRecord("flight log", str(self.csv_path))

    @classmethod
    def create(cls, log_dir: Path, stem: str, meta: dict[str, Any]) -> FlightLog:
        """Check the folder (:func:`check_log_dir`), then open ``<stem>.csv`` (``<stem>-1.csv`` ... when
        one exists: a finished log is never overwritten) and write the sidecar, with room reserved for
        the flight's result. Raises :class:`LogStorageError` when the folder cannot take it."""
        log_dir = Path(log_dir)
        created = check_log_dir(log_dir)
        n = 0
        fd = None
        csv_path = log_dir / f"{stem}.csv"
        log: FlightLog | None = None
        try:
            while fd is None:
                csv_path = log_dir / (f"{stem}.csv" if n == 0 else f"{stem}-{n}.csv")
                n += 1
                if csv_path.exists():
                    continue
                try:
                    fd = os.open(csv_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
                except FileExistsError:
                    continue
            log = cls(csv_path, csv_path.with_suffix(".json"), dict(meta), _fd=fd)
            log.meta.update(
                format_version=FORMAT_VERSION,
                columns=[{"name": n_, "unit": u} for n_, u in COLUMNS],
                codes={"phase": PHASE_CODES, "in_charge": CONTROLLER_CODES},
                versions=software_versions(),
                csv=csv_path.name,
            )
            header = (",".join(COLUMN_NAMES) + "\n").encode()
            log._offset = write_all(fd, header)
            log._pending = []
            log._write_sidecar(reserve=SIDECAR_RESERVE_BYTES)
        except OSError as exc:
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
                with contextlib.suppress(OSError):
                    csv_path.unlink()
            if log is not None:
                with contextlib.suppress(OSError):
                    log.sidecar_path.unlink()
            if created:
                with contextlib.suppress(OSError):
                    log_dir.rmdir()
            raise LogStorageError(f"--log-dir {log_dir}: cannot write the flight log: {_why(exc)}") from None
        return log

    def append(self, row: Sequence[float]) -> None:
        """One control tick's row; cheap (the control loop calls it every tick). After logging stopped,
        the row is only counted."""
        if len(row) != _N_COLUMNS:
            raise ValueError(f"log row has {len(row)} values, the layout has {len(COLUMN_NAMES)}")
        if self._disk.stopped:
            self._lost_in_append += 1
            return
        assert self._pending is not None, "FlightLog used before create() or after close()"
        self._pending.append(row)

    def flush(self) -> None:
        """Write the pending rows and fsync, here and now. Never raises for the disk (see :attr:`storage`)."""
        self._write(self._take())

    async def flush_async(self) -> None:
        """The same, with the formatting, the write and the fsync (tens of ms on some disks) in a worker
        thread, so that the control loop in the event loop never waits for the disk."""
        rows = self._take()
        if rows:
            await asyncio.to_thread(self._write, rows)

    def _take(self) -> list[Sequence[float]]:
        if self._fd is None or not self._pending:
            return []
        rows, self._pending = self._pending, []
        if self._disk.stopped:
            self._lost_in_append += len(rows)
            return []
        return rows

    def _write(self, rows: list[Sequence[float]]) -> None:
        if not rows:
            return
        with self._lock:  # rows reach the file in the order they were taken
            if self._disk.stopped or self._fd is None:
                self._lost_in_write += len(rows)
                if self._disk.stop_t is None:
                    self._disk.stop_t = float(rows[0][0])
                return
            data = format_rows(rows, _N_COLUMNS)
            written = 0
            try:
                written = write_all(self._fd, data)
                os.fsync(self._fd)
            except OSError as exc:
                written = getattr(exc, "written", written)
                # whole rows only: cut the file back to the end of the last complete row
                complete = data.count(b"\n", 0, written)
                keep = data.rfind(b"\n", 0, written) + 1
                cut = ""
                try:
                    os.ftruncate(self._fd, self._offset + keep)
                    os.lseek(self._fd, self._offset + keep, os.SEEK_SET)
                except OSError as exc2:
                    cut = f"; the file could not be cut back to its last complete row: {exc2.strerror}"
                self._offset += keep
                self.rows_written += complete
                if complete:
                    self._disk.last_t = float(rows[complete - 1][0])
                self._lost_in_write += len(rows) - complete
                if complete < len(rows):
                    self._disk.stop_t = float(rows[complete][0])
                self._stop(exc, cut)
                return
            self._offset += len(data)
            self.rows_written += len(rows)
            self._disk.last_t = float(rows[-1][0])

    def _stop(self, exc: OSError, extra: str = "") -> None:
        _logger.error("%s, %d rows are in the file", self._disk.stop(exc, suffix=extra), self.rows_written)

    @property
    def rows_lost(self) -> int:
        """Rows appended that are not in the file (logging had stopped, or their write failed)."""
        return self._lost_in_write + self._lost_in_append

    @property
    def storage(self) -> dict[str, Any]:
        """What reached the disk: ``ok`` (every row logged), ``reason`` and ``errno`` of the failure that
        stopped logging, ``logging_stopped_at_t_s`` (mission time of the first row lost; the last row
        logged when no row was lost yet), ``last_logged_t_s``, ``rows_written``, ``rows_lost`` and
        ``sidecar``: "reserved" (flight not ended), "written", "rewritten in place" (the disk was full) or
        "not written: ..."."""
        status = self._disk.status(self.rows_written, self.rows_lost)
        status["ok"] = status["ok"] and not self._sidecar_state.startswith("not written")
        status["sidecar"] = self._sidecar_state
        return status

    def close(self, result: dict[str, Any] | None = None) -> None:
        """Write what is pending, close the CSV and write the sidecar with ``result`` and :attr:`storage`.
        Never raises for the disk: on a full disk the sidecar is rewritten in the room reserved for it."""
        if self._closed:
            return
        self.flush()
        self._closed = True
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError as exc:  # e.g. a delayed write error reported at close (NFS)
                if not self._disk.stopped:
                    self._stop(exc)
            self._fd = None
        if result is not None:
            self.meta["result"] = result
        self.meta["storage"] = self.storage
        self.meta["storage"]["sidecar"] = "written"
        try:
            self._write_sidecar()
            self._sidecar_state = "written"
            return
        except OSError as exc:
            first = exc
        self._sidecar_state = f"rewritten in place ({first.strerror or first})"
        self.meta["storage"] = self.storage
        try:
            self._rewrite_sidecar_in_place()
        except OSError as exc:
            self._sidecar_state = f"not written: {exc.strerror or exc}"
            _logger.error("flight log %s: the sidecar was not written: %s", self.sidecar_path, exc)

    def _write_sidecar(self, reserve: int = 0) -> None:
        """Write the sidecar atomically (a temp file, renamed over it), ``reserve`` bytes of trailing
        blanks (JSON allows them) keeping room for the final rewrite should the disk fill. A failed write
        leaves no temp file."""
        data = (json.dumps(self.meta, indent=2, default=str) + "\n").encode()
        if reserve:
            data += b" " * (reserve - 1) + b"\n"
        tmp = self.sidecar_path.with_suffix(".json.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
            try:
                write_all(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, self.sidecar_path)
        except BaseException:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise

    def _rewrite_sidecar_in_place(self) -> None:
        """The full-disk path: overwrite the sidecar where it lies (its blocks are already allocated), the
        rest blanked, never grown. Indented if that fits, else compact; else the old sidecar is left."""
        size = self.sidecar_path.stat().st_size
        for indent in (2, None):
            data = (json.dumps(self.meta, indent=indent, default=str) + "\n").encode()
            if len(data) <= size:
                break
        else:
            raise OSError(
                errno.ENOSPC, f"the sidecar ({len(data)} bytes) does not fit the {size} bytes reserved for it"
            )
        fd = os.open(self.sidecar_path, os.O_WRONLY)
        try:
            if len(data) < size:
                data += b" " * (size - len(data) - 1) + b"\n"
            write_all(fd, data, offset=0)
            os.fsync(fd)
        finally:
            os.close(fd)


def make_row(
    *,
    t_s: float,
    phase: str,
    in_charge: str,
    state: VehicleState,
    setpoint: PositionSetpoint,
    out: ControlOutput,
    command: RateThrustCommand,
    wind_true: WindEstimate | None,
    wind_est: WindEstimate,
    limited: bool,
    compute_us: float,
) -> list[float]:
    """One log row in the order of :data:`COLUMNS`."""
    roll, pitch, yaw = state.euler_rad
    nan3 = [math.nan] * 3
    return [
        t_s,
        PHASE_CODES.get(phase, -1),
        CONTROLLER_CODES.get(in_charge, -1),
        *state.pos_enu_m.tolist(),
        roll,
        pitch,
        yaw,
        *state.vel_enu_m_s.tolist(),
        *state.rate_flu_rad_s.tolist(),
        *setpoint.pos_enu_m.tolist(),
        *command.rate_flu_rad_s.tolist(),
        command.thrust_n,
        *out.px4.rate_sp_flu_rad_s.tolist(),
        out.px4.thrust_n,
        out.px4.hover_thrust_norm,
        *out.residual_rate_flu_rad_s.tolist(),
        out.residual_thrust_n,
        *(wind_true.wind_enu_m_s.tolist() if wind_true is not None else nan3),
        *(wind_est.wind_enu_m_s.tolist() if wind_est.valid else nan3),
        float(wind_est.valid),
        *(wind_est.raw_wind_enu_m_s.tolist() if wind_est.raw_wind_enu_m_s is not None else nan3),
        *(wind_est.air_rel_flu_m_s.tolist() if wind_est.valid else nan3),
        *(wind_true.air_rel_flu_m_s.tolist() if wind_true is not None else nan3),
        float(bool(out.fallback_reason)),
        float(limited),
        compute_us,
    ]


class LogColumns(dict[str, list[float]]):
    """:func:`read_log`'s columns, by name. ``cut_line``: the number of the last line when it was cut
    short (the disk filled or the power failed mid-write) and so dropped; None when the file is whole."""

    cut_line: int | None = None


def read_log(csv_path: Path) -> LogColumns:
    """Read a flight log's CSV into columns (no pandas needed).

    A last line without its newline is a row cut short (every row the logger writes ends with one): it is
    dropped, with a warning, and its number kept in ``cut_line``. Any other malformed line is an error.
    """
    with csv_path.open(encoding="utf-8", newline="") as fh:
        first = fh.readline()
        if not first.endswith("\n"):
            raise ValueError(f"{csv_path}: {'empty' if not first else 'the header line is cut short'}")
        header = first.rstrip("\r\n").split(",")
        cols = LogColumns({h: [] for h in header})
        for line_no, line in enumerate(fh, start=2):
            if not line.endswith("\n"):
                cols.cut_line = line_no
                _logger.warning(
                    "%s:%d: the last row is cut short (%d of %d values); dropped",
                    csv_path,
                    line_no,
                    len(line.split(",")),
                    len(header),
                )
                break
            values = line.rstrip("\r\n").split(",")
            if len(values) != len(header):
                raise ValueError(f"{csv_path}:{line_no}: {len(values)} values, header has {len(header)}")
            try:
                floats = [float(v) for v in values]
            except ValueError as exc:
                raise ValueError(f"{csv_path}:{line_no}: {exc}") from None
            for h, v in zip(header, floats, strict=True):
                cols[h].append(v)
    return cols
