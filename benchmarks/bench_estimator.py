"""Cost of the in-loop wind estimator per 40 Hz tick (25 MAST samples), on blocks from a real flight.

    .venv/bin/python benchmarks/bench_estimator.py

Times ``WindEstimator.update`` (checks, sensor networks, world-frame conversion, rolling max, history)
on the DAQ blocks and vehicle states of a simulated hover-gust flight, split into ticks where the network
answered alone and ticks where some samples fell outside its training range (calm air below 1.1 m/s
and above 5.2 m/s) and went to the physical inversion.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path

import numpy as np

from flowdrone_app.app import FlightRequest, fly, load_sensor_models
from flowdrone_app.backends.daq import DaqBlock, load_recording
from flowdrone_app.config import load_config
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.types import VehicleState
from flowdrone_app.runtime.flight_log import read_log
from flowdrone_app.sensing.estimator import WindEstimator


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        res = asyncio.run(fly(FlightRequest(log_dir=Path(tmp)), load_config()))
        rows = load_recording(Path(res.sensing["daq_recording"]))
        c = read_log(res.log_path)
    cuts = np.flatnonzero(np.diff(rows[:, 1])) + 1
    # contiguous (n, 5) volts per block, as the DAQ backends deliver them
    blocks = [
        DaqBlock(int(b[0, 1]), b[:, 0].copy(), np.ascontiguousarray(b[:, 2:7])) for b in np.split(rows, cuts)
    ]
    states = [
        VehicleState(
            c["t_s"][i],
            np.array([c[f"pos_enu_{a}_m"][i] for a in "xyz"]),
            np.array([c[f"vel_enu_{a}_m_s"][i] for a in "xyz"]),
            quat_from_euler(c["roll_rad"][i], c["pitch_rad"][i], c["yaw_rad"][i]),
            np.array([c[f"rate_flu_{a}_rad_s"][i] for a in "xyz"]),
        )
        for i in range(len(c["t_s"]))
    ]
    model, physical = load_sensor_models(None)
    est = WindEstimator("sensor", model, physical)
    net_only, with_fallback = [], []
    for _ in range(3):
        est.reset()
        for block, state in zip(blocks, states, strict=False):
            before = est.physical_samples
            t0 = time.perf_counter()
            est.update(block, state)
            dt = (time.perf_counter() - t0) * 1e6
            (with_fallback if est.physical_samples > before else net_only).append(dt)
    nets = []
    out = np.ones((3, 25))
    for block in blocks:
        if block.n == 25:
            t0 = time.perf_counter()
            model.predict_air_xy(block.volts, out=out)
            nets.append((time.perf_counter() - t0) * 1e6)
    for name, v in (
        ("network only", net_only),
        ("with physical fallback", with_fallback),
        ("(the networks alone)", nets),
    ):
        if v:
            a = np.array(v)
            print(
                f"{name:24s} {len(a):5d} ticks: p50 {np.percentile(a, 50):6.1f} us, "
                f"p99 {np.percentile(a, 99):6.1f} us"
            )


if __name__ == "__main__":
    main()
