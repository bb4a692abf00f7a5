"""The report of a campaign, rebuilt from its flight logs alone: ``build_report(DIR)`` writes
``DIR/report/`` by composing the modules that each hold one part of it:

- ``results``: every ``DIR/flights/<id>/`` log read back, its metrics recomputed from the CSV
  positions; a corrupt, partial or aborted log named and skipped, never stopping the report;
- ``statistics``: mean and sample std per group (and condition and gust direction), per condition
  with the divergences from the baseline, the gust-aligned mean, the representative flight;
  ``summary``: all of it as one :class:`~flowdrone_app.campaign.summary.Report`;
- ``tables``: ``table.md`` and ``table.csv``, the paper's hardware Table I beside the three paper
  controllers, and the conditions' summary (condition x controller);
- ``plots``: ``xy_trajectories[_cCOND][_dNNN].png``, ``mean_gust_axis.png``, ``wind_estimate.png``;
- ``html_page``: ``report.html``, one self-contained page (figures embedded);
- ``reliability``: ``reliability.md`` and ``.csv`` of a fault campaign;

and ``report.json`` here: the same numbers, and every log that was skipped and why.
"""

from __future__ import annotations

import json
from pathlib import Path

from flowdrone_app.campaign.html_page import write_html
from flowdrone_app.campaign.plots import write_figures
from flowdrone_app.campaign.reliability import write_reliability
from flowdrone_app.campaign.statistics import condition_order, group_order
from flowdrone_app.campaign.summary import Report, compute
from flowdrone_app.campaign.tables import table_markdown, write_table_csv


def build_report(out_dir: str | Path) -> Report:
    """Rebuild table, figures and HTML page of the campaign in ``out_dir`` from its logs."""
    report = compute(out_dir)
    rd = report.report_dir
    rd.mkdir(parents=True, exist_ok=True)
    md = table_markdown(
        report.stats,
        f"Campaign {report.name}",
        report.condition_stats,
        report.conditions,
        on_truth=sum(f.positions == "truth" for f in report.flights),
    )
    if report.problems:
        md += "\nSkipped or noted:\n\n" + "".join(f"- `{p.name}`: {p.why}\n" for p in report.problems)
    (rd / "table.md").write_text(md, encoding="utf-8")
    write_table_csv(report.stats, rd / "table.csv")
    figures = write_figures(
        report.flights,
        group_order(report.flights, report.campaign),
        rd,
        condition_order(report.flights, report.campaign),
    )
    write_html(report, figures, rd / "report.html")
    reliability = write_reliability(report.out_dir, rd)
    names = ["table.md", "table.csv", *figures, *reliability, "report.html", "report.json"]
    report.files = {n: str(rd / n) for n in names}
    (rd / "report.json").write_text(json.dumps(report.as_dict(), indent=2) + "\n", encoding="utf-8")
    return report
