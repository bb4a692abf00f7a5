"""The report of a campaign, rebuilt from its flight logs alone: Table I, the figures, one HTML page.

``build_report(DIR)`` reads every ``DIR/flights/<id>/`` log (CSV + sidecar; ``campaign.json``, when it is
there, only says which flight folders belong to the campaign, which flights failed, the order of the
groups and the settings shown), recomputes each flight's metrics from the CSV positions
with :func:`flowdrone_app.core.metrics.axis_metrics` (and notes any that differ from the sidecar's), and
writes into ``DIR/report/``:

- ``table.md``, ``table.csv``: mean and sample std of max error, MSE and range along the gust axis per
  group (and per gust direction when there are several), with the paper's hardware Table I beside the
  three paper controllers;
- ``xy_trajectories[_dNNN].png``: the X-Y path of every flight, one panel per group, start marks x;
- ``mean_gust_axis.png``: the mean position along the gust axis per group, a band of +-1 std, the flights
  aligned at their gust onset;
- ``wind_estimate.png``: raw and filtered wind estimate of a representative flight (the median, by max
  error, of the wind-aware flights);
- ``report.html``: one self-contained page (figures embedded) with the table, figures and settings;
- ``report.json``: the same numbers, and every log that was skipped and why.

A corrupt, partial or aborted log is named in the report and skipped; it never stops it.
"""

from __future__ import annotations

import base64
import csv
import html
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowdrone_app.campaign import logs
from flowdrone_app.campaign.spec import direction_label
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.core.metrics import AxisMetrics, axis_metrics
from flowdrone_app.runtime.flight_log import read_log

METRICS = ("max_error_m", "mse_m2", "range_m")
METRIC_LABELS = {"max_error_m": "max error (m)", "mse_m2": "MSE (m²)", "range_m": "range (m)"}
# The paper's Table I: hardware, mean (std) over 10 flights each (Sec. V-C). Means as in cli.PAPER_TABLE_I.
PAPER_TABLE_I = {
    "wind-aware": {"max_error_m": (0.441, 0.064), "mse_m2": (0.035, 0.006), "range_m": (0.538, 0.072)},
    "wind-unaware": {"max_error_m": (0.582, 0.094), "mse_m2": (0.079, 0.013), "range_m": (0.773, 0.100)},
    "baseline": {"max_error_m": (0.780, 0.142), "mse_m2": (0.057, 0.016), "range_m": (0.962, 0.222)},
}
CONTROLLER_ORDER = ("wind-aware", "wind-unaware", "baseline", "wind-feedforward")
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


@dataclass
class GroupStats:
    group: str
    controller: str
    direction_label: str
    direction_deg: float | None  # None when swept
    flights: int
    mean: dict[str, float]
    std: dict[str, float]

    @property
    def paper(self) -> dict[str, tuple[float, float]] | None:
        return PAPER_TABLE_I.get(self.controller) if self.group == self.controller else None


@dataclass
class Report:
    out_dir: Path
    report_dir: Path
    flights: list[FlightData]
    stats: list[GroupStats]
    problems: list[Problem]
    failed: list[dict[str, Any]]
    campaign: dict[str, Any] | None
    files: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "dir": str(self.out_dir),
            "files": self.files,
            "flights": len(self.flights),
            "table": [stats_row(s) for s in self.stats],
            "skipped": [{"name": p.name, "why": p.why} for p in self.problems],
            "failed": self.failed,
        }


# --- reading the logs -------------------------------------------------------------------------------


def _columns(cols: dict[str, list[float]], prefix: str, unit: str) -> np.ndarray:
    return np.column_stack([np.asarray(cols[f"{prefix}_{a}_{unit}"], dtype=float) for a in "xyz"])


def _identity(flight_dir: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """Group, controller, seed, direction: from flight.json, else from the log's own sidecar."""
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
        }
    controller = str(meta.get("controller", "unknown"))
    return {
        "id": flight_dir.name,
        "group": controller,
        "controller": controller,
        "seed": int(meta.get("seed", 0)),
        "direction_label": direction_label(direction),
        "sweep": {},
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
    metrics = axis_metrics(pos, setpoint, axis)
    ident = _identity(flight_dir, meta)
    problems = []
    side = (meta.get("result") or {}).get("metrics") or {}
    differs = [m for m in METRICS if m in side and abs(side[m] - getattr(metrics, m)) > METRIC_TOLERANCE]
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
        **ident,
    )
    return flight, problems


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


def load_flights(
    out_dir: Path, campaign: dict[str, Any] | None = None
) -> tuple[list[FlightData], list[Problem]]:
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
    return flights, problems


# --- the table --------------------------------------------------------------------------------------


def _group_order(flights: Sequence[FlightData], campaign: dict[str, Any] | None) -> list[str]:
    listed = list(((campaign or {}).get("spec") or {}).get("controllers") or [])
    seen = {f.group for f in flights}
    known = [g for g in listed if g in seen]
    rank = {c: i for i, c in enumerate(CONTROLLER_ORDER)}
    rest = sorted(seen - set(known), key=lambda g: (rank.get(g, len(rank)), g))
    return known + rest


def _direction_order(flights: Sequence[FlightData]) -> list[str]:
    labels = {f.direction_label: f.direction_deg for f in flights}
    return sorted(labels, key=lambda lab: (lab == "drnd", labels[lab]))


def _std(values: Sequence[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def group_stats(flights: Sequence[FlightData], campaign: dict[str, Any] | None = None) -> list[GroupStats]:
    """Mean and sample std of each metric, per direction (sorted) and group (the campaign's order)."""
    out = []
    for label in _direction_order(flights):
        for group in _group_order(flights, campaign):
            members = [f for f in flights if f.group == group and f.direction_label == label]
            if not members:
                continue
            values = {m: [getattr(f.metrics, m) for f in members] for m in METRICS}
            out.append(
                GroupStats(
                    group=group,
                    controller=members[0].controller,
                    direction_label=label,
                    direction_deg=None if label == "drnd" else members[0].direction_deg,
                    flights=len(members),
                    mean={m: float(np.mean(v)) for m, v in values.items()},
                    std={m: _std(v) for m, v in values.items()},
                )
            )
    return out


def stats_row(s: GroupStats) -> dict[str, Any]:
    row: dict[str, Any] = {
        "direction": s.direction_label,
        "direction_deg": "swept" if s.direction_deg is None else f"{s.direction_deg:g}",
        "group": s.group,
        "controller": s.controller,
        "flights": s.flights,
    }
    for m in METRICS:
        row[f"{m}_mean"] = round(s.mean[m], 6)
        row[f"{m}_std"] = round(s.std[m], 6)
    paper = s.paper
    for m in METRICS:
        row[f"paper_{m}_mean"] = paper[m][0] if paper else ""
        row[f"paper_{m}_std"] = paper[m][1] if paper else ""
    return row


def _direction_title(label: str, stats: Sequence[GroupStats]) -> str:
    if label == "drnd":
        return "gust direction swept"
    deg = next(s.direction_deg for s in stats if s.direction_label == label)
    return f"gust toward {deg:g} deg from +X ({label})"


def _vs_baseline(stats: Sequence[GroupStats], s: GroupStats) -> str:
    base = next((b for b in stats if b.controller == "baseline" and b.group == "baseline"), None)
    if base is None or base.mean["max_error_m"] <= 0:
        return ""
    return f"{100 * (s.mean['max_error_m'] / base.mean['max_error_m'] - 1):+.0f} %"


def _table_cells(stats: Sequence[GroupStats]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of one direction's Table I; the best sim value of each row in bold."""
    header = ["metric"]
    for s in stats:
        header.append(f"{s.group} (sim, n={s.flights})")
        if s.paper:
            header.append(f"{s.group} (paper, hardware)")
    rows = []
    for m in METRICS:
        best = min(s.mean[m] for s in stats)
        row = [METRIC_LABELS[m]]
        for s in stats:
            cell = f"{s.mean[m]:.3f} ({s.std[m]:.3f})"
            row.append(f"**{cell}**" if len(stats) > 1 and s.mean[m] == best else cell)
            if s.paper:
                row.append(f"{s.paper[m][0]:.3f} ({s.paper[m][1]:.3f})")
        rows.append(row)
    if any(s.group == "baseline" for s in stats):
        paper_base = PAPER_TABLE_I["baseline"]["max_error_m"][0]
        row = ["max error vs baseline"]
        for s in stats:
            row.append(_vs_baseline(stats, s))
            if s.paper:
                row.append(f"{100 * (s.paper['max_error_m'][0] / paper_base - 1):+.0f} %")
        rows.append(row)
    return header, rows


def tables_by_direction(stats: Sequence[GroupStats]) -> list[tuple[str, list[str], list[list[str]]]]:
    out = []
    for label in dict.fromkeys(s.direction_label for s in stats):
        members = [s for s in stats if s.direction_label == label]
        header, rows = _table_cells(members)
        out.append((_direction_title(label, stats), header, rows))
    return out


TABLE_NOTE = (
    "Mean (sample std) over each group's flights of the paper's metrics along the gust axis, recomputed "
    "from the positions in each flight log; bold: the best simulated value of the row. 'paper, hardware': "
    "the paper's Table I (10 hardware flights per controller)."
)


def table_markdown(stats: Sequence[GroupStats], title: str = "") -> str:
    parts = [f"# {title}\n\n" if title else "", TABLE_NOTE + "\n"]
    for heading, header, rows in tables_by_direction(stats):
        parts.append(f"\n## {heading}\n\n| " + " | ".join(header) + " |\n|" + " --- |" * len(header))
        parts.extend("\n| " + " | ".join(r) + " |" for r in rows)
        parts.append("\n")
    return "".join(parts)


def _write_table_csv(stats: Sequence[GroupStats], path: Path) -> None:
    rows = [stats_row(s) for s in stats]
    with path.open("w", encoding="utf-8", newline="") as fh:
        if not rows:
            return
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


# --- the figures ------------------------------------------------------------------------------------


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_xy(flights: Sequence[FlightData], groups: Sequence[str], path: Path, title: str) -> Path:
    """X-Y trajectory of every flight, one panel per group; starts marked x, the setpoint +."""
    plt = _pyplot()
    fig, axes = plt.subplots(
        1, len(groups), figsize=(4.2 * len(groups), 4.2), sharex=True, sharey=True, squeeze=False
    )
    for ax, group in zip(axes[0], groups, strict=True):
        members = [f for f in flights if f.group == group]
        for f in members:
            ax.plot(f.pos_enu_m[:, 0], f.pos_enu_m[:, 1], lw=0.9, alpha=0.8)
            ax.plot(f.pos_enu_m[0, 0], f.pos_enu_m[0, 1], "kx", ms=6)
        sp = members[0].setpoint_enu_m
        ax.plot(sp[0], sp[1], "r+", ms=12, mew=2)
        ax.set_title(f"{group} ({len(members)} flights)")
        ax.set_xlabel("X (East) [m]")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("Y (North) [m]")
    fig.suptitle(f"{title} (x: start, red +: setpoint)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def aligned_mean(members: Sequence[FlightData]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time from gust onset, and the mean and std of the along-gust-axis error on that common grid."""
    onsets = [f.gust_onset_s() for f in members]
    start = max(float(f.t_s[0]) - o for f, o in zip(members, onsets, strict=True))
    end = min(float(f.t_s[-1]) - o for f, o in zip(members, onsets, strict=True))
    dt = float(np.median(np.diff(members[0].t_s))) if len(members[0].t_s) > 1 else 1.0
    grid = np.arange(start, end + 1e-9, dt)
    curves = np.array(
        [np.interp(grid, f.t_s - o, f.along_axis_error_m()) for f, o in zip(members, onsets, strict=True)]
    )
    std = curves.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(grid)
    return grid, curves.mean(axis=0), std


def plot_mean_gust_axis(
    flights: Sequence[FlightData], groups: Sequence[str], directions: Sequence[str], path: Path
) -> Path:
    """Mean along-gust-axis position per group with a +-1 std band, flights aligned at gust onset."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(directions), 1, figsize=(9, 3.8 * len(directions)), squeeze=False)
    for ax, label in zip(axes[:, 0], directions, strict=True):
        for group in groups:
            members = [f for f in flights if f.group == group and f.direction_label == label]
            if not members:
                continue
            grid, mean, std = aligned_mean(members)
            (line,) = ax.plot(grid, mean, lw=1.8, label=f"{group} (n={len(members)})")
            ax.fill_between(grid, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
        ax.axvline(0.0, color="grey", lw=0.8, ls="--")
        ax.axhline(0.0, color="k", lw=0.6)
        axis_name = "X" if label == "d000" else "along-gust"
        ax.set_ylabel(f"{axis_name} error from setpoint [m]")
        deg = next(f.direction_deg for f in flights if f.direction_label == label)
        ax.set_title("gust direction swept" if label == "drnd" else f"gust toward {deg:g} deg from +X")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time from gust onset [s]")
    fig.suptitle("mean trajectory along the gust axis, ±1 std band, flights aligned at gust onset")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def representative_flight(flights: Sequence[FlightData]) -> FlightData | None:
    """The median flight, by max error, of the wind-aware flights (else of the first group with a wind
    estimate); the lower median for an even count."""
    with_wind = [
        f for f in flights if np.isfinite(f.wind_raw_enu_m_s).any() or np.isfinite(f.wind_est_enu_m_s).any()
    ]
    pool = [f for f in with_wind if f.controller == "wind-aware"]
    if not pool and with_wind:
        pool = [f for f in with_wind if f.group == with_wind[0].group]
    if not pool:
        return None
    ranked = sorted(pool, key=lambda f: (f.metrics.max_error_m, f.id))
    return ranked[(len(ranked) - 1) // 2]


def plot_wind(flight: FlightData, path: Path) -> Path:
    """Raw and filtered wind estimate along the gust axis of one flight, with the simulator's truth."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 3.8))
    axis = flight.axis_enu
    ax.plot(flight.t_s, flight.wind_raw_enu_m_s @ axis, color="tab:blue", lw=0.7, label="raw estimate")
    ax.plot(flight.t_s, flight.wind_est_enu_m_s @ axis, color="tab:orange", lw=1.6, label="filtered estimate")
    true = flight.wind_true_enu_m_s @ axis
    if np.isfinite(true).any():
        ax.plot(flight.t_s, true, "k--", lw=1.0, label="true wind (simulator)")
    ax.axvline(flight.gust_onset_s(), color="grey", lw=0.8, ls=":")
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("wind along the gust axis [m/s]")
    ax.set_title(
        f"{flight.id}: the median {flight.group} flight by max error ({flight.metrics.max_error_m:.3f} m)"
    )
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _figures(flights: Sequence[FlightData], groups: Sequence[str], report_dir: Path) -> dict[str, Path]:
    directions = _direction_order(flights)
    out: dict[str, Path] = {}
    for label in directions:
        name = "xy_trajectories.png" if len(directions) == 1 else f"xy_trajectories_{label}.png"
        members = [f for f in flights if f.direction_label == label]
        title = "X-Y trajectories" + ("" if len(directions) == 1 else f", {label}")
        present = [g for g in groups if any(f.group == g for f in members)]
        out[name] = plot_xy(members, present, report_dir / name, title)
    out["mean_gust_axis.png"] = plot_mean_gust_axis(
        flights, groups, directions, report_dir / "mean_gust_axis.png"
    )
    rep = representative_flight(flights)
    if rep is not None:
        out["wind_estimate.png"] = plot_wind(rep, report_dir / "wind_estimate.png")
    return out


# --- the HTML page ----------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.6em 0 1.4em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}img{max-width:100%}
.small{font-size:0.85em;color:#555}code{background:#f5f5f5;padding:0 3px}
"""


def _html_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    def cell(v: Any, tag: str) -> str:
        text = str(v) if str(v).startswith("<a href=") else html.escape(str(v))
        if text.startswith("**") and text.endswith("**"):
            text = f"<b>{text[2:-2]}</b>"
        return f"<{tag}>{text}</{tag}>"

    head = "".join(cell(h, "th") for h in header)
    body = "".join("<tr>" + "".join(cell(v, "td") for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _settings_rows(report: Report) -> list[tuple[str, str]]:
    spec = (report.campaign or {}).get("spec") or {}
    rows = [
        (k, json.dumps(v) if not isinstance(v, str) else v)
        for k, v in spec.items()
        if v not in (None, [], {}, "")
    ]
    status = (report.campaign or {}).get("status")
    if status:
        rows.append(("status (campaign.json)", json.dumps(status)))
    if report.flights:
        m = report.flights[0].mission
        keys = ("calm_time_s", "gust_time_s", "peak_speed_m_s", "setpoint_enu_m")
        rows.append(("mission (first log)", ", ".join(f"{k} = {m.get(k)}" for k in keys)))
    rows.append(("flights in the report", str(len(report.flights))))
    return rows


def _img(path: Path) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<p><img alt="{html.escape(path.name)}" src="data:image/png;base64,{data}"></p>'


def _flight_rows(flights: Sequence[FlightData]) -> list[list[str]]:
    return [
        [
            f.id,
            f.group,
            str(f.seed),
            f"{f.direction_deg:g}",
            f"{f.metrics.max_error_m:.3f}",
            f"{f.metrics.mse_m2:.4f}",
            f"{f.metrics.range_m:.3f}",
            ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in f.sweep.items()),
            f"<a href='../{html.escape(f.csv)}'>{html.escape(f.csv)}</a>",
        ]
        for f in flights
    ]


def write_html(report: Report, figures: dict[str, Path], path: Path) -> Path:
    name = ((report.campaign or {}).get("spec") or {}).get("name", report.out_dir.name)
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(str(name))}</title>",
        f"<style>{_CSS}</style></head><body><h1>Campaign {html.escape(str(name))}</h1>",
        "<p class='small'>Rebuilt from the flight logs in "
        f"<code>{html.escape(str(report.out_dir))}</code>.</p>",
        "<h2>Table I</h2>",
        f"<p class='small'>{html.escape(TABLE_NOTE)}</p>",
    ]
    for heading, header, rows in tables_by_direction(report.stats):
        parts.append(f"<h3>{html.escape(heading)}</h3>{_html_table(header, rows)}")
    parts.append("<h2>Figures</h2>")
    parts.extend(_img(p) for p in figures.values())
    parts.append("<h2>Settings</h2>" + _html_table(["setting", "value"], _settings_rows(report)))
    if report.problems or report.failed:
        probs = [(p.name, p.why) for p in report.problems]
        probs += [(f"flights/{f.get('id')}", f"failed: {f.get('error')}") for f in report.failed]
        parts.append("<h2>Skipped or failed</h2>" + _html_table(["log", "why"], probs))
    header = [
        "flight",
        "group",
        "seed",
        "direction (deg)",
        "max error (m)",
        "MSE (m²)",
        "range (m)",
        "swept",
        "log",
    ]
    parts.append("<h2>Flights</h2>" + _html_table(header, _flight_rows(report.flights)))
    parts.append("</body></html>\n")
    path.write_text("".join(parts), encoding="utf-8")
    return path


# --- the whole report -------------------------------------------------------------------------------


def read_campaign_json(out_dir: Path) -> tuple[dict[str, Any] | None, list[Problem]]:
    path = out_dir / logs.CAMPAIGN_JSON
    if not path.exists():
        return None, [Problem(logs.CAMPAIGN_JSON, "missing: settings and group order from the logs alone")]
    data = logs.read_json(path)
    if not isinstance(data, dict):
        return None, [
            Problem(logs.CAMPAIGN_JSON, "not readable JSON: settings and group order from the logs")
        ]
    return data, []


def compute(out_dir: str | Path) -> Report:
    """Read the logs and compute the table (no figures, no files written)."""
    out = Path(out_dir)
    if not out.is_dir():
        raise ConfigError(f"{out}: no such campaign folder")
    campaign, problems = read_campaign_json(out)
    flights, more = load_flights(out, campaign)
    problems += more
    if not flights:
        listing = "; ".join(f"{p.name}: {p.why}" for p in problems) or "no flights/ folder"
        raise ConfigError(f"{out}: no finished flight log to report on ({listing})")
    failed = [
        f for f in (campaign or {}).get("flights", []) if isinstance(f, dict) and f.get("status") == "failed"
    ]
    return Report(
        out, out / logs.REPORT_DIR, flights, group_stats(flights, campaign), problems, failed, campaign
    )


def build_report(out_dir: str | Path) -> Report:
    """Rebuild table, figures and HTML page of the campaign in ``out_dir`` from its logs."""
    report = compute(out_dir)
    rd = report.report_dir
    rd.mkdir(parents=True, exist_ok=True)
    title = "Campaign " + str(((report.campaign or {}).get("spec") or {}).get("name", report.out_dir.name))
    md = table_markdown(report.stats, title)
    if report.problems:
        md += "\nSkipped or noted:\n\n" + "".join(f"- `{p.name}`: {p.why}\n" for p in report.problems)
    (rd / "table.md").write_text(md, encoding="utf-8")
    _write_table_csv(report.stats, rd / "table.csv")
    groups = _group_order(report.flights, report.campaign)
    figures = _figures(report.flights, groups, rd)
    write_html(report, figures, rd / "report.html")
    from flowdrone_app.campaign.reliability import write_reliability

    reliability = write_reliability(report.out_dir, rd)
    names = ["table.md", "table.csv", *figures, *reliability, "report.html", "report.json"]
    report.files = {n: str(rd / n) for n in names}
    (rd / "report.json").write_text(json.dumps(report.as_dict(), indent=2) + "\n", encoding="utf-8")
    return report
