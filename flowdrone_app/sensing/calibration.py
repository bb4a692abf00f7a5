"""Wind-tunnel calibration data of a MAST: the documented CSV format, read, written and split.

Format (``docs/SENSOR.md``): a UTF-8 text file, one row per 1 kHz sample, comma separated, with the
header exactly::

    speed_m_s,angle_deg,v1,v2,v3,v4,v5

``speed_m_s`` is the tunnel's horizontal flow speed (m/s, >= 0); ``angle_deg`` the direction the flow
moves TOWARD in the MAST frame (= body FLU: x forward, y left), from +x, counter-clockwise, in degrees
(any value: it is wrapped to [0, 360) on reading); ``v1``..``v5`` the bridge voltages of elements 1-5
(volts), element ``i`` with its window normal at azimuth ``72 deg * (i - 1)``. Any tunnel's data in this
format is accepted, synthetic (``sim/tunnel.py``) or measured.
"""

from __future__ import annotations

import csv
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowdrone_app.sensing.mast_model import N_ELEMENTS

CSV_HEADER = ("speed_m_s", "angle_deg", "v1", "v2", "v3", "v4", "v5")


class CalibrationError(ValueError):
    """A calibration file or data set that cannot be used; the message names the file, line and value."""


@dataclass(frozen=True)
class CalibrationData:
    """Tunnel samples: speed (n,) m/s, angle (n,) deg in [0, 360), volts (n, 5), and where they came from.

    Construction validates (finite values, speed >= 0, shapes), wraps the angles and makes the arrays
    read-only.
    """

    speed_m_s: np.ndarray
    angle_deg: np.ndarray
    volts: np.ndarray
    source: str
    sha256: str = ""  # of the file the rows were read from ("" for data made in memory or a subset)

    def __post_init__(self) -> None:
        speed = np.array(self.speed_m_s, dtype=float).reshape(-1)  # own copies: they are made read-only
        angle = np.array(self.angle_deg, dtype=float).reshape(-1)
        volts = np.array(self.volts, dtype=float)
        n = len(speed)
        if volts.ndim != 2 or volts.shape[1] != N_ELEMENTS:
            raise CalibrationError(
                f"{self.source}: volts must have shape (n, {N_ELEMENTS}), got {volts.shape}"
            )
        if len(angle) != n or len(volts) != n:
            raise CalibrationError(
                f"{self.source}: speed_m_s ({n}), angle_deg ({len(angle)}) and volts ({len(volts)}) "
                "must have the same number of rows"
            )
        for name, arr in (("speed_m_s", speed), ("angle_deg", angle), ("volts", volts)):
            if not np.isfinite(arr).all():
                raise CalibrationError(f"{self.source}: {name} holds non-finite values (NaN or inf)")
        if (speed < 0).any():
            raise CalibrationError(f"{self.source}: speed_m_s must be >= 0, min is {speed.min()}")
        angle = np.mod(angle, 360.0)
        angle[angle >= 360.0] = 0.0  # np.mod(-1e-17, 360) rounds to 360.0
        for name, arr in (("speed_m_s", speed), ("angle_deg", angle), ("volts", volts)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return len(self.speed_m_s)

    @property
    def angle_rad(self) -> np.ndarray:
        return np.radians(self.angle_deg)

    def subset(self, index: np.ndarray, source: str | None = None) -> CalibrationData:
        """The rows ``index`` (an integer or boolean array), as a new data set."""
        return CalibrationData(
            self.speed_m_s[index], self.angle_deg[index], self.volts[index], source or self.source
        )

    def split(
        self, rng: np.random.Generator, test_fraction: float
    ) -> tuple[CalibrationData, CalibrationData]:
        """A random (train, test) split by row; ``test_fraction`` in (0, 1), both parts non-empty."""
        if not 0.0 < test_fraction < 1.0:
            raise CalibrationError(f"{self.source}: test_fraction must be in (0, 1), got {test_fraction}")
        n = len(self)
        n_test = round(n * test_fraction)
        if n_test < 1 or n_test > n - 1:
            raise CalibrationError(
                f"{self.source}: {n} rows cannot be split with test_fraction {test_fraction}"
            )
        perm = rng.permutation(n)
        test_idx, train_idx = np.sort(perm[:n_test]), np.sort(perm[n_test:])
        return (
            self.subset(train_idx, f"{self.source} [train {n - n_test} of {n}]"),
            self.subset(test_idx, f"{self.source} [test {n_test} of {n}]"),
        )

    @staticmethod
    def concatenate(parts: list[CalibrationData], source: str) -> CalibrationData:
        if not parts:
            raise CalibrationError(f"{source}: nothing to concatenate")
        return CalibrationData(
            np.concatenate([p.speed_m_s for p in parts]),
            np.concatenate([p.angle_deg for p in parts]),
            np.concatenate([p.volts for p in parts]),
            source,
        )


def _parse_row(path: Path, line_no: int, row: list[str]) -> list[float]:
    if len(row) != len(CSV_HEADER):
        raise CalibrationError(
            f"{path}:{line_no}: expected {len(CSV_HEADER)} columns ({','.join(CSV_HEADER)}), got {len(row)}"
        )
    values = []
    for name, text in zip(CSV_HEADER, row, strict=True):
        try:
            value = float(text)
        except ValueError:
            raise CalibrationError(
                f"{path}:{line_no}: column {name}: not a number: {text.strip()!r}"
            ) from None
        if not math.isfinite(value):
            raise CalibrationError(f"{path}:{line_no}: column {name}: non-finite value {text.strip()!r}")
        values.append(value)
    if values[0] < 0:
        raise CalibrationError(f"{path}:{line_no}: column speed_m_s: must be >= 0, got {values[0]}")
    return values


def read_calibration_csv(path: str | Path) -> CalibrationData:
    """Read a tunnel CSV (format above). Raises :class:`CalibrationError` naming the file and line."""
    path = Path(path)
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "no such file"
        raise CalibrationError(f"{path}: cannot read calibration data: {what}")
    try:
        raw = path.read_bytes()
        text = raw.decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read calibration data: {exc}") from None
    expected = ",".join(CSV_HEADER)
    reader = csv.reader(text.splitlines())
    header = next(reader, [])
    if not text.strip():
        raise CalibrationError(f"{path}: empty file; expected the header line {expected!r} and data rows")
    if tuple(cell.strip() for cell in header) != CSV_HEADER:
        raise CalibrationError(f"{path}:1: wrong header {','.join(header)!r}; expected exactly {expected!r}")
    rows = []
    for line_no, row in enumerate(reader, start=2):
        if not row or not any(cell.strip() for cell in row):
            continue  # blank lines (a trailing newline) carry no sample
        rows.append(_parse_row(path, line_no, row))
    if not rows:
        raise CalibrationError(f"{path}: header but no data rows")
    arr = np.asarray(rows, dtype=float)
    digest = hashlib.sha256(raw).hexdigest()
    return CalibrationData(arr[:, 0], arr[:, 1], arr[:, 2:], source=str(path), sha256=digest)


def write_calibration_csv(data: CalibrationData, path: str | Path) -> Path:
    """Write ``data`` in the documented format (volts to 0.1 uV, far below any ADC's step)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(_csv_lines(data)), encoding="utf-8")
    return path


def _csv_lines(data: CalibrationData):
    yield ",".join(CSV_HEADER) + "\n"
    for s, a, v in zip(data.speed_m_s, data.angle_deg, data.volts, strict=True):
        yield f"{s:.6f},{a:.6f}," + ",".join(f"{x:.7f}" for x in v) + "\n"


def sha256_file(path: str | Path) -> str:
    """SHA-256 (hex) of the file's bytes: recorded in the model card to name the training data."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_data(data: CalibrationData) -> str:
    """SHA-256 of the file ``data`` was read from, else of the CSV :func:`write_calibration_csv` writes."""
    if data.sha256:
        return data.sha256
    h = hashlib.sha256()
    for line in _csv_lines(data):
        h.update(line.encode("utf-8"))
    return h.hexdigest()
