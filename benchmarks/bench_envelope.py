"""Per-tick cost of the safety layer every flight runs: the flight envelope's check and the command limits.

    .venv/bin/python benchmarks/bench_envelope.py [--calls N] [--repeats R]

Times ``FlightEnvelope.check`` and ``limit_command`` on a hovering, slightly tilted state (the common
case: inside, nothing to report), R repeats of N calls each; prints the minimum and the median per call.
"""

from __future__ import annotations

import argparse
import statistics
import timeit

import numpy as np

from flowdrone_app.config.builders import build_envelope, command_limits
from flowdrone_app.config import load_config
from flowdrone_app.core.safety import limit_command
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = load_config()
    env, limits = build_envelope(cfg), command_limits(cfg)
    q = np.array([0.99, 0.05, 0.05, 0.1])
    state = VehicleState(
        1.0,
        np.array([0.1, 0.2, 1.0]),
        np.array([0.3, 0.1, 0.0]),
        q / np.linalg.norm(q),
        np.array([0.1, 0.2, 0.05]),
    )
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    cmd = RateThrustCommand(np.array([0.1, -0.2, 0.05]), 17.0)
    for label, fn in (
        ("FlightEnvelope.check", lambda: env.check(1.0, state, sp)),
        ("limit_command", lambda: limit_command(cmd, limits)),
    ):
        per_call = [timeit.timeit(fn, number=args.calls) / args.calls * 1e6 for _ in range(args.repeats)]
        print(f"{label}: min {min(per_call):.1f} us, median {statistics.median(per_call):.1f} us per call")


if __name__ == "__main__":
    main()
