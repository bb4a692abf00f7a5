"""Calibrate the drag area: the baseline's maximum X error in the 5 m/s gust against the paper's.

    .venv/bin/python benchmarks/calibrate_drag.py [--areas 0.06 0.12 0.18 0.24 0.30] [--seeds 10]

Flies the hover-gust mission with the PX4 baseline for each frontal area (C_d fixed at 0.8) and
prints the Table I metrics (mean and std over the seeds). The controller is never tuned here.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
from pathlib import Path

import numpy as np

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import load_config

PAPER_BASELINE = {"max_error_m": (0.780, 0.142), "mse_m2": (0.057, 0.016), "range_m": (0.962, 0.222)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--areas", type=float, nargs="+", default=[0.06, 0.12, 0.18, 0.24, 0.30])
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    print("| frontal_area_m2 | C_d*A (m^2) | max error (m) | MSE (m^2) | range (m) |")
    print("| --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for area in args.areas:
            cfg = load_config(overrides=[f"vehicle.aero.frontal_area_m2={area}"])
            ms = [
                asyncio.run(fly(FlightRequest(seed=s, log_dir=Path(tmp)), cfg)).metrics
                for s in range(args.seeds)
            ]
            cells = []
            for key in ("max_error_m", "mse_m2", "range_m"):
                v = np.array([getattr(m, key) for m in ms])
                cells.append(f"{v.mean():.3f} ({v.std():.3f})")
            print(f"| {area:.2f} | {area * cfg.vehicle.aero.drag_coeff:.3f} | " + " | ".join(cells) + " |")
    paper = " | ".join(f"{m:.3f} ({s:.3f})" for m, s in PAPER_BASELINE.values())
    print(f"| paper, hardware | | {paper} |")


if __name__ == "__main__":
    main()
