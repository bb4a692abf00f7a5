"""Per-tick cost of the PX4 position+attitude controller alone (the baseline's companion-side work).

    .venv/bin/python benchmarks/bench_controller.py [--ticks N]

States are taken from a real simulated gust flight so the controller sees realistic inputs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from flowdrone_app.config.builders import build_px4
from flowdrone_app.config import load_config
from flowdrone_app.core.types import PositionSetpoint, VehicleState
from flowdrone_app.runtime.flight_log import read_log


def _states(n: int) -> list[VehicleState]:
    import asyncio
    import tempfile
    from pathlib import Path

    from flowdrone_app.app import FlightRequest, fly
    from flowdrone_app.core.frames import quat_from_euler

    with tempfile.TemporaryDirectory() as tmp:
        res = asyncio.run(fly(FlightRequest(log_dir=Path(tmp)), load_config()))
        c = read_log(res.log_path)
    out = []
    for i in range(len(c["t_s"])):
        out.append(
            VehicleState(
                t_s=c["t_s"][i],
                pos_enu_m=np.array([c[f"pos_enu_{a}_m"][i] for a in "xyz"]),
                vel_enu_m_s=np.array([c[f"vel_enu_{a}_m_s"][i] for a in "xyz"]),
                quat_enu_flu=quat_from_euler(c["roll_rad"][i], c["pitch_rad"][i], c["yaw_rad"][i]),
                rate_flu_rad_s=np.array([c[f"rate_flu_{a}_rad_s"][i] for a in "xyz"]),
            )
        )
    return (out * (n // len(out) + 1))[:n]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ticks", type=int, default=20000)
    args = ap.parse_args()
    cfg = load_config()
    ctl = build_px4(cfg)
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    states = _states(args.ticks)
    for s in states[:500]:  # warm up
        ctl.step(s, sp, 0.025)
    times = np.empty(len(states))
    for i, s in enumerate(states):
        t0 = time.perf_counter()
        ctl.step(s, sp, 0.025)
        times[i] = time.perf_counter() - t0
    us = times * 1e6
    print(
        f"PX4 controller step over {len(us)} ticks: p50 {np.percentile(us, 50):.1f} us, "
        f"p99 {np.percentile(us, 99):.1f} us, max {us.max():.1f} us"
    )


if __name__ == "__main__":
    main()
