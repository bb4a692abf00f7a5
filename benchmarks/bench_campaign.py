"""Time a whole campaign (default: the paper's 30 flights) and where its wall time goes.

    .venv/bin/python benchmarks/bench_campaign.py [--campaign missions/campaigns/paper.toml] [--jobs N]
        [--executor local|ray] [--out DIR] [--report]

Flies into a fresh folder (a temporary one unless ``--out``), through the same ``flowdrone campaign``
path, then reads the per-flight wall times back from ``campaign.json`` and prints: the campaign's wall
time, the flights' own time, the workers' utilization (flight time / (workers x wall)), the overhead
left (start-up, scheduling, bookkeeping), and the load average before and after (other users of the
CPUs make every number slower). ``--report`` times ``flowdrone report`` too.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

from flowdrone_app.campaign.runner import run_campaign

REPO = Path(__file__).resolve().parents[1]


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def bench(campaign: Path, out: Path, jobs: int | None, executor: str, report: bool) -> dict:
    load_before = _load()
    t0 = time.perf_counter()
    run = run_campaign(campaign, out, jobs=jobs, executor=executor, show_progress=False)
    wall = time.perf_counter() - t0
    status = json.loads((out / "campaign.json").read_text())
    flight_s = [f["wall_time_s"] for f in status["flights"] if f.get("wall_time_s")]
    busy = sum(flight_s)
    result = {
        "campaign": str(campaign),
        "executor": run.executor,
        "workers": run.workers,
        "flights": len(run.flights),
        "done": len(run.done),
        "failed": len(run.failed),
        "wall_s": round(wall, 2),
        "flight_s_sum": round(busy, 2),
        "flight_s_median": round(statistics.median(flight_s), 3) if flight_s else None,
        "flight_s_max": round(max(flight_s), 3) if flight_s else None,
        "utilization": round(busy / (run.workers * wall), 3) if wall > 0 else None,
        "overhead_s": round(wall - busy / run.workers, 2),
        "cpus": os.cpu_count(),
        "load_before": load_before,
        "load_after": _load(),
    }
    if report:
        from flowdrone_app.campaign.report import build_report

        t1 = time.perf_counter()
        build_report(out)
        result["report_s"] = round(time.perf_counter() - t1, 2)
    return result


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--campaign", type=Path, default=REPO / "missions" / "campaigns" / "paper.toml")
    ap.add_argument("--jobs", type=int, default=None)
    ap.add_argument("--executor", choices=("local", "ray"), default="local")
    ap.add_argument("--out", type=Path, default=None, help="fresh campaign folder (default: a temporary one)")
    ap.add_argument("--report", action="store_true", help="time flowdrone report as well")
    args = ap.parse_args()
    if args.out is not None:
        if args.out.exists():
            raise SystemExit(f"{args.out} exists: the benchmark needs a fresh folder")
        print(json.dumps(bench(args.campaign, args.out, args.jobs, args.executor, args.report)))
        return
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as tmp:
        print(json.dumps(bench(args.campaign, Path(tmp) / "run", args.jobs, args.executor, args.report)))


if __name__ == "__main__":
    main()
