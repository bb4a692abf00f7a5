"""Table I of a campaign as text: one table per condition and gust direction (:func:`tables_by_direction`,
which the markdown, the HTML page and the terminal share), the conditions' summary table
(:func:`condition_table`), ``table.md``, and the flat rows of ``table.csv`` and ``report.json``
(:func:`stats_rows`, :func:`condition_rows`).

Imports the statistics of ``statistics`` (and the metric names of ``results``); no figures.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from flowdrone_app.campaign.results import METRICS
from flowdrone_app.campaign.statistics import PAPER_TABLE_I, ConditionStats, GroupStats, is_baseline

METRIC_LABELS = {
    "max_error_m": "max error (m)",
    "gust_max_error_m": "gust-phase max error (m)",
    "startup_max_error_m": "start-up max error (m)",
    "mse_m2": "MSE (m²)",
    "range_m": "range (m)",
}
TABLE_NOTE = (
    "Mean (sample std) over each group's flights of the paper's metrics along the gust axis, recomputed "
    "from the positions in each flight log; bold: the best simulated value of the row. 'paper, hardware': "
    "the paper's Table I (10 hardware flights per controller). The max error is the paper's, over the whole "
    "flight; split at the gust's onset (mission time calm_time_s): the gust-phase max error, from the onset "
    "on, and the start-up max error before it (settling from the random start offset, in calm air)."
)
CONDITION_TABLE_TITLE = "condition x controller: mean max error (std)"
SPLIT_TABLE_TITLES = {
    "gust_max_error_m": "condition x controller: mean gust-phase max error (std), from the gust's onset",
    "startup_max_error_m": "condition x controller: mean start-up max error (std), before the gust",
}
SPLIT_NOTE = (
    "The max error split at the gust's onset (mission time calm_time_s), mean (sample std) along the gust "
    "axis (m) over each group's flights under each condition; bold: the lowest of the row."
)
CONDITION_NOTE = (
    "Mean (sample std) of the max error along the gust axis (m) over each group's flights under each "
    "condition (all its directions); bold: the lowest of the row. 'vs baseline': the change of the mean "
    "max error against the baseline's under the same condition, and in parentheses the flights whose max "
    "error exceeds that of the baseline's flight with the same seed and direction, of those compared."
)


class DirectionTable(NamedTuple):
    """One gust direction's (of one condition's) Table I, or the conditions' summary: a heading, the
    column headers and the rows of cells (the best simulated value of a row in ``**bold**``)."""

    heading: str
    header: list[str]
    rows: list[list[str]]


def stats_row(s: GroupStats, condition: bool | None = None) -> dict[str, Any]:
    """One group's numbers as a flat row (``table.csv``, ``report.json``); the paper's cells blank for a
    group it has no numbers for. A ``condition`` column first when ``condition`` (default: when the row
    has one)."""
    with_condition = bool(s.condition) if condition is None else condition
    row: dict[str, Any] = {"condition": s.condition} if with_condition else {}
    row |= {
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
        row[f"paper_{m}_mean"] = paper[m].mean if paper and m in paper else ""
        row[f"paper_{m}_std"] = paper[m].std if paper and m in paper else ""
    return row


def stats_rows(stats: Sequence[GroupStats]) -> list[dict[str, Any]]:
    """Every group's row; all with a ``condition`` column when any has a condition."""
    with_condition = any(s.condition for s in stats)
    return [stats_row(s, with_condition) for s in stats]


def _direction_title(label: str, stats: Sequence[GroupStats]) -> str:
    if label == "drnd":
        title = "gust direction swept"
    else:
        deg = next(s.direction_deg for s in stats if s.direction_label == label)
        title = f"gust toward {deg:g} deg from +X ({label})"
    condition = stats[0].condition if stats else ""
    return f"condition {condition}: {title}" if condition else title


def _vs_baseline(stats: Sequence[GroupStats], s: GroupStats) -> str:
    base = next((b for b in stats if is_baseline(b.group, b.controller)), None)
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
                row.append(f"{s.paper[m].mean:.3f} ({s.paper[m].std:.3f})" if m in s.paper else "")
        rows.append(row)
    if any(s.group == "baseline" for s in stats):
        paper_base = PAPER_TABLE_I["baseline"]["max_error_m"].mean
        row = ["max error vs baseline"]
        for s in stats:
            row.append(_vs_baseline(stats, s))
            if s.paper:
                row.append(f"{100 * (s.paper['max_error_m'].mean / paper_base - 1):+.0f} %")
        rows.append(row)
    return header, rows


def tables_by_direction(stats: Sequence[GroupStats]) -> list[DirectionTable]:
    """One table per condition and gust direction, in the order of ``stats``."""
    out = []
    for key in dict.fromkeys((s.condition, s.direction_label) for s in stats):
        members = [s for s in stats if (s.condition, s.direction_label) == key]
        header, rows = _table_cells(members)
        out.append(DirectionTable(_direction_title(key[1], members), header, rows))
    return out


def _pct(value: float | None) -> str:
    return "" if value is None else f"{value:+.0f} %"


def summary_tables(
    cstats: Sequence[ConditionStats], conditions: Mapping[str, Sequence[str]] | None = None
) -> list[tuple[DirectionTable, str]]:
    """The conditions' summaries with their notes: the max error (against the baseline), then the
    gust-phase and the start-up max errors. Empty for a campaign without conditions."""
    first = condition_table(cstats, conditions)
    if first is None:
        return []
    out = [(first, CONDITION_NOTE)]
    for metric in SPLIT_TABLE_TITLES:
        table = condition_table(cstats, conditions, metric)
        if table is not None:
            out.append((table, SPLIT_NOTE))
    return out


def condition_table(
    cstats: Sequence[ConditionStats],
    conditions: Mapping[str, Sequence[str]] | None = None,
    metric: str = "max_error_m",
) -> DirectionTable | None:
    """The summary: one row per condition, each group's mean (std) ``metric`` (the lowest in bold), then,
    for the max error, each other group's change against the baseline. ``conditions``: the overrides of
    each, to show them. None for a campaign without conditions."""
    if not cstats:
        return None
    groups = list(dict.fromkeys(c.group for c in cstats))
    has_base = any(is_baseline(c.group, c.controller) for c in cstats) and metric == "max_error_m"
    compared = [g for g in groups if g != "baseline"] if has_base else []
    header = ["condition", "overrides", *groups, *(f"{g} vs baseline" for g in compared)]
    rows = []
    for condition in dict.fromkeys(c.condition for c in cstats):
        cells = {c.group: c for c in cstats if c.condition == condition}
        best = min(c.mean(metric) for c in cells.values())
        row = [condition, "; ".join((conditions or {}).get(condition, [])) or "(none)"]
        for g in groups:
            c = cells.get(g)
            if c is None:
                row.append("")
                continue
            text = f"{c.mean(metric):.3f} ({c.std(metric):.3f})"
            row.append(f"**{text}**" if len(cells) > 1 and c.mean(metric) == best else text)
        for g in compared:
            c = cells.get(g)
            if c is None or c.vs_baseline_pct is None:
                row.append("")
                continue
            worse = f" ({c.divergences}/{c.paired} worse)" if c.divergences is not None and c.paired else ""
            row.append(_pct(c.vs_baseline_pct) + worse)
        rows.append(row)
    return DirectionTable(SPLIT_TABLE_TITLES.get(metric, CONDITION_TABLE_TITLE), header, rows)


def condition_rows(
    cstats: Sequence[ConditionStats], conditions: Mapping[str, Sequence[str]] | None = None
) -> list[dict[str, Any]]:
    """``report.json``'s ``conditions``: per condition (the file's order), its overrides and directions and
    per group each metric's mean, sample std and n, the max error against the baseline's (%) and the
    divergences (flights worse than the baseline's same-seed flight; None for the baseline itself)."""
    out: list[dict[str, Any]] = []
    for condition in dict.fromkeys(c.condition for c in cstats):
        members = [c for c in cstats if c.condition == condition]
        groups = []
        for c in members:
            entry: dict[str, Any] = {"group": c.group, "controller": c.controller, "flights": c.flights}
            for m in METRICS:
                entry[m] = {"mean": round(c.mean(m), 6), "std": round(c.std(m), 6), "n": c.flights}
            pct = c.vs_baseline_pct
            entry["max_error_vs_baseline_pct"] = None if pct is None else round(pct, 3)
            entry["divergences"] = c.divergences
            entry["paired"] = c.paired
            groups.append(entry)
        out.append(
            {
                "condition": condition,
                "overrides": list((conditions or {}).get(condition, [])),
                "directions": list(dict.fromkeys(d for c in members for d in c.directions)),
                "groups": groups,
            }
        )
    return out


def _markdown_table(table: DirectionTable) -> list[str]:
    header = table.header
    parts = [f"\n## {table.heading}\n\n| " + " | ".join(header) + " |\n|" + " --- |" * len(header)]
    parts.extend("\n| " + " | ".join(r) + " |" for r in table.rows)
    parts.append("\n")
    return parts


def table_markdown(
    stats: Sequence[GroupStats],
    title: str = "",
    cstats: Sequence[ConditionStats] = (),
    conditions: Mapping[str, Sequence[str]] | None = None,
    on_truth: int = 0,
) -> str:
    """``table.md``: the conditions' summary first (when there are conditions), then Table I per
    condition and direction. ``on_truth``: how many flights' positions are the simulator's truth kept
    beside the log (PX4 SITL on FlowDrone's simulator) rather than what the controller saw."""
    parts = [f"# {title}\n\n" if title else ""]
    if on_truth:
        parts.append(
            f"{on_truth} flights are judged on the simulator's true positions (kept beside each log, as a "
            "motion-capture system would give them), not on the autopilot's estimate the controller saw; "
            "each flight's sidecar has both.\n\n"
        )
    for summary, note in summary_tables(cstats, conditions):
        parts.append(note + "\n")
        parts.extend(_markdown_table(summary))
        parts.append("\n")
    parts.append(TABLE_NOTE + "\n")
    for table in tables_by_direction(stats):
        parts.extend(_markdown_table(table))
    return "".join(parts)


def write_table_csv(stats: Sequence[GroupStats], path: Path) -> None:
    rows = stats_rows(stats)
    with path.open("w", encoding="utf-8", newline="") as fh:
        if not rows:
            return
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
