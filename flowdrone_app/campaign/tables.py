"""Table I of a campaign as text: one table per gust direction (:func:`tables_by_direction`, which the
markdown, the HTML page and the terminal share), ``table.md``, and the flat rows of ``table.csv`` and
``report.json`` (:func:`stats_row`).

Imports the group statistics of ``statistics`` (and the metric names of ``results``); no figures.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from flowdrone_app.campaign.results import METRICS
from flowdrone_app.campaign.statistics import PAPER_TABLE_I, GroupStats

METRIC_LABELS = {"max_error_m": "max error (m)", "mse_m2": "MSE (m²)", "range_m": "range (m)"}
TABLE_NOTE = (
    "Mean (sample std) over each group's flights of the paper's metrics along the gust axis, recomputed "
    "from the positions in each flight log; bold: the best simulated value of the row. 'paper, hardware': "
    "the paper's Table I (10 hardware flights per controller)."
)


class DirectionTable(NamedTuple):
    """One gust direction's Table I: a heading, the column headers and the rows of cells (the best
    simulated value of a row in ``**bold**``)."""

    heading: str
    header: list[str]
    rows: list[list[str]]


def stats_row(s: GroupStats) -> dict[str, Any]:
    """One group's numbers as a flat row (``table.csv``, ``report.json``); the paper's cells blank for a
    group it has no numbers for."""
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
        row[f"paper_{m}_mean"] = paper[m].mean if paper else ""
        row[f"paper_{m}_std"] = paper[m].std if paper else ""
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
                row.append(f"{s.paper[m].mean:.3f} ({s.paper[m].std:.3f})")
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
    """One table per gust direction, in the order of ``stats``."""
    out = []
    for label in dict.fromkeys(s.direction_label for s in stats):
        members = [s for s in stats if s.direction_label == label]
        header, rows = _table_cells(members)
        out.append(DirectionTable(_direction_title(label, stats), header, rows))
    return out


def table_markdown(stats: Sequence[GroupStats], title: str = "") -> str:
    parts = [f"# {title}\n\n" if title else "", TABLE_NOTE + "\n"]
    for table in tables_by_direction(stats):
        header = table.header
        parts.append(f"\n## {table.heading}\n\n| " + " | ".join(header) + " |\n|" + " --- |" * len(header))
        parts.extend("\n| " + " | ".join(r) + " |" for r in table.rows)
        parts.append("\n")
    return "".join(parts)


def write_table_csv(stats: Sequence[GroupStats], path: Path) -> None:
    rows = [stats_row(s) for s in stats]
    with path.open("w", encoding="utf-8", newline="") as fh:
        if not rows:
            return
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
