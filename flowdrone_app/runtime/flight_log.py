"""The flight log: one CSV row per control tick plus a JSON sidecar.

The CSV is numeric only (pandas and PlotJuggler open it; PlotJuggler wants a numeric time column
first). Text-valued fields are codes whose meaning the sidecar records under ``codes``. The sidecar
holds the resolved configuration, the software versions and, once the flight ends, its result.

Rows are buffered by the control loop and written by the logger coroutine every
``FLUSH_PERIOD_S`` of wall time, then flushed to disk: a crash loses at most that much.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import platform
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate

FORMAT_VERSION = 1
FLUSH_PERIOD_S = 0.2

PHASE_CODES = {"calm": 0, "gust": 1}
CONTROLLER_CODES = {"baseline": 0, "wind-unaware": 1, "wind-aware": 2, "wind-feedforward": 3}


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


def software_versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("flowdrone", "numpy", "pybullet", "pydantic"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


@dataclass
class FlightLog:
    """A flight log being written. Open with :meth:`create`; rows via :meth:`append`."""

    csv_path: Path
    sidecar_path: Path
    meta: dict[str, Any]
    _file: Any = None
    _pending: list[Sequence[float]] | None = None
    rows_written: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def create(cls, log_dir: Path, stem: str, meta: dict[str, Any]) -> FlightLog:
        log_dir.mkdir(parents=True, exist_ok=True)
        csv_path = log_dir / f"{stem}.csv"
        n = 1
        while csv_path.exists():  # never overwrite a finished log
            csv_path = log_dir / f"{stem}-{n}.csv"
            n += 1
        log = cls(csv_path, csv_path.with_suffix(".json"), dict(meta))
        log.meta.update(
            format_version=FORMAT_VERSION,
            columns=[{"name": n_, "unit": u} for n_, u in COLUMNS],
            codes={"phase": PHASE_CODES, "in_charge": CONTROLLER_CODES},
            versions=software_versions(),
            csv=csv_path.name,
        )
        log._file = csv_path.open("w", encoding="utf-8", newline="")
        log._file.write(",".join(COLUMN_NAMES) + "\n")
        log._pending = []
        log._write_sidecar()
        return log

    def append(self, row: Sequence[float]) -> None:
        if len(row) != len(COLUMN_NAMES):
            raise ValueError(f"log row has {len(row)} values, the layout has {len(COLUMN_NAMES)}")
        assert self._pending is not None, "FlightLog used before create() or after close()"
        self._pending.append(row)

    def flush(self) -> None:
        """Write the pending rows and fsync, here and now."""
        self._write(self._take())

    async def flush_async(self) -> None:
        """The same, with the formatting, the write and the fsync (tens of ms on some disks) in a worker
        thread, so that the control loop in the event loop never waits for the disk."""
        rows = self._take()
        if rows:
            await asyncio.to_thread(self._write, rows)

    def _take(self) -> list[Sequence[float]]:
        if self._file is None or not self._pending:
            return []
        rows, self._pending = self._pending, []
        return rows

    def _write(self, rows: list[Sequence[float]]) -> None:
        if not rows:
            return
        with self._lock:  # rows reach the file in the order they were taken
            line = ",".join(["%.7g"] * len(COLUMN_NAMES)) + "\n"
            self._file.write("".join(line % tuple(row) for row in rows))
            self.rows_written += len(rows)
            self._file.flush()
            os.fsync(self._file.fileno())

    def close(self, result: dict[str, Any] | None = None) -> None:
        if self._file is None:
            return
        self.flush()
        self._file.close()
        self._file = None
        if result is not None:
            self.meta["result"] = result
        self._write_sidecar()

    def _write_sidecar(self) -> None:
        tmp = self.sidecar_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.meta, indent=2, default=str) + "\n", encoding="utf-8")
        tmp.replace(self.sidecar_path)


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


def read_log(csv_path: Path) -> dict[str, list[float]]:
    """Read a flight log's CSV into columns (no pandas needed)."""
    with csv_path.open(encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
        cols: dict[str, list[float]] = {h: [] for h in header}
        for line_no, line in enumerate(fh, start=2):
            values = line.strip().split(",")
            if len(values) != len(header):
                raise ValueError(f"{csv_path}:{line_no}: {len(values)} values, header has {len(header)}")
            for h, v in zip(header, values, strict=True):
                cols[h].append(float(v))
    return cols
