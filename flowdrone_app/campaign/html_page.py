"""``report.html``: one self-contained page of a campaign report: the conditions' summary (when the
campaign has conditions), Table I, the figures (embedded as PNG data), the settings, what was skipped or
failed, and every flight with a link to its log.

Imports the report's values (``summary``, ``results``) and the tables of ``tables``; reads only the
figures it embeds.
"""

from __future__ import annotations

import base64
import html
import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from flowdrone_app.campaign.results import FlightData
from flowdrone_app.campaign.summary import Report
from flowdrone_app.campaign.tables import TABLE_NOTE, summary_tables, tables_by_direction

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


def _flight_rows(flights: Sequence[FlightData], with_condition: bool = False) -> list[list[str]]:
    return [
        [
            f.id,
            f.group,
            *([f.condition] if with_condition else []),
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
    """The page of ``report`` with ``figures`` (by file name, in page order) embedded, written to ``path``."""
    name = html.escape(report.name)
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{name}</title>",
        f"<style>{_CSS}</style></head><body><h1>Campaign {name}</h1>",
        "<p class='small'>Rebuilt from the flight logs in "
        f"<code>{html.escape(str(report.out_dir))}</code>.</p>",
    ]
    for summary, note in summary_tables(report.condition_stats, report.conditions):
        parts.append(f"<h2>{html.escape(summary.heading)}</h2>")
        parts.append(f"<p class='small'>{html.escape(note)}</p>")
        parts.append(_html_table(summary.header, summary.rows))
    parts += ["<h2>Table I</h2>", f"<p class='small'>{html.escape(TABLE_NOTE)}</p>"]
    for table in tables_by_direction(report.stats):
        parts.append(f"<h3>{html.escape(table.heading)}</h3>{_html_table(table.header, table.rows)}")
    parts.append("<h2>Figures</h2>")
    parts.extend(_img(p) for p in figures.values())
    parts.append("<h2>Settings</h2>" + _html_table(["setting", "value"], _settings_rows(report)))
    if report.problems or report.failed:
        probs = [(p.name, p.why) for p in report.problems]
        probs += [(f"flights/{f.get('id')}", f"failed: {f.get('error')}") for f in report.failed]
        parts.append("<h2>Skipped or failed</h2>" + _html_table(["log", "why"], probs))
    with_condition = any(f.condition for f in report.flights)
    header = [
        "flight",
        "group",
        *(["condition"] if with_condition else []),
        "seed",
        "direction (deg)",
        "max error (m)",
        "MSE (m²)",
        "range (m)",
        "swept",
        "log",
    ]
    parts.append("<h2>Flights</h2>" + _html_table(header, _flight_rows(report.flights, with_condition)))
    parts.append("</body></html>\n")
    path.write_text("".join(parts), encoding="utf-8")
    return path
