"""Calibrate the drag area: the baseline's maximum X error in the 5 m/s gust against the paper's.

    .venv/bin/python benchmarks/calibrate_drag.py [--areas 0.06 0.08 0.10] [--cd 1.0] [--seeds 10]
        [--profile px4|paper]

Flies the hover-gust mission with the PX4 baseline for each frontal area (at one C_d) and prints the
Table I metrics (mean and std over the seeds), under the controller profile given (``px4``: PX4 v1.15's
semantics; ``paper``: the authors' port's). The controller's gains are never tuned here. The baseline
does not use the wind estimate, so the flights skip the MAST pipeline (same trajectories, faster).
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
    ap.add_argument("--areas", type=float, nargs="+", default=[0.06, 0.08, 0.10])
    ap.add_argument("--cd", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--profile", choices=("px4", "paper"), default="px4")
    args = ap.parse_args()
    print("| frontal_area_m2 | C_d*A (m^2) | max error (m) | MSE (m^2) | range (m) |")
    print("| --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for area in args.areas:
            cfg = load_config(
                overrides=[
                    f"vehicle.aero.frontal_area_m2={area}",
                    f"vehicle.aero.drag_coeff={args.cd}",
                    f"controller.profile={args.profile}",
                ]
            )
            ms = [
                asyncio.run(fly(FlightRequest(seed=s, log_dir=Path(tmp), daq="none"), cfg)).metrics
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
