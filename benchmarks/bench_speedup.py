"""The default mission against an earlier checkout and against gym-pybullet-drones, interleaved in one run.

    .venv/bin/python benchmarks/bench_speedup.py [--before DIR] [--peer-python PY] [--repeats N]

Each round flies, in this order: this checkout's default 30 s hover-gust mission (baseline controller,
synthetic MAST -> sensor model -> estimator -> recording) three times in this process, the first not
counted; the same mission three times from the checkout in ``--before`` (a ``git worktree`` with its C
kernel built in place: ``python setup.py build_ext --inplace``), in a subprocess with that folder first on
``sys.path``, the first not counted either; and the peer's hover
(``../shared/peers/gym-pybullet-drones/hover_30s.py --once``: ``CtrlAviary`` + ``DSLPIDControl``,
``Physics.PYB_DRAG``, 240 Hz physics, 48 Hz control, 30 s) with the peer's own interpreter. Interleaving
lets all three see the same machine; the medians over the rounds and their ratios per simulated second
are printed. Only the flight itself is timed (``FlightResult.wall_time_s``; the peer's loop), never the
interpreter's start.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import load_config

ROOT = Path(__file__).resolve().parents[1]
PEER = ROOT.parent / "shared" / "peers" / "gym-pybullet-drones" / "hover_30s.py"
_BEFORE = """
import asyncio, json, sys, tempfile
from pathlib import Path
from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import load_config
cfg = load_config()
out = []
with tempfile.TemporaryDirectory() as tmp:
    for seed in range(int(sys.argv[1])):
        out.append(asyncio.run(fly(FlightRequest(seed=seed, log_dir=Path(tmp)), cfg)).wall_time_s)
print(json.dumps(out))
"""


def _before(folder: Path, n: int) -> list[float]:
    code = f"import sys; sys.path.insert(0, {str(folder)!r})\n" + _BEFORE
    out = subprocess.run(
        [sys.executable, "-c", code, str(n)], capture_output=True, text=True, check=True, cwd=folder
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _peer(python: str) -> float:
    out = subprocess.run([python, str(PEER), "--once"], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", type=Path, help="an earlier checkout (git worktree, C kernel built in place)")
    ap.add_argument(
        "--peer-python", help="the peer's virtual environment's python (see shared/peers/README.md)"
    )
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    cfg = load_config()
    now: list[float] = []
    first: list[float] = []  # each round's first flight of this checkout, after the other programs ran
    before: list[float] = []
    peer: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        asyncio.run(fly(FlightRequest(seed=99, log_dir=Path(tmp)), cfg))  # warm: imports, first-call costs
        for r in range(args.repeats):
            # three flights a round, the first not counted, as the earlier checkout's subprocess: each
            # side's counted flights follow one of its own (not the other programs' cache footprint)
            for k, seed in enumerate((1000 + r, 2 * r, 2 * r + 1)):
                wall = asyncio.run(fly(FlightRequest(seed=seed, log_dir=Path(tmp)), cfg)).wall_time_s
                if k:
                    now.append(wall)
                else:
                    first.append(wall)
            if args.before:
                before.extend(_before(args.before, 3)[1:])  # its first flight pays the imports' first calls
            if args.peer_python:
                peer.append(_peer(args.peer_python))
            print(f"round {r + 1}/{args.repeats} done", file=sys.stderr, flush=True)
    med = float(np.median(now))
    print(
        f"this checkout, default mission: median {med:.3f} s over {len(now)} flights "
        f"= {30 / med:.0f}x real time"
    )
    print(f"  (each round's uncounted first flight: median {float(np.median(first)):.3f} s)")
    if before:
        mb = float(np.median(before))
        print(
            f"{args.before}: median {mb:.3f} s over {len(before)} flights = {30 / mb:.0f}x real time; "
            f"this checkout is {mb / med:.2f}x as fast"
        )
    if peer:
        mp = float(np.median(peer))
        print(
            f"gym-pybullet-drones CtrlAviary PYB_DRAG + DSLPIDControl, 30 s hover: median {mp:.3f} s over "
            f"{len(peer)} runs = {30 / mp:.0f}x real time; this checkout is {mp / med:.2f}x as fast"
        )


if __name__ == "__main__":
    main()
