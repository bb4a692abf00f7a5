"""Fingerprints of simulated flights, to show a refactoring left behaviour bit-identical.

    .venv/bin/python benchmarks/flight_fingerprint.py [--out FILE] [--compare FILE] [--no-sim-kernel]

Flies each controller on three seeds (gusts from 0, 90 and 225 deg, the default MAST pipeline and
sensor-estimated wind, and one flight with the simulator's true wind) and prints, per flight, the
SHA-256 of its flight log's values (every column but ``loop_compute_us``, the wall-clock cost of the
tick), of the log's CSV text without that column (its formatting), and of its DAQ recording's samples.
``--compare`` exits 1 naming every flight whose fingerprint differs from a file an earlier run wrote
with ``--out`` (on the digests both have: a file from before the CSV digest compares the rest).
``--no-sim-kernel`` flies the simulator's Python / numpy paths instead of its C kernel
(``sim.sim_kernel``), to compare the two.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import sys
import tempfile
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import load_config
from flowdrone_app.runtime.flight_log import read_log
from sim import sim_kernel

CONTROLLERS = ("baseline", "wind-unaware", "wind-aware", "wind-feedforward")
CASES = ((0, 0.0), (1, 90.0), (2, 225.0))  # (seed, gust direction in degrees)


def _digest(arrays: list[np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def fingerprint(controller: str, seed: int, direction_deg: float, wind_source: str, tmp: Path) -> dict:
    cfg = load_config(overrides=[f"mission.direction_deg={direction_deg}"])
    res = asyncio.run(
        fly(
            FlightRequest(controller=controller, seed=seed, log_dir=tmp, wind_source=wind_source),
            cfg,
        )
    )
    log = read_log(Path(res.log_path))
    cols = [np.asarray(v) for k, v in log.items() if k != "loop_compute_us"]
    out = {"log": _digest(cols), "max_err_m": round(float(res.metrics.max_error_m), 6)}
    # the CSV text itself, the wall-clock column cut off: the log's formatting must not change either
    lines = Path(res.log_path).read_text(encoding="utf-8").splitlines()
    cut = lines[0].split(",").index("loop_compute_us")
    text = "\n".join(",".join(v for j, v in enumerate(line.split(",")) if j != cut) for line in lines)
    out["csv"] = hashlib.sha256(text.encode()).hexdigest()[:16]
    daq = Path(res.log_path).with_suffix(".daq.npy")
    if daq.is_file():
        out["daq"] = _digest([np.load(daq)])
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--no-sim-kernel", action="store_true", help="the simulator's Python / numpy paths")
    args = ap.parse_args()
    prints: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp, sim_kernel.disabled() if args.no_sim_kernel else nullcontext():
        for controller in CONTROLLERS:
            for seed, direction in CASES:
                key = f"{controller}/seed{seed}/{direction:g}deg/sensor"
                prints[key] = fingerprint(controller, seed, direction, "sensor", Path(tmp))
                print(key, prints[key], flush=True)
            key = f"{controller}/seed0/0deg/truth"
            prints[key] = fingerprint(controller, 0, 0.0, "truth", Path(tmp))
            print(key, prints[key], flush=True)
    if args.out:
        args.out.write_text(json.dumps(prints, indent=1) + "\n")
    if args.compare:
        ref = json.loads(args.compare.read_text())

        def same(k: str) -> bool:  # on what both runs recorded (an older file may lack "csv")
            a, b = ref.get(k), prints.get(k)
            return a is not None and b is not None and all(a[f] == b[f] for f in a.keys() & b.keys())

        if any("csv" not in v for v in ref.values()):
            print(f"{args.compare} has no CSV text digests: the values and DAQ samples are compared")
        differ = sorted(k for k in ref.keys() | prints.keys() if not same(k))
        for k in differ:
            print(f"DIFFERS {k}: before {ref.get(k)} after {prints.get(k)}")
        print(f"{len(prints) - len(differ)} of {len(prints)} flights bit-identical to {args.compare}")
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
