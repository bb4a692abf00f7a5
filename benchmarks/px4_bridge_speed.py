"""How fast a whole hover-gust flight runs through PX4 SITL on FlowDrone's simulator (the bridge), per
speed factor, on this machine. For docs/BENCHMARKS.md.

    python benchmarks/px4_bridge_speed.py --speeds 1 4 6 8 10 --controller wind-aware --out runs/px4_speed

Per speed factor one flight (``flowdrone fly --backend px4-sitl --px4-speed-factor K``): the wall time of
the whole flight (PX4's boot, readiness, takeoff, the 30 s mission, landing), the pace the bridge held
(simulated over wall seconds, from its console), the mission's wall time (its 30 s of PX4 time over the
pace), the app's loop overruns and late ticks, and the outcome (a loop stall at a high factor is the app
missing ticks in PX4's time: its wall-clock hiccups are multiplied by the factor).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def fly(speed: float, controller: str, out: Path) -> dict[str, object]:
    cmd = [
        sys.executable, "-m", "flowdrone_app.cli", "fly", "--backend", "px4-sitl", "--px4-speed-factor",
        f"{speed:g}", "--controller", controller, "--json", "--no-dashboard", "--log-dir", str(out),
    ]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    wall = time.monotonic() - t0
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    res = json.loads(lines[-1]) if lines else {}
    pace = None
    if res.get("log_path"):
        console = (Path(res["log_path"]).with_suffix(".px4") / "bridge_console.log").read_text()
        paces = [float(p) for p in re.findall(r"x([\d.]+) real time", console)]
        pace = paces[-1] if paces else None
    loop = res.get("loop") or {}
    return {
        "speed_factor": speed,
        "exit": proc.returncode,
        "outcome": res.get("outcome", proc.stderr[-300:]),
        "flight_wall_s": round(wall, 1),
        "bridge_pace_x": pace,
        "mission_wall_s": round(30.0 / pace, 1) if pace else None,
        "overruns": loop.get("overruns"),
        "late_us_p99": round(loop["late_us_p99"]) if "late_us_p99" in loop else None,
        "truth_max_error_m": ((res.get("truth") or {}).get("metrics") or {}).get("max_error_m"),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 4.0, 6.0, 8.0, 10.0])
    ap.add_argument("--controller", default="wind-aware")
    ap.add_argument("--out", type=Path, default=Path("runs/px4_speed"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for speed in args.speeds:
        print(json.dumps(fly(speed, args.controller, args.out)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
