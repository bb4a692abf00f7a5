"""EKF2's estimate against the truth, measured in flights through PX4 SITL on FlowDrone's simulator.

Reads the flight folders a campaign with ``backend = "px4-sitl"`` left (each flight's CSV: what the
controller saw, PX4's EKF2 estimate relative to where the vehicle armed; the bridge's ``truth.npz``: where
the vehicle was) and reports, per axis (ENU) over the 30 s mission:

* the estimate's offset: the mean of estimate - truth in one flight (its spread over flights is the bias
  a flight starts with: EKF2's height follows the barometer and GPS, not the ground it armed on);
* its wander: the standard deviation of estimate - truth about that mean, and its correlation time
  (the lag where the error's autocorrelation falls below 1/e);
* the attitude (deg) and body rates (deg/s) the controller saw against the true ones, likewise;
* its delay: the lag of the estimated velocity behind the true one (the lag, 0..150 ms in 5 ms steps,
  that minimises the RMS difference).

These are the sizes ``flowdrone_app.core.estimate_errors`` draws from (``EKF2_BRIDGE``).

    python benchmarks/ekf2_estimate_errors.py /tmp/runs/px4_sitl/flights [--json out.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from flowdrone_app.core.frames import quat_to_euler

MISSION_S = 30.0
LAGS_S = np.arange(0.0, 0.1501, 0.005)


def _load(flight: Path) -> tuple[np.ndarray, np.ndarray, float] | None:
    csvs = [p for p in flight.glob("*.csv") if not p.name.endswith(".daq.csv")]
    truths = list(flight.glob("*.px4/truth.npz"))
    if len(csvs) != 1 or len(truths) != 1:
        return None
    with csvs[0].open() as fh:
        rows = list(csv.DictReader(fh))
    cols = [
        "t_s",
        *(f"pos_enu_{a}_m" for a in "xyz"),
        *(f"vel_enu_{a}_m_s" for a in "xyz"),
        "roll_rad",
        "pitch_rad",
        "yaw_rad",
        *(f"rate_flu_{a}_rad_s" for a in "xyz"),
    ]
    est = np.array([[float(r[c]) for c in cols] for r in rows])
    with np.load(truths[0]) as z:
        truth = z["rows"][:, :14].astype(float)
        key = float(z["wind_key_s"])
    if not np.isfinite(key) or len(est) < 100:
        return None
    return est, truth, key


def _corr_time(e: np.ndarray, dt: float) -> float:
    e = e - e.mean()
    var = float(np.dot(e, e))
    if var <= 0.0:
        return float("nan")
    for lag in range(1, len(e) // 2):
        if float(np.dot(e[:-lag], e[lag:])) / var < 1.0 / np.e:
            return lag * dt
    return len(e) // 2 * dt


def measure(flight: Path) -> dict[str, list[float]] | None:
    loaded = _load(flight)
    if loaded is None:
        return None
    est, truth, key = loaded
    t = est[:, 0]
    keep = (t >= 0.0) & (t <= MISSION_S)
    t, est = t[keep], est[keep]
    at = t + key
    if at[-1] > truth[-1, 0]:
        return None
    true = np.column_stack([np.interp(at, truth[:, 0], truth[:, i]) for i in range(1, 7)])
    quat = np.column_stack([np.interp(at, truth[:, 0], truth[:, i]) for i in range(7, 11)])
    euler = np.array([quat_to_euler(q / np.linalg.norm(q)) for q in quat])
    rates = np.column_stack([np.interp(at, truth[:, 0], truth[:, i]) for i in range(11, 14)])
    att_err = np.degrees(np.angle(np.exp(1j * (est[:, 7:10] - euler))))
    rate_err = np.degrees(est[:, 10:13] - rates)
    err = np.column_stack([est[:, 1:7] - true, att_err, rate_err])
    dt = float(np.median(np.diff(t)))
    out: dict[str, list[float]] = {"offset": [], "sd": [], "tau_s": [], "delay_s": []}
    for i in range(err.shape[1]):
        out["offset"].append(float(err[:, i].mean()))
        out["sd"].append(float(err[:, i].std()))
        out["tau_s"].append(_corr_time(err[:, i], dt))
    for i in range(3):  # the velocity's lag behind the truth
        rms = [
            np.sqrt(np.mean((est[:, 4 + i] - np.interp(at - lag, truth[:, 0], truth[:, 4 + i])) ** 2))
            for lag in LAGS_S
        ]
        out["delay_s"].append(float(LAGS_S[int(np.argmin(rms))]))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("flights", type=Path, help="a campaign's flights folder (backend px4-sitl)")
    ap.add_argument("--json", type=Path, help="write the per-flight and summary figures here")
    args = ap.parse_args(argv)
    if not args.flights.is_dir():
        print(f"error: {args.flights}: not a folder", file=sys.stderr)
        return 2
    per: dict[str, dict[str, list[float]]] = {}
    for flight in sorted(p for p in args.flights.iterdir() if p.is_dir()):
        m = measure(flight)
        if m is not None:
            per[flight.name] = m
    if not per:
        print(f"error: {args.flights}: no flight with a CSV and a bridge truth.npz", file=sys.stderr)
        return 1
    names = ["pos E", "pos N", "pos U", "vel E", "vel N", "vel U", "roll", "pitch", "yaw", "p", "q", "r"]
    arr = {k: np.array([m[k] for m in per.values()]) for k in ("offset", "sd", "tau_s", "delay_s")}
    print(f"{len(per)} flights from {args.flights}")
    print("units: m, m/s, deg, deg/s")
    print(f"{'axis':6} {'offset sd':>10} {'|offset| max':>12} {'wander sd':>10} {'tau s':>6}")
    summary: dict[str, dict[str, float]] = {}
    for i, name in enumerate(names):
        row = {
            "offset_sd": float(arr["offset"][:, i].std()),
            "offset_mean": float(arr["offset"][:, i].mean()),
            "offset_abs_max": float(np.abs(arr["offset"][:, i]).max()),
            "wander_sd": float(np.median(arr["sd"][:, i])),
            "tau_s": float(np.nanmedian(arr["tau_s"][:, i])),
        }
        summary[name] = row
        print(
            f"{name:6} {row['offset_sd']:10.4f} {row['offset_abs_max']:12.4f} "
            f"{row['wander_sd']:10.4f} {row['tau_s']:6.2f}"
        )
    delay = np.median(arr["delay_s"], axis=0)
    print(f"velocity delay (median over flights) E/N/U: {delay[0]:.3f} {delay[1]:.3f} {delay[2]:.3f} s")
    summary["velocity_delay_s"] = {a: float(v) for a, v in zip("ENU", delay, strict=True)}
    if args.json is not None:
        args.json.write_text(json.dumps({"summary": summary, "flights": per}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
