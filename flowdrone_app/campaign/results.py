"""A campaign's flights read back from its folder into values: :class:`FlightData` per finished log, a
:class:`Problem` per log or folder that cannot be used, and ``campaign.json`` when it is there.

:func:`load_flights` reads every ``DIR/flights/<id>/`` log (CSV + sidecar; ``campaign.json``, when it is
there, only says which flight folders belong to the campaign) and recomputes each flight's metrics from
the CSV positions with :func:`flowdrone_app.core.metrics.axis_metrics`, noting any that differ from the
sidecar's. A corrupt, partial or aborted log is a :class:`Problem`; it never stops the reading.

Imports the campaign folder's layout (``logs``), the direction labels (``spec``), the metrics (``core``)
and the flight-log reader (``runtime``); no statistics across flights, no output.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from flowdrone_app.campaign import logs
from flowdrone_app.campaign.spec import condition_of_id, direction_label
from flowdrone_app.core.metrics import AxisMetrics, axis_metrics
from flowdrone_app.runtime.flight_log import read_log

METRICS = ("max_error_m", "gust_max_error_m", "startup_max_error_m", "mse_m2", "range_m")
ONSET_WINDOW_S = 0.75  # the paper shifted trajectories within +-0.75 s to align the gust onset
METRIC_TOLERANCE = 1e-4  # CSV positions carry 7 significant digits; the sidecar's come from full precision


@dataclass
class FlightData:
    """One finished flight as read back from its log."""

    id: str
    group: str
    controller: str
    seed: int
    direction_deg: float
    direction_label: str
    csv: str  # relative to the campaign folder
    t_s: np.ndarray
    pos_enu_m: np.ndarray  # N x 3
    phase: np.ndarray
    wind_est_enu_m_s: np.ndarray
    wind_raw_enu_m_s: np.ndarray
    wind_true_enu_m_s: np.ndarray
    setpoint_enu_m: np.ndarray
    axis_enu: np.ndarray
    metrics: AxisMetrics
    mission: dict[str, Any]
    sweep: dict[str, Any] = field(default_factory=dict)
    condition: str = ""  # the campaign's [conditions] name; "" without conditions
    # "truth": ``pos_enu_m`` is the simulator's true position (PX4 SITL on FlowDrone's simulator kept it
    # beside the log); "log": what the controller saw, as logged (the truth itself, in the lockstep sim)
    positions: str = "log"

    def along_axis_error_m(self) -> np.ndarray:
        return self.pos_enu_m @ self.axis_enu - float(self.setpoint_enu_m @ self.axis_enu)

    def gust_onset_s(self) -> float:
        """The gust onset: the gust phase start, refined to where the wind along the gust axis first
        reaches a fifth of the peak speed (the simulator's true wind, else the estimate), within +-0.75 s."""
        gust = np.flatnonzero(self.phase > 0)
        if len(gust) == 0:
            return float(self.t_s[0])
        t_phase = float(self.t_s[gust[0]])
        threshold = max(0.5, 0.2 * float(self.mission.get("peak_speed_m_s", 5.0)))
        for wind in (self.wind_true_enu_m_s, self.wind_est_enu_m_s):
            along = wind @ self.axis_enu
            window = (np.abs(self.t_s - t_phase) <= ONSET_WINDOW_S) & np.isfinite(along)
            if window.any():
                hits = np.flatnonzero(window & (along >= threshold))
                return float(self.t_s[hits[0]]) if len(hits) else t_phase
        return t_phase


@dataclass(frozen=True)
class Problem:
    name: str  # the log or flight folder, relative to the campaign folder
    why: str


class CampaignJson(NamedTuple):
    """``campaign.json`` (None when missing or unreadable) and the problem that made it so."""

    campaign: dict[str, Any] | None
    problems: list[Problem]


class LoadedFlights(NamedTuple):
    """The finished, readable flights, and every other log or flight folder with its reason."""

    flights: list[FlightData]
    problems: list[Problem]


def read_campaign_json(out_dir: Path) -> CampaignJson:
    path = out_dir / logs.CAMPAIGN_JSON
    if not path.exists():
        return CampaignJson(
            None, [Problem(logs.CAMPAIGN_JSON, "missing: settings and group order from the logs alone")]
        )
    data = logs.read_json(path)
    if not isinstance(data, dict):
        return CampaignJson(
            None, [Problem(logs.CAMPAIGN_JSON, "not readable JSON: settings and group order from the logs")]
        )
    return CampaignJson(data, [])


def _columns(cols: dict[str, list[float]], prefix: str, unit: str) -> np.ndarray:
    return np.column_stack([np.asarray(cols[f"{prefix}_{a}_{unit}"], dtype=float) for a in "xyz"])


def _identity(flight_dir: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """Group, controller, seed, direction, condition: from flight.json, else from the log's own sidecar
    (and the condition from the folder's name)."""
    rec = logs.read_json(flight_dir / logs.FLIGHT_JSON)
    mission = meta.get("config", {}).get("mission", {})
    direction = float(mission.get("direction_deg", 0.0))
    if isinstance(rec, dict) and "group" in rec:
        return {
            "id": str(rec.get("id", flight_dir.name)),
            "group": str(rec["group"]),
            "controller": str(rec.get("controller", meta.get("controller", rec["group"]))),
            "seed": int(rec.get("seed", meta.get("seed", 0))),
            "direction_label": str(rec.get("direction_label", direction_label(direction))),
            "sweep": dict(rec.get("sweep") or {}),
            "condition": str(rec.get("condition") or ""),
        }
    controller = str(meta.get("controller", "unknown"))
    return {
        "id": flight_dir.name,
        "group": controller,
        "controller": controller,
        "seed": int(meta.get("seed", 0)),
        "direction_label": direction_label(direction),
        "sweep": {},
        "condition": condition_of_id(flight_dir.name),
    }


def _read_flight(out_dir: Path, flight_dir: Path, log: logs.FoundLog) -> tuple[FlightData, list[Problem]]:
    """One finished log; ValueError (with the reason) when its CSV or sidecar cannot be used."""
    meta = log.meta or {}
    rel = str(log.csv.relative_to(out_dir))
    try:
        cols = read_log(log.csv)
        pos = _columns(cols, "pos_enu", "m")
        t_s = np.asarray(cols["t_s"], dtype=float)
        phase = np.asarray(cols["phase"], dtype=float)
        wind = {k: _columns(cols, f"wind_{k}_enu", "m_s") for k in ("est", "raw", "true")}
    except KeyError as exc:
        raise ValueError(f"column {exc} missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read: {exc}") from None
    if len(t_s) == 0:
        raise ValueError("no rows")
    if not np.isfinite(pos).all():
        raise ValueError("non-finite positions")
    mission = meta.get("config", {}).get("mission", {})
    if "setpoint_enu_m" in mission:
        setpoint = np.asarray(mission["setpoint_enu_m"], dtype=float)
    else:  # a sidecar without the configuration: the logged setpoint
        setpoint = _columns(cols, "sp_pos_enu", "m")[0]
    direction = float(mission.get("direction_deg", 0.0))
    a = math.radians(direction)
    axis = np.array([math.cos(a), math.sin(a), 0.0])
    true_pos, truth_trouble = _true_positions(log.csv, t_s)
    positions = "log"
    if true_pos is not None:  # judged on the truth (the paper's motion capture), as the flight was
        pos, positions = true_pos, "truth"
    gust_rows = np.flatnonzero(phase > 0)  # the log's phase column: the gust phase from calm_time_s on
    metrics = axis_metrics(pos, setpoint, axis, int(gust_rows[0]) if len(gust_rows) else len(pos))
    ident = _identity(flight_dir, meta)
    problems = []
    result = meta.get("result") or {}
    if truth_trouble is None and true_pos is None and result.get("truth"):
        truth_trouble = "the flight was judged on a truth that is not beside its log"
    if truth_trouble is not None:
        problems.append(Problem(rel, f"{truth_trouble}: judged on the logged estimate instead"))
    side = (
        (result.get("truth") or {}).get("metrics") if positions == "truth" else result.get("metrics")
    ) or {}
    differs = [
        m
        for m in METRICS
        if isinstance(side.get(m), (int, float)) and abs(side[m] - getattr(metrics, m)) > METRIC_TOLERANCE
    ]
    if differs:
        problems.append(Problem(rel, f"metrics recomputed from the CSV differ from the sidecar's: {differs}"))
    flight = FlightData(
        csv=rel,
        direction_deg=direction,
        t_s=t_s,
        pos_enu_m=pos,
        phase=phase,
        wind_est_enu_m_s=wind["est"],
        wind_raw_enu_m_s=wind["raw"],
        wind_true_enu_m_s=wind["true"],
        setpoint_enu_m=setpoint,
        axis_enu=axis,
        metrics=metrics,
        mission=mission,
        positions=positions,
        **ident,
    )
    return flight, problems


def _true_positions(csv: Path, t_s: np.ndarray) -> tuple[np.ndarray | None, str | None]:
    """The true positions at the log's ticks, where the flight kept the simulator's truth beside its log
    (``<log>.px4/truth.npz``: PX4 SITL on FlowDrone's simulator; ``<log>.truth.npz``: the lockstep
    simulator under an estimate model), and why a truth file there cannot be used; (None, None) where
    there is none."""
    path = next(
        (p for p in (csv.with_suffix(".px4") / "truth.npz", csv.with_suffix(".truth.npz")) if p.is_file()),
        None,
    )
    if path is None:
        return None, None
    name = path.name if path.parent == csv.parent else f"{path.parent.name}/{path.name}"
    try:
        with np.load(path) as z:
            rows, columns, key_s = (
                np.asarray(z["rows"], dtype=float),
                [str(c) for c in z["columns"]],
                float(z["wind_key_s"]),
            )
        col = {name: i for i, name in enumerate(columns)}
        t = rows[:, col["t_s"]]
        pos = np.column_stack([rows[:, col[c]] for c in ("x_enu_m", "y_enu_m", "z_enu_m")])
    except (OSError, ValueError, KeyError, IndexError, EOFError, zipfile.BadZipFile) as exc:
        return None, f"{name} unreadable ({type(exc).__name__}: {exc})"
    if not np.isfinite(key_s):
        return None, f"{name}: the mission's start was never keyed"
    if len(t) < 2:
        return None, f"{name}: fewer than two rows"
    at = t_s + key_s
    if at[0] < t[0] - 1e-6 or at[-1] > t[-1] + 1e-6:  # summed clocks
        return (
            None,
            f"{name} covers {t[0]:.2f} .. {t[-1]:.2f} s, not the mission's {at[0]:.2f} .. {at[-1]:.2f} s",
        )
    if not np.isfinite(pos).all():
        return None, f"{name}: non-finite positions"
    return np.column_stack([np.interp(at, t, pos[:, i]) for i in range(3)]), None


def _flight_dirs(out_dir: Path, campaign: dict[str, Any] | None) -> tuple[list[Path], list[Problem]]:
    root = out_dir / logs.FLIGHTS_DIR
    present = sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    specs = [f for f in (campaign or {}).get("flights", []) if isinstance(f, dict)]
    listed = [f.get("id") for f in specs]
    if not listed:
        return present, []
    # a fault campaign's table and figures are of its unfaulted flights; the faulted ones have the
    # reliability table (campaign/reliability.py)
    unfaulted = [f.get("id") for f in specs if f.get("fault_label") in (None, "", "fnone")]
    names = {p.name for p in present}
    dirs = [root / i for i in unfaulted if i in names]
    extra = [
        Problem(str(p.relative_to(out_dir)), "not in campaign.json: ignored")
        for p in present
        if p.name not in listed
    ]
    return dirs, extra


def load_flights(out_dir: Path, campaign: dict[str, Any] | None = None) -> LoadedFlights:
    """Every finished, readable flight in ``out_dir``; every other log or flight named with its reason."""
    dirs, problems = _flight_dirs(out_dir, campaign)
    flights: list[FlightData] = []
    for fdir in dirs:
        found = logs.find_logs(fdir)
        finished = [f for f in found if f.finished]
        for f in found:
            if not f.finished:
                problems.append(Problem(str(f.path.relative_to(out_dir)), f"{f.state}: {f.why}"))
        if not finished:
            if not found:
                problems.append(Problem(str(fdir.relative_to(out_dir)), "no flight log"))
            continue
        try:
            flight, notes = _read_flight(out_dir, fdir, finished[0])
        except ValueError as exc:
            why = str(exc).replace(f"{finished[0].csv}:", "line ")  # read_log names the file: we do already
            problems.append(Problem(str(finished[0].csv.relative_to(out_dir)), f"corrupt: {why}"))
            continue
        flights.append(flight)
        problems.extend(notes)
        for extra in finished[1:]:
            problems.append(Problem(str(extra.csv.relative_to(out_dir)), "a second finished log: not used"))
    return LoadedFlights(flights, problems)
