"""The live telemetry's schema: :class:`TelemetrySnapshot`, what the observers see of one control tick,
and its strict-JSON form.

Pure data: plain Python values only (floats, ints, bools, strings, tuples; NaN or None where a value is
missing). Imports the standard library only; no I/O, no clocks. ``runtime.snapshot_builder`` fills it,
``runtime.telemetry_hub`` fans it out, the dashboard and the server read it.

Frames and units are the project's: world ENU (x East, y North, z Up), body FLU; wind directions are
the direction the wind blows *toward*, in degrees from +X (East) counter-clockwise, in [0, 360).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

SCHEMA_VERSION = 3  # 2: envelope_state; 3: daq_link
"""Version of :class:`TelemetrySnapshot`'s fields; bump it when a field is added, renamed or removed."""

CALM_SPEED_M_S = 0.1
"""Below this horizontal speed a wind direction means nothing: it is reported as NaN."""

Vec3 = tuple[float, float, float]


def horizontal_speed_dir(v: Sequence[float]) -> tuple[float, float]:
    """Horizontal speed (m/s) and direction (deg from +X, counter-clockwise, [0, 360)) of an ENU vector.

    NaN components give (NaN, NaN); a speed under :data:`CALM_SPEED_M_S` gives a NaN direction.
    """
    x, y = float(v[0]), float(v[1])
    speed = math.hypot(x, y)
    if not math.isfinite(speed):
        return math.nan, math.nan
    if speed < CALM_SPEED_M_S:
        return speed, math.nan
    return speed, math.degrees(math.atan2(y, x)) % 360.0


@dataclass(frozen=True, slots=True)
class LinkCounters:
    """The MAST link's counters (``backends.mast_link.MastLinkStats.counters``, docs/MAST_LINK.md), for
    a DAQ behind a network link: every datagram is in one of the first six."""

    received: int = 0  # taken into the stream
    bad: int = 0  # garbled: not a MAST packet
    late: int = 0  # a little behind the stream: late, duplicated, replayed
    rejected_jumps: int = 0  # far off the stream's sequence or time: held as candidates, never taken
    foreign: int = 0  # from another source while the established one streams
    conflicts: int = 0  # a different packet under a sequence number already taken (a forgery)
    lost: int = 0  # packets missing from the stream (sequence gaps)
    resyncs: int = 0  # switches to a confirmed new stream (a restarted sender)
    dropped_samples: int = 0  # samples the receiver let go (buffer overflow, voided by a conflict)

    @classmethod
    def from_mapping(cls, counters: Mapping[str, int]) -> LinkCounters:
        """From the link's counter dictionary; names it does not know are left out, missing ones are 0."""
        return cls(**{f.name: int(counters[f.name]) for f in fields(cls) if f.name in counters})

    @property
    def anomalies(self) -> int:
        """Datagrams that were not simply the stream: everything but ``received``, plus the packets lost."""
        return self.bad + self.late + self.rejected_jumps + self.foreign + self.conflicts + self.lost


def _json_value(v: Any) -> Any:
    """``v`` with every non-finite float replaced by None (strict JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, tuple):
        return [_json_value(x) for x in v]
    if isinstance(v, LinkCounters):
        return {f.name: getattr(v, f.name) for f in fields(v)}
    return v


@dataclass(frozen=True, slots=True)
class TelemetrySnapshot:
    """What the observers see of one control tick. Plain values; NaN (or None) means "not known"."""

    # --- the flight -------------------------------------------------------------------------------
    seq: int  # tick number, from 0
    mission: str
    phase: str  # "calm" | "gust" | "landing" | ...
    t_s: float  # mission time
    duration_s: float
    remaining_s: float  # the countdown
    controller_requested: str
    controller_in_charge: str
    fallback_reason: str  # "" when the requested controller is in charge
    envelope_state: str  # "" inside (never left); "OUTSIDE: ...", "ENDED: ...", "left at t = ... s: ..."
    backend: str
    # --- the vehicle ------------------------------------------------------------------------------
    pos_enu_m: Vec3
    setpoint_enu_m: Vec3
    pos_err_enu_m: Vec3  # position - setpoint
    pos_err_m: float  # its norm
    pos_err_axis_m: float  # signed, along the gust axis (the axis of the metrics)
    vel_enu_m_s: Vec3
    roll_deg: float
    pitch_deg: float
    yaw_deg: float  # from East, counter-clockwise
    cmd_rate_flu_rad_s: Vec3  # what was sent, after the safety limits
    cmd_thrust_n: float
    # --- the wind ---------------------------------------------------------------------------------
    wind_valid: bool
    wind_source: str  # "truth" | "sensor" | "sensor-physical" | "none"
    wind_reason: str  # why the estimate is invalid ("" when valid)
    wind_enu_m_s: Vec3  # filtered (rolling max); NaN when invalid
    wind_raw_enu_m_s: Vec3  # latest unfiltered sample; NaN when there is none
    wind_speed_m_s: float  # horizontal, filtered
    wind_dir_deg: float  # toward, from +X CCW
    wind_raw_speed_m_s: float
    wind_raw_dir_deg: float
    wind_true_enu_m_s: Vec3 | None  # the simulator's ground truth; None on a real vehicle
    wind_true_speed_m_s: float
    hotwire_v: tuple[float, ...] | None  # the five latest MAST voltages; None without a DAQ
    # --- health -----------------------------------------------------------------------------------
    loop_rate_hz: float  # measured over the recent window
    loop_nominal_hz: float
    loop_jitter_p99_ms: float  # p99 of |tick interval - nominal period| over the recent window
    loop_overruns: int
    loop_compute_us: float  # the last tick's compute time
    link_age_s: float  # age of the latest vehicle telemetry; NaN when not known
    link_state: str  # "ok" | "stale" | "lost" | "n/a"
    daq_present: bool
    daq_samples_per_s: float
    daq_invalid_ticks: int
    daq_errors: int
    daq_last_reason: str  # the latest reason a tick's wind was invalid ("" if none yet)
    daq_last_reason_t_s: float
    daq_state: str  # "ok" | "degraded" | "down" | "n/a"
    # --- the paper's metrics so far, along the gust axis (core.metrics.axis_metrics) ----------------
    metrics_axis: str
    metrics_ticks: int
    metrics_max_error_m: float
    metrics_mse_m2: float
    metrics_range_m: float
    # --- recent history, oldest first, one value per tick (sparklines) ------------------------------
    hist_wind_speed_m_s: tuple[float, ...]
    hist_wind_raw_speed_m_s: tuple[float, ...]
    hist_pos_err_m: tuple[float, ...]
    # --- the DAQ's network link (the MAST link), None when the DAQ has none -------------------------
    daq_link: LinkCounters | None = None
    schema_version: int = SCHEMA_VERSION
    _json: dict[bool, str] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )  # to_json()'s cache

    def as_dict(self, history: bool = True) -> dict[str, Any]:
        """The snapshot as strict-JSON-ready values: tuples become lists, NaN becomes None.

        ``history=False`` leaves out the ``hist_*`` sparkline buffers (a streaming client keeps its own).
        """
        names = _FIELD_NAMES if history else _FIELD_NAMES_NO_HISTORY
        return {name: _json_value(getattr(self, name)) for name in names}

    def to_json(self, history: bool = True) -> str:
        """``json.dumps(as_dict(history))``, encoded once per snapshot and variant (every subscriber
        sends the same text)."""
        text = self._json.get(history)
        if text is None:
            text = json.dumps(self.as_dict(history), allow_nan=False, separators=(",", ":"))
            self._json[history] = text
        return text


_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(TelemetrySnapshot) if not f.name.startswith("_"))
_FIELD_NAMES_NO_HISTORY = tuple(n for n in _FIELD_NAMES if not n.startswith("hist_"))
SNAPSHOT_FIELDS = _FIELD_NAMES
"""The keys of :meth:`TelemetrySnapshot.as_dict`."""
