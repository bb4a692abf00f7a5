"""Wall time of one 30 s simulated hover-gust mission through the whole async application.

    .venv/bin/python benchmarks/bench_mission.py [--repeats N]

Reports the in-process flight time (``flowdrone_app.app.fly``: backend set-up, the 1200-tick loop,
log writing) for N flights, and the cost of one whole ``flowdrone fly --json`` process (Python start,
imports included), and the per-tick loop cost the flights measured. The three configurations (no sensing
pipeline; the default MAST pipeline; the same with the simulator's C kernel off, as an install without a
compiler flies it) are interleaved flight by flight, so that all see the same machine.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import load_config
from sim import sim_kernel


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    cfg = load_config()
    configs = (
        ("no sensing pipeline (--daq none)", "none", True),
        ("default: MAST pipeline", None, True),
        ("default, simulator's C kernel off (sim_kernel.disabled)", None, False),
    )
    with tempfile.TemporaryDirectory() as tmp:
        asyncio.run(fly(FlightRequest(seed=99, log_dir=Path(tmp)), cfg))  # warm: imports, first calls
        walls: dict[str, list[float]] = {c[0]: [] for c in configs}
        p99s: dict[str, list[float]] = {c[0]: [] for c in configs}
        for seed in range(args.repeats):
            for label, daq, kernel in configs:
                with nullcontext() if kernel else sim_kernel.disabled():
                    res = asyncio.run(fly(FlightRequest(seed=seed, log_dir=Path(tmp), daq=daq), cfg))
                walls[label].append(res.wall_time_s)
                p99s[label].append(res.loop["compute_us_p99"])
        for label, _, _ in configs:
            w = np.array(walls[label])
            print(
                f"{label}: in-process mission wall time over {len(w)} flights: median {np.median(w):.3f} s "
                f"(min {w.min():.3f}, max {w.max():.3f}) -> {30.0 / np.median(w):.0f}x real time; "
                f"per-tick loop cost p99 (median over flights) {np.median(p99s[label]):.0f} us"
            )
        t0 = time.perf_counter()
        out = subprocess.run(
            [sys.executable, "-m", "flowdrone_app.cli", "fly", "--json", "--log-dir", tmp],
            capture_output=True,
            text=True,
            check=True,
        )
        proc_s = time.perf_counter() - t0
        assert json.loads(out.stdout)["sim_time_s"] == 30.0
    print(f"whole default 'flowdrone fly --json' process (interpreter start, imports): {proc_s:.3f} s")


if __name__ == "__main__":
    main()
