"""The ``campaign`` and ``report`` commands, added to ``flowdrone``'s parser by :func:`add_campaign_parsers`.

    flowdrone campaign FILE --out DIR [--jobs N] [--executor local|ray] [--ray-address ADDR] [--json]
    flowdrone report DIR [--json]

Exit status: 0 done; 1 some flights failed (each is named, the others are kept); 2 a bad campaign file
or argument (:class:`ConfigError`, named field and value); 130 interrupted (rerun to resume).
Heavy imports wait until a command runs, so ``flowdrone fly`` does not pay for them.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table


def add_campaign_parsers(subparsers: Any) -> None:
    """Register ``campaign`` and ``report`` on ``subparsers`` (``ArgumentParser.add_subparsers()``)."""
    camp = subparsers.add_parser(
        "campaign", help="fly a campaign of seeded flights in parallel (resumable): the paper's experiment"
    )
    camp.add_argument(
        "file", type=Path, metavar="FILE", help="campaign TOML, e.g. missions/campaigns/paper.toml"
    )
    camp.add_argument(
        "--out", type=Path, required=True, metavar="DIR", help="campaign folder (rerun to resume)"
    )
    camp.add_argument(
        "--jobs", type=int, default=None, metavar="N", help="parallel flights (default: CPU count)"
    )
    camp.add_argument(
        "--executor", choices=("local", "ray"), default="local", help="local processes, or Ray tasks"
    )
    camp.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="join a running Ray cluster (auto, ray://HOST:10001); default: start a local Ray instance",
    )
    camp.add_argument("--json", action="store_true", help="print one JSON object with the outcome")
    camp.set_defaults(func=cmd_campaign)

    rep = subparsers.add_parser(
        "report", help="rebuild a campaign's table, figures and HTML page from its logs"
    )
    rep.add_argument("dir", type=Path, metavar="DIR", help="a campaign folder (flowdrone campaign --out DIR)")
    rep.add_argument("--json", action="store_true", help="print one JSON object with the table and files")
    rep.set_defaults(func=cmd_report)


def _rich_tables(stats: list[Any], report: Any = None) -> list[Table]:
    """Table I per condition and direction; first the conditions' summary of ``report`` when it has
    conditions."""
    from flowdrone_app.campaign.tables import TABLE_NOTE, summary_tables, tables_by_direction

    out = []
    tables = [(t, TABLE_NOTE) for t in tables_by_direction(stats)]
    if report is not None:
        tables = summary_tables(report.condition_stats, report.conditions) + tables
    for (heading, header, rows), note in tables:
        table = Table(title=heading, caption=note)
        for i, h in enumerate(header):
            table.add_column(h.replace(" (", "\n("), justify="left" if i == 0 else "right")
        for r in rows:
            table.add_row(*(f"[bold]{c[2:-2]}[/bold]" if c.startswith("**") else c for c in r))
        out.append(table)
    return out


def cmd_campaign(args: argparse.Namespace) -> int:
    from flowdrone_app.campaign.report import build_report
    from flowdrone_app.campaign.tables import stats_rows
    from flowdrone_app.campaign.runner import run_campaign
    from flowdrone_app.config.loader import ConfigError

    console = Console(stderr=True) if args.json else Console()
    try:
        run = run_campaign(
            args.file,
            args.out,
            jobs=args.jobs,
            executor=args.executor,
            ray_address=args.ray_address,
            console=console,
        )
    except OSError as exc:  # the campaign folder itself cannot be written (a full disk): a storage fault
        where = exc.filename or args.out
        Console(stderr=True).print(
            f"flowdrone: campaign stopped: cannot write {where}: {exc.strerror or exc}; the flights finished "
            f"before are kept in {args.out}: free space and rerun the same command to resume",
            markup=False,
            soft_wrap=True,
        )
        return 1
    out: dict[str, Any] = {
        **run.summary(),
        "dir": str(args.out),
        "campaign_json": str(args.out / "campaign.json"),
        "already_done": run.already_done,
        "flown": run.flown,
        "executor": run.executor,
        "workers": run.workers,
        "wall_time_s": round(run.wall_time_s, 3),
        "failed_flights": [{"id": f.spec.id, "error": f.error} for f in run.failed],
    }
    stats = None
    report = None
    if run.done:
        try:  # the table, the figures and the HTML page, as `flowdrone report DIR` rebuilds them
            report = build_report(args.out)
            stats = report.stats
        except ConfigError as exc:  # e.g. every finished log unreadable: say so, keep the exit status
            console.print(f"[yellow]no table: {exc}[/yellow]")
    if report is not None:
        out["report"] = {name: str(path) for name, path in report.files.items()}
    if args.json:
        out["table"] = stats_rows(stats or [])
        if report is not None and "conditions" in (summary := report.as_dict()):
            out["conditions"] = summary["conditions"]
        print(json.dumps(out))
    else:
        for table in _rich_tables(stats or [], report):
            console.print(table)
        console.print(
            f"{run.campaign.spec.name}: {out['done']}/{out['total']} flights done "
            f"({run.already_done} already, "
            f"{run.flown} flown now with {run.workers} {run.executor} worker(s) in {run.wall_time_s:.1f} s), "
            f"{out['failed']} failed, {out['pending']} pending\ncampaign folder: {args.out}"
        )
        if report is not None:
            console.print(f"table, figures and report: {report.files['report.html']}")
    if run.interrupted:
        Console(stderr=True).print(
            "flowdrone: interrupted; finished flights are kept: rerun the same command to resume"
        )
        return 130
    return 1 if run.failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from flowdrone_app.campaign.report import build_report

    console = Console(stderr=True) if args.json else Console()
    report = build_report(args.dir)
    if args.json:
        print(json.dumps(report.as_dict()))
        return 0
    for table in _rich_tables(report.stats, report):
        console.print(table)
    for p in report.problems:
        console.print(f"[yellow]skipped or noted:[/yellow] {p.name}: {p.why}")
    for f in report.failed:
        console.print(f"[red]failed flight:[/red] {f.get('id')}: {f.get('error')}")
    console.print(f"{len(report.flights)} flights; report: {report.files['report.html']}")
    for name, path in report.files.items():
        if name != "report.html":
            console.print(f"  {path}")
    return 0
