"""The hover-gust cells through PX4 SITL beside the same cells in the lockstep simulator, for docs/RESULTS.md.

    flowdrone campaign missions/campaigns/px4_sitl.toml --out runs/px4_sitl && flowdrone report runs/px4_sitl
    flowdrone campaign missions/campaigns/px4_sitl_lockstep.toml --out runs/px4_sitl_lockstep
    flowdrone report runs/px4_sitl_lockstep
    python benchmarks/px4_sitl_vs_lockstep.py runs/px4_sitl runs/px4_sitl_lockstep

Prints one markdown table: per condition and controller the mean (std) max error along the gust axis
through PX4 (judged on the simulator's truth), what the controller saw there (EKF2's estimate, from each
flight's sidecar), and the lockstep simulator's; then the estimate's error against the truth (RMS per
axis, mean over the flights) and the flights that failed or left the envelope.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

ORDER = ("px4-hold", "baseline", "wind-feedforward", "disturbance-observer", "wind-unaware", "wind-aware")


def _report(run: Path) -> dict[tuple[str, str], dict[str, Any]]:
    rep = json.loads((run / "report" / "report.json").read_text())
    return {(c["condition"], g["group"]): g for c in rep["conditions"] for g in c["groups"]}


def _sidecars(run: Path) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """(condition, group) -> each finished flight's sidecar result."""
    out: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for flight in sorted((run / "flights").iterdir()):
        spec = json.loads((flight / "flight.json").read_text())
        for side in flight.glob("*.json"):
            if side.name == "flight.json":
                continue
            result = (json.loads(side.read_text()) or {}).get("result")
            if result and "metrics" in result:  # an aborted flight's sidecar has none (report.json lists it)
                out[(spec.get("condition", ""), spec["group"])].append(result)
    return out


def _cell(values: list[float]) -> str:
    if not values:
        return "-"
    a = np.asarray(values, dtype=float)
    return f"{a.mean():.3f} ({a.std(ddof=1) if len(a) > 1 else 0.0:.3f})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("px4_run", type=Path)
    ap.add_argument("lockstep_run", type=Path)
    args = ap.parse_args(argv)
    px4, lock, sides = _report(args.px4_run), _report(args.lockstep_run), _sidecars(args.px4_run)
    conditions = list(dict.fromkeys(c for c, _ in px4))
    print(
        "| condition | controller | through PX4: truth | through PX4: estimate (seen) | lockstep | "
        "EKF2 - truth RMS E / N / U (m) | not ok |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for cond in conditions:
        for group in ORDER:
            if (cond, group) not in px4:
                continue
            g = px4[(cond, group)]
            results = sides.get((cond, group), [])
            seen = [r["metrics"]["max_error_m"] for r in results]
            rms = [r["truth"]["estimate_error_rms_enu_m"] for r in results if r.get("truth")]
            rms_cell = " / ".join(f"{v:.3f}" for v in np.mean(rms, axis=0)) if rms else "-"
            bad = sum(not r.get("success", False) for r in results)
            m = g["max_error_m"]
            lk = lock.get((cond, group))
            lk_cell = (
                f"{lk['max_error_m']['mean']:.3f} ({lk['max_error_m']['std']:.3f})" if lk else "(PX4 only)"
            )
            print(
                f"| {cond} | {group} | {m['mean']:.3f} ({m['std']:.3f}) | {_cell(seen)} | {lk_cell} | "
                f"{rms_cell} | {bad} of {g['flights']} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
