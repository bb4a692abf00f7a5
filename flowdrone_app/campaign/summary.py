"""What a campaign's report says, as values (:class:`Report`): its flights, the statistics per group (and
per condition), what was skipped and which flights failed, computed from the campaign folder by
:func:`compute`.

Imports ``results`` (the reading), ``statistics`` and ``tables`` (the rows of ``report.json``); writes
nothing: ``report`` writes the folder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flowdrone_app.campaign import logs
from flowdrone_app.campaign.results import FlightData, Problem, load_flights, read_campaign_json
from flowdrone_app.campaign.statistics import ConditionStats, GroupStats, condition_stats, group_stats
from flowdrone_app.campaign.tables import condition_rows, stats_rows
from flowdrone_app.config.loader import ConfigError


@dataclass
class Report:
    out_dir: Path
    report_dir: Path
    flights: list[FlightData]
    stats: list[GroupStats]
    problems: list[Problem]
    failed: list[dict[str, Any]]
    campaign: dict[str, Any] | None
    files: dict[str, str] = field(default_factory=dict)  # file name -> path, once written
    condition_stats: list[ConditionStats] = field(default_factory=list)  # [] without conditions

    @property
    def name(self) -> str:
        """The campaign's name (its spec's, else the folder's)."""
        return str(((self.campaign or {}).get("spec") or {}).get("name", self.out_dir.name))

    @property
    def conditions(self) -> dict[str, list[str]]:
        """The campaign's conditions and their overrides, from campaign.json ({} when it has none)."""
        return dict(((self.campaign or {}).get("spec") or {}).get("conditions") or {})

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "dir": str(self.out_dir),
            "files": self.files,
            "flights": len(self.flights),
            "table": stats_rows(self.stats),
        }
        if self.condition_stats:
            out["conditions"] = condition_rows(self.condition_stats, self.conditions)
        out["skipped"] = [{"name": p.name, "why": p.why} for p in self.problems]
        out["failed"] = self.failed
        return out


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
        out_dir=out,
        report_dir=out / logs.REPORT_DIR,
        flights=flights,
        stats=group_stats(flights, campaign),
        problems=problems,
        failed=failed,
        campaign=campaign,
        condition_stats=condition_stats(flights, campaign),
    )
