"""Does the learned part earn its place? Issue 23's goals, checked flight by flight on a campaign's logs.

    flowdrone campaign missions/campaigns/learning_pays.toml --out runs/learning_pays
    python benchmarks/learning_pays.py runs/learning_pays [MORE_DIRS...] [--json]

Per condition, the mean whole-flight and gust-phase max errors of every controller (recomputed from the
logs, as ``flowdrone report`` does), then the goals:

1. wind-aware the lowest of all controllers in every condition, on both max errors (means);
2. wind-aware at least 25 % below its prior alone (wind-model-observer) on the gust-phase max error in
   every mismatch condition (the simulated vehicle off its model: sim.* overrides);
3. no wind-aware flight more than 5 mm worse than the prior alone's flight of the same seed (whole-flight
   and gust-phase max error);
4. no wind-unaware flight worse than the baseline's of the same seed (whole-flight max error).

Each miss is named with its numbers; the exit code is 1 when a goal is missed, 2 when the logs cannot be
read.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from flowdrone_app.campaign.results import load_flights, read_campaign_json

PRIOR = "wind-model-observer"
AWARE = "wind-aware"
UNAWARE = "wind-unaware"
BASELINE = "baseline"
MARGIN = 0.25  # goal 2
SLACK_M = 0.005  # goal 3
METRICS = ("max_error_m", "gust_max_error_m")  # the goals'
REPORTED = (*METRICS, "startup_max_error_m")  # and the start-up's, reported apart


def _mismatched(overrides: list[str]) -> bool:
    return any(o.startswith("sim.") and not o.startswith("sim.estimate") for o in overrides)


def _goal_lowest(condition: str, means: dict) -> list[str]:
    out = []
    for m in METRICS:
        best = min(means, key=lambda g: means[g][m])
        if best != AWARE:
            out.append(
                f"1 {condition}: {m} lowest is {best} {means[best][m]:.4f}, wind-aware {means[AWARE][m]:.4f}"
            )
    return out


def _goal_margin(condition: str, means: dict) -> list[str]:
    a, p = means[AWARE]["gust_max_error_m"], means[PRIOR]["gust_max_error_m"]
    if a > (1.0 - MARGIN) * p:
        return [f"2 {condition}: gust-phase {a:.4f} vs prior {p:.4f} ({100 * (a / p - 1):+.0f} %)"]
    return []


def _goal_per_flight(condition: str, aware: dict, prior: dict) -> list[str]:
    out = []
    for key, x in aware.items():
        for m in METRICS if key in prior else ():
            worse = getattr(x, m) - getattr(prior[key], m)
            if worse > SLACK_M:
                out.append(f"3 {condition} seed {key[1]} {m}: {1e3 * worse:+.1f} mm vs prior")
    return out


def _goal_unaware(condition: str, unaware: dict, base: dict) -> list[str]:
    return [
        f"4 {condition} seed {key[1]}: wind-unaware {x.max_error_m:.4f} > baseline "
        f"{base[key].max_error_m:.4f}"
        for key, x in unaware.items()
        if key in base and x.max_error_m > base[key].max_error_m
    ]


def check(out_dirs: list[Path]) -> dict:
    """The goals over the flights of ``out_dirs`` (one campaign, or several whose groups complete it:
    a later folder's group replaces an earlier one's of the same name)."""
    by: dict[tuple[str, str], dict] = defaultdict(dict)  # (condition, group) -> {(direction, seed): metrics}
    conditions: dict[str, list[str]] = {}
    problems, count = [], 0
    for out_dir in out_dirs:
        campaign = read_campaign_json(out_dir).campaign
        loaded = load_flights(out_dir, campaign)
        if not loaded.flights:
            raise ValueError(f"{out_dir}: no readable flights")
        conditions |= ((campaign or {}).get("spec") or {}).get("conditions") or {}
        fresh: dict[tuple[str, str], dict] = defaultdict(dict)
        for f in loaded.flights:
            fresh[(f.condition, f.group)][(f.direction_label, f.seed)] = f.metrics
        by |= fresh
        problems += [f"{p.name}: {p.why}" for p in loaded.problems]
    groups = list(dict.fromkeys(g for _, g in by))
    rows, misses = [], []
    for condition in dict.fromkeys(c for c, _ in by):
        cell = {g: by[(condition, g)] for g in groups if (condition, g) in by}
        means = {
            g: {m: float(np.mean([getattr(x, m) for x in v.values()])) for m in REPORTED}
            for g, v in cell.items()
        }
        count += sum(len(v) for v in cell.values())
        rows.append({"condition": condition, "flights": {g: len(v) for g, v in cell.items()}, "means": means})
        if AWARE not in means:
            continue
        misses += _goal_lowest(condition, means)
        if PRIOR in means:
            if _mismatched(list(conditions.get(condition, []))):
                misses += _goal_margin(condition, means)
            misses += _goal_per_flight(condition, cell[AWARE], cell[PRIOR])
        if UNAWARE in means and BASELINE in means:
            misses += _goal_unaware(condition, cell[UNAWARE], cell[BASELINE])
    return {
        "campaigns": [str(d) for d in out_dirs],
        "flights": count,
        "problems": problems,
        "conditions": rows,
        "misses": misses,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("campaign_dir", type=Path, nargs="+", help="a later folder's groups replace an earlier's")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        out = check(args.campaign_dir)
    except (OSError, ValueError) as exc:
        print(f"learning_pays: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out, indent=2))
        return 1 if out["misses"] else 0
    groups = list(dict.fromkeys(g for r in out["conditions"] for g in r["means"]))
    print(f"{out['flights']} flights; mean max error / gust-phase max error / start-up max error (m)")
    print("condition".ljust(20) + "".join(g[:20].rjust(21) for g in groups))
    for r in out["conditions"]:
        cells = [
            "/".join(f"{r['means'][g][m]:.3f}" for m in REPORTED) if g in r["means"] else "-" for g in groups
        ]
        print(r["condition"].ljust(20) + "".join(c.rjust(21) for c in cells))
    for p in out["problems"]:
        print(f"problem: {p}")
    print(f"\n{len(out['misses'])} misses" + (":" if out["misses"] else ""))
    for m in out["misses"]:
        print(f"  goal {m}")
    return 1 if out["misses"] else 0


if __name__ == "__main__":
    sys.exit(main())
