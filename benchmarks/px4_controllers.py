"""Each controller flies the 30 s hover mission through PX4 SITL (still air, SIH), and what it did is read
twice: from FlowDrone's flight log (the estimate the controller saw: EKF2's) and from PX4's own ULog
(SIH's ground truth: where the vehicle was). For docs/PX4_SITL.md.

    python benchmarks/px4_controllers.py --seeds 0 1 --speed-factor 4 --out runs/px4_controllers

Needs a PX4 SITL build (as ``flowdrone fly --backend px4-sitl``) and ``pyulog`` (``pip install pyulog``)
for the truth. The truth's error is taken in the mission's frame: SIH's ground-truth position minus where
it was at arming, minus the hover point, over the offboard phase (PX4's nav_state OFFBOARD).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from flowdrone_app.core.controllers import CONTROLLERS  # every controller a flight can fly, one list

ROOT = Path(__file__).resolve().parents[1]
NAV_STATE_OFFBOARD = 14


def truth_metrics(
    ulog_path: Path, hover_enu_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> dict[str, Any]:
    """Max / RMS error of SIH's ground truth, and of EKF2's estimate against it, over offboard."""
    from pyulog import ULog

    u = ULog(
        str(ulog_path), ["vehicle_local_position", "vehicle_local_position_groundtruth", "vehicle_status"]
    )
    est = u.get_dataset("vehicle_local_position").data
    gt = u.get_dataset("vehicle_local_position_groundtruth").data
    st = u.get_dataset("vehicle_status").data
    t_arm = next((m.timestamp for m in u.logged_messages if "Armed" in m.message), None)
    off_t = st["timestamp"][st["nav_state"] == NAV_STATE_OFFBOARD]
    if t_arm is None or off_t.size == 0:
        return {"truth": None}
    tg = gt["timestamp"]
    j = int(np.searchsorted(tg, t_arm))
    ned0 = np.array([gt["x"][j], gt["y"][j], gt["z"][j]])
    m = (tg >= off_t[0]) & (tg <= off_t[-1])
    ned = np.stack([gt["x"][m], gt["y"][m], gt["z"][m]], axis=1) - ned0
    enu = np.stack([ned[:, 1], ned[:, 0], -ned[:, 2]], axis=1) - np.array(hover_enu_m)
    te = est["timestamp"]
    est_ned = np.stack([np.interp(tg[m], te, est[c]) for c in ("x", "y", "z")], axis=1)
    est_err = est_ned - np.stack([gt["x"][m], gt["y"][m], gt["z"][m]], axis=1)
    est_err -= est_err[
        0
    ]  # the offset at offboard start is what anchoring removed; what moves after is the error
    dist = np.linalg.norm(enu, axis=1)
    return {
        "truth_max_error_m": float(dist.max()),
        "truth_rms_error_m": float(np.sqrt(np.mean(dist**2))),
        "truth_max_x_error_m": float(np.abs(enu[:, 0]).max()),
        "estimate_drift_max_m": float(np.linalg.norm(est_err, axis=1).max()),
    }


def fly(controller: str, seed: int, speed: float, out: Path) -> dict[str, Any]:
    cmd = [
        sys.executable, "-m", "flowdrone_app.cli", "fly", "--backend", "px4-sitl", "--px4-physics", "sih",
        "--px4-speed-factor",
        f"{speed:g}", "--controller", controller, "--seed", str(seed), "--json", "--no-dashboard",
        "--log-dir", str(out),
    ]  # fmt: skip
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    res = json.loads(lines[-1]) if lines else {"success": False, "outcome": proc.stderr[-500:]}
    row: dict[str, Any] = {
        "controller": controller,
        "seed": seed,
        "exit": proc.returncode,
        "wall_s": round(wall, 1),
        "outcome": res.get("outcome"),
        "estimate_max_error_m": (res.get("metrics") or {}).get("max_error_m"),
        "fallback_ticks": (res.get("loop") or {}).get("fallback_ticks"),
        "envelope_left": (res.get("envelope") or {}).get("left"),
    }
    log_path = Path(res.get("log_path") or "")
    ulogs = sorted(log_path.with_suffix(".px4").glob("*.ulg")) if res.get("log_path") else []
    if ulogs:
        try:
            row.update(truth_metrics(ulogs[-1]))
        except ImportError:
            row["truth"] = "pyulog not installed"
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--speed-factor", type=float, default=4.0)
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    ap.add_argument("--out", type=Path, default=Path("runs/px4_controllers"))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
        for c in args.controllers:
            row = fly(c, seed, args.speed_factor, args.out)
            rows.append(row)
            print(json.dumps(row), flush=True)
    (args.out / "rows.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
