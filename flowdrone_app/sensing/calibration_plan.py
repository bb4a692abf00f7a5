"""A tunnel calibration sweep's plan and the checks on each station's samples (pure: no I/O, no clocks).

``flowdrone sensor record`` (``flowdrone_app/sensor_record.py``) records a MAST in a wind tunnel one
*station* at a time: a (speed, angle) condition the tunnel holds while the DAQ records ``record_s`` of
1 kHz samples, after ``settle_s``. The plan is every speed x every angle, speed-major (the turntable
turns through all angles at one speed, then the tunnel changes speed), with a *reference* reading
(default: zero wind) before every ``reference_every`` stations, to see the unit drift.

A plan comes from a TOML file (:func:`plan_from_toml`), the command line, or both (the command line's
values replace the file's); :func:`plan_from_mapping` validates every value and raises
:class:`PlanError` naming the source, the key and what is wrong. Keys (all but the first two optional)::

    speeds_m_s = [1.3, 2.0, 3.0]                 # or {start = 1.3, stop = 5.0, count = 24} (both ends)
    angles_deg = {start = 0, stop = 360, step = 3}   # or a list; stop excluded; each in [0, 360)
    settle_s = 2.0               # after the turntable turns, before recording
    speed_settle_s = 10.0        # after the tunnel's speed changes (a new speed, a reference, a start)
    record_s = 1.0               # recorded and checked per station (1 kHz)
    rows_per_station = 20        # rows written per station, evenly spaced (default: every sample)
    reference_every = 120        # stations between reference readings (default: the angles; 0: none)
    reference_speed_m_s = 0.0    # the reference condition (default still air)
    reference_angle_deg = 0.0

    [checks]                     # may change between runs of one sweep; the keys above may not
    saturation_v = 9.99          # |v| at or above this is the ADC's rail (MCC118: +-10 V)
    noisy_std_v = 0.05           # a channel's std over the station above this is noisy
    drift_v = 0.01               # a reference's mean moving more than this since the last one
    max_rerecords = 2            # with --yes: re-records of a failed station before it fails

Angles are the tunnel CSV's ``angle_deg``: the direction the flow moves toward, in the MAST frame.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from flowdrone_app.config.loader import parse_toml_text
from flowdrone_app.sensing.calibration import CalibrationError

SAMPLE_RATE_HZ = 1000.0
MAX_SPEED_M_S = 15.0  # the physical inversion's validity (docs/SENSOR.md); no MAST tunnel goes faster
MAX_STATIONS = 100_000
MAX_SECONDS = 600.0  # settle or record time of one station
FROZEN_MIN_SAMPLES = 100  # one ADC code this many times over a station: a stuck input, not chance
PLAN_KEYS = (
    "speeds_m_s",
    "angles_deg",
    "settle_s",
    "speed_settle_s",
    "record_s",
    "rows_per_station",
    "reference_every",
    "reference_speed_m_s",
    "reference_angle_deg",
    "checks",
)
CHECK_KEYS = ("saturation_v", "noisy_std_v", "drift_v", "max_rerecords")


class PlanError(CalibrationError):
    """A plan that cannot be recorded; the message names the source, the key and the value."""


@dataclass(frozen=True)
class CheckLimits:
    saturation_v: float = 9.99
    noisy_std_v: float = 0.05
    drift_v: float = 0.01
    max_rerecords: int = 2


@dataclass(frozen=True)
class Station:
    """One condition of the sweep; ``index`` is its place in the plan (-1 for a reference reading)."""

    index: int
    speed_m_s: float
    angle_deg: float

    @property
    def is_reference(self) -> bool:
        return self.index < 0

    def describe(self) -> str:
        what = "reference" if self.is_reference else f"station {self.index + 1}"
        return f"{what} ({self.speed_m_s:g} m/s, {self.angle_deg:g} deg)"


@dataclass(frozen=True)
class RecordPlan:
    speeds_m_s: tuple[float, ...]
    angles_deg: tuple[float, ...]
    settle_s: float = 2.0
    record_s: float = 1.0
    rows_per_station: int | None = None
    reference_every: int = 0
    reference_speed_m_s: float = 0.0
    reference_angle_deg: float = 0.0
    speed_settle_s: float = 10.0
    checks: CheckLimits = field(default_factory=CheckLimits)

    @property
    def n_stations(self) -> int:
        return len(self.speeds_m_s) * len(self.angles_deg)

    @property
    def samples_per_station(self) -> int:
        return round(self.record_s * SAMPLE_RATE_HZ)

    @property
    def rows_written_per_station(self) -> int:
        return self.rows_per_station or self.samples_per_station

    def station(self, index: int) -> Station:
        speed, angle = divmod(index, len(self.angles_deg))
        return Station(index, self.speeds_m_s[speed], self.angles_deg[angle])

    def stations(self) -> list[Station]:
        return [self.station(i) for i in range(self.n_stations)]

    def reference(self) -> Station:
        return Station(-1, self.reference_speed_m_s, self.reference_angle_deg)

    def reference_due(self, index: int, first_of_run: bool) -> bool:
        """A reference reading comes before station ``index``: at the start of every run (resumed or
        not), then every ``reference_every`` stations of the plan."""
        return self.reference_every > 0 and (first_of_run or index % self.reference_every == 0)

    def settle_for(self, previous: Station | None, station: Station) -> float:
        """Settling before ``station``: ``speed_settle_s`` when the tunnel's speed changed (or nothing was
        read before it in this run), else ``settle_s`` (the turntable turned)."""
        if previous is None or previous.speed_m_s != station.speed_m_s:
            return self.speed_settle_s
        return self.settle_s

    def readings(self, indices: list[int] | None = None) -> list[Station]:
        """The readings of one run over the stations ``indices`` (default all), references included."""
        out: list[Station] = []
        for k, i in enumerate(range(self.n_stations) if indices is None else indices):
            if self.reference_due(i, k == 0):
                out.append(self.reference())
            out.append(self.station(i))
        return out

    def tunnel_time_s(self, indices: list[int] | None = None) -> float:
        """Settle plus record time of a run over ``indices`` (default all stations) with its references,
        s; the time the tunnel and turntable take to move is not in it."""
        total, previous = 0.0, None
        for station in self.readings(indices):
            total += self.settle_for(previous, station) + self.record_s
            previous = station
        return total

    def identity(self) -> dict[str, Any]:
        """What the recorded rows depend on: a sweep is resumed only with the same identity."""
        d = asdict(self)
        d.pop("checks")
        return d

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.identity(), sort_keys=True).encode()).hexdigest()

    def to_mapping(self) -> dict[str, Any]:
        d = self.identity()
        d["speeds_m_s"], d["angles_deg"] = list(self.speeds_m_s), list(self.angles_deg)
        if d["rows_per_station"] is None:
            del d["rows_per_station"]
        d["checks"] = asdict(self.checks)
        return d


# -- validation ---------------------------------------------------------------------------------------
def _number(source: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PlanError(f"{source}: {key}: not a number: {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise PlanError(f"{source}: {key}: not finite: {value!r}")
    return x


def _bounded(source: str, key: str, value: Any, lo: float, hi: float, unit: str) -> float:
    x = _number(source, key, value)
    if not lo <= x <= hi:
        raise PlanError(f"{source}: {key}: {x:g} {unit} is out of range ({lo:g} to {hi:g} {unit})")
    return x


def _whole(source: str, key: str, value: Any, lo: int, hi: int) -> int:
    x = _number(source, key, value)
    if x != int(x) or not lo <= x <= hi:
        raise PlanError(f"{source}: {key}: must be a whole number from {lo} to {hi}, got {value!r}")
    return int(x)


def _range_values(source: str, key: str, spec: Mapping[str, Any], kind: str) -> list[float]:
    """``{start, stop, count}`` (both ends, for speeds) or ``{start, stop, step}`` (stop excluded)."""
    third = "count" if kind == "speeds" else "step"
    unknown = sorted(set(spec) - {"start", "stop", third})
    missing = [k for k in ("start", "stop", third) if k not in spec]
    if unknown or missing:
        raise PlanError(
            f"{source}: {key}: a range is {{start, stop, {third}}}"
            + (f"; unknown: {', '.join(unknown)}" if unknown else "")
            + (f"; missing: {', '.join(missing)}" if missing else "")
        )
    start, stop = _number(source, f"{key}.start", spec["start"]), _number(source, f"{key}.stop", spec["stop"])
    if kind == "speeds":
        count = _whole(source, f"{key}.count", spec["count"], 1, MAX_STATIONS)
        if count > 1 and stop <= start:
            raise PlanError(f"{source}: {key}: stop ({stop:g}) must be above start ({start:g})")
        return [start] if count == 1 else [float(x) for x in np.linspace(start, stop, count)]
    step = _number(source, f"{key}.step", spec["step"])
    if step <= 0 or stop <= start:
        raise PlanError(f"{source}: {key}: need step > 0 and stop > start, got {start:g}:{stop:g}:{step:g}")
    n = math.ceil((stop - start) / step - 1e-9)
    if n > MAX_STATIONS:
        raise PlanError(f"{source}: {key}: {n} values (more than {MAX_STATIONS})")
    return [round(start + i * step, 9) for i in range(n)]


def _values(source: str, key: str, value: Any, kind: str) -> tuple[float, ...]:
    if isinstance(value, Mapping):
        raw: list[Any] = _range_values(source, key, value, kind)
    elif isinstance(value, list | tuple):
        raw = list(value)
    else:
        raise PlanError(f"{source}: {key}: a list of numbers or a range table, got {value!r}")
    if not raw:
        raise PlanError(f"{source}: {key}: empty")
    lo, hi, unit = (0.0, MAX_SPEED_M_S, "m/s") if kind == "speeds" else (0.0, 360.0, "deg")
    out = []
    for i, v in enumerate(raw):
        x = _bounded(source, f"{key}[{i}]", v, lo, hi, unit)
        if kind == "angles" and x >= 360.0:
            raise PlanError(f"{source}: {key}[{i}]: {x:g} deg is 0 deg again; angles are in [0, 360)")
        out.append(x)
    for i, x in enumerate(out):
        j = next((j for j in range(i) if abs(out[j] - x) < 1e-9), None)
        if j is not None:
            raise PlanError(f"{source}: {key}[{i}]: {x:g} {unit} is already {key}[{j}]")
    return tuple(out)


def _checks(source: str, value: Any) -> CheckLimits:
    if not isinstance(value, Mapping):
        raise PlanError(f"{source}: checks: a table, got {value!r}")
    unknown = sorted(set(value) - set(CHECK_KEYS))
    if unknown:
        raise PlanError(f"{source}: checks: unknown key {unknown[0]!r}; known: {', '.join(CHECK_KEYS)}")
    d = asdict(CheckLimits())
    for key in ("saturation_v", "noisy_std_v", "drift_v"):
        if key in value:
            d[key] = _bounded(source, f"checks.{key}", value[key], 1e-6, 100.0, "V")
    if "max_rerecords" in value:
        d["max_rerecords"] = _whole(source, "checks.max_rerecords", value["max_rerecords"], 0, 100)
    return CheckLimits(**d)


def plan_from_mapping(data: Mapping[str, Any], source: str) -> RecordPlan:
    """A validated plan from TOML-like data; :class:`PlanError` names ``source``, the key and why."""
    unknown = sorted(set(data) - set(PLAN_KEYS))
    if unknown:
        raise PlanError(f"{source}: unknown key {unknown[0]!r}; known: {', '.join(PLAN_KEYS)}")
    for key in ("speeds_m_s", "angles_deg"):
        if key not in data:
            raise PlanError(f"{source}: {key} is missing (the plan is every speed x every angle)")
    speeds = _values(source, "speeds_m_s", data["speeds_m_s"], "speeds")
    angles = _values(source, "angles_deg", data["angles_deg"], "angles")
    if len(speeds) < 2:
        raise PlanError(f"{source}: speeds_m_s: one speed ({speeds[0]:g} m/s); a speed model needs several")
    n = len(speeds) * len(angles)
    if n > MAX_STATIONS:
        raise PlanError(
            f"{source}: {len(speeds)} speeds x {len(angles)} angles = {n} stations (max {MAX_STATIONS})"
        )
    settle = _bounded(source, "settle_s", data.get("settle_s", 2.0), 0.0, MAX_SECONDS, "s")
    record = _bounded(source, "record_s", data.get("record_s", 1.0), 0.001, MAX_SECONDS, "s")
    if abs(record * SAMPLE_RATE_HZ - round(record * SAMPLE_RATE_HZ)) > 1e-6:
        raise PlanError(f"{source}: record_s: {record:g} s is not a whole number of 1 kHz samples")
    rows = data.get("rows_per_station")
    if rows is not None:
        rows = _whole(source, "rows_per_station", rows, 1, round(record * SAMPLE_RATE_HZ))
    every = _whole(source, "reference_every", data.get("reference_every", len(angles)), 0, MAX_STATIONS)
    ref_speed = _bounded(
        source, "reference_speed_m_s", data.get("reference_speed_m_s", 0.0), 0.0, MAX_SPEED_M_S, "m/s"
    )
    ref_angle = _bounded(
        source, "reference_angle_deg", data.get("reference_angle_deg", 0.0), 0.0, 359.999, "deg"
    )
    speed_settle = _bounded(source, "speed_settle_s", data.get("speed_settle_s", 10.0), 0.0, MAX_SECONDS, "s")
    return RecordPlan(
        speeds_m_s=speeds,
        angles_deg=angles,
        settle_s=settle,
        record_s=record,
        rows_per_station=rows,
        reference_every=every,
        reference_speed_m_s=ref_speed,
        reference_angle_deg=ref_angle,
        speed_settle_s=speed_settle,
        checks=_checks(source, data.get("checks", {})),
    )


def parse_plan_toml(text: str, source: str) -> dict[str, Any]:
    """The TOML text of a plan file, parsed (not yet validated)."""
    return parse_toml_text(text, source, PlanError)


def plan_from_toml(text: str, source: str) -> RecordPlan:
    return plan_from_mapping(parse_plan_toml(text, source), source)


def parse_values_arg(items: list[str], option: str, kind: str) -> Any:
    """``--speeds`` / ``--angles`` values: numbers, or one ``START:STOP:COUNT`` (speeds, both ends) /
    ``START:STOP:STEP`` (angles, stop excluded); the result goes into :func:`plan_from_mapping`."""
    third = "count" if kind == "speeds" else "step"
    if len(items) == 1 and ":" in items[0]:
        parts = items[0].split(":")
        if len(parts) != 3:
            raise PlanError(f"{option}: {items[0]!r}: a range is START:STOP:{third.upper()}")
        try:
            start, stop, last = (float(p) for p in parts)
        except ValueError:
            raise PlanError(f"{option}: {items[0]!r}: not numbers") from None
        return {"start": start, "stop": stop, third: last}
    out = []
    for text in items:
        try:
            out.append(float(text))
        except ValueError:
            raise PlanError(
                f"{option}: not a number: {text!r} (numbers, or one START:STOP:{third.upper()})"
            ) from None
    return out


# -- checks -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    """Why a station's samples are not to be kept: ``code`` (saturated, frozen, noisy, non-finite,
    samples-lost, drift), the channel (1-5, or None) and a sentence."""

    code: str
    channel: int | None
    text: str


def check_samples(
    volts: np.ndarray,
    t_s: np.ndarray,
    overrun: bool,
    limits: CheckLimits,
    settled: tuple[np.ndarray, np.ndarray, int] | None = None,
) -> list[Problem]:
    """The problems of one station's samples (n, 5) at times ``t_s`` (n,): none for good data.

    ``settled`` is the (min, max, count) per channel of the samples drained while the station settled:
    a frozen channel reads one value through the settling too, and only :data:`FROZEN_MIN_SAMPLES` of
    one value tell a stuck input from a quiet one (one ADC code repeats by chance over a few samples).
    """
    problems: list[Problem] = []
    if overrun:
        problems.append(Problem("samples-lost", None, "the DAQ lost samples (overrun)"))
    if len(t_s) > 1:
        gap = float(np.max(np.diff(t_s)))
        if gap > 1.5 / SAMPLE_RATE_HZ:
            problems.append(Problem("samples-lost", None, f"samples missing: a gap of {gap * 1e3:.1f} ms"))
    for c in range(volts.shape[1]):
        problem = _channel_problem(c, volts[:, c], limits, settled)
        if problem is not None:
            problems.append(problem)
    return problems


def _channel_problem(
    c: int, v: np.ndarray, limits: CheckLimits, settled: tuple[np.ndarray, np.ndarray, int] | None
) -> Problem | None:
    name = f"v{c + 1}"
    bad = ~np.isfinite(v)
    if bad.any():
        return Problem("non-finite", c + 1, f"{name} not finite: {int(bad.sum())} of {len(v)} samples")
    rail = np.abs(v) >= limits.saturation_v
    if rail.any():
        return Problem(
            "saturated",
            c + 1,
            f"{name} saturated: {int(rail.sum())} of {len(v)} samples at the ADC's rail "
            f"(|v| >= {limits.saturation_v:g} V)",
        )
    n, one_value = len(v), len(v) > 0 and np.ptp(v) == 0.0
    if one_value and settled is not None and settled[2] > 0:
        lo, hi, n_settle = settled
        one_value = bool(lo[c] == hi[c] == v[0])
        n += n_settle
    if one_value and n >= FROZEN_MIN_SAMPLES:
        return Problem("frozen", c + 1, f"{name} frozen: all {n} samples of the station read {v[0]:.4f} V")
    std = float(np.std(v))
    if std > limits.noisy_std_v:
        return Problem(
            "noisy", c + 1, f"{name} noisy: std {std * 1e3:.0f} mV (limit {limits.noisy_std_v * 1e3:.0f} mV)"
        )
    return None


def check_drift(mean_v: np.ndarray, previous_mean_v: np.ndarray | None, limits: CheckLimits) -> list[Problem]:
    """A reference reading against the one before it: a channel that moved more than ``drift_v``."""
    if previous_mean_v is None:
        return []
    delta = np.asarray(mean_v, float) - np.asarray(previous_mean_v, float)
    return [
        Problem(
            "drift",
            c + 1,
            f"v{c + 1} drifted {d * 1e3:+.1f} mV since the last reference reading "
            f"(limit {limits.drift_v * 1e3:.0f} mV)",
        )
        for c, d in enumerate(delta)
        if abs(d) > limits.drift_v
    ]


def pick_rows(n_samples: int, rows: int | None) -> np.ndarray:
    """Indices of the rows written out of ``n_samples``: all, or ``rows`` evenly spaced."""
    if rows is None or rows >= n_samples:
        return np.arange(n_samples)
    return np.round(np.linspace(0, n_samples - 1, rows)).astype(int)
