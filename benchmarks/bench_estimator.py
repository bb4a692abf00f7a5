"""Cost of the in-loop wind estimator per 40 Hz tick (25 MAST samples), on blocks from a real flight.

    .venv/bin/python benchmarks/bench_estimator.py

Times ``WindEstimator.update`` (checks, sensor networks, world-frame conversion, rolling max, history)
on the DAQ blocks and vehicle states of a simulated hover-gust flight, split into ticks where the network
answered alone and ticks where some samples fell outside its training range (above 7.35 m/s for the
shipped model) and went to the physical inversion; then the networks' part alone
(``SensorModel.world_block_stats``). Each twice in the same run, interleaved tick by tick: with the
compiled kernel (``flowdrone_app/sensing/_mast_net.c``, where it is built) and with numpy.
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path

import numpy as np

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.flight_setup import load_sensor_models
from flowdrone_app.backends.daq import DaqBlock, load_recording
from flowdrone_app.config import load_config
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.types import VehicleState
from flowdrone_app.runtime.flight_log import read_log
from flowdrone_app.sensing.estimator import WindEstimator
from flowdrone_app.sensing.sensor_card import DEFAULT_MODEL_DIR
from flowdrone_app.sensing.sensor_model import SensorModel


def flight_data() -> tuple[list[DaqBlock], list[VehicleState]]:
    """The DAQ blocks and vehicle states of the default simulated hover-gust flight."""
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
    return blocks, states


def time_estimators(models, physical, blocks, states) -> dict[tuple[str, str], list[float]]:
    """Microseconds per call, by (implementation, part), the implementations interleaved tick by tick
    so that they see the same machine state."""
    estimators = {name: WindEstimator("sensor", m, physical) for name, m in models.items()}
    times: dict[tuple[str, str], list[float]] = {
        (name, part): [] for name in models for part in ("network only", "with physical fallback", "nets")
    }
    for _ in range(3):
        for est in estimators.values():
            est.reset()
        for block, state in zip(blocks, states, strict=False):
            for name, est in estimators.items():
                before = est.physical_samples
                t0 = time.perf_counter()
                est.update(block, state)
                dt = (time.perf_counter() - t0) * 1e6
                part = "with physical fallback" if est.physical_samples > before else "network only"
                times[name, part].append(dt)
    affine = (0.99, -0.05, 0.1, 0.05, 0.99, -0.1)
    for block in blocks:
        if block.n == 25:
            for name, m in models.items():
                t0 = time.perf_counter()
                m.world_block_stats(block.volts, affine, 100)
                times[name, "nets"].append((time.perf_counter() - t0) * 1e6)
    return times


def main() -> None:
    blocks, states = flight_data()
    model, physical = load_sensor_models(None)
    models = {model.kernel: model}
    if model.kernel != "numpy":
        models["numpy"] = SensorModel.load(DEFAULT_MODEL_DIR, kernel=False)
    times = time_estimators(models, physical, blocks, states)
    print(f"WindEstimator.update per 40 Hz tick (25 samples); kernel here: {model.kernel}")
    p50 = {}
    for (name, part), v in times.items():
        if v:
            a = np.array(v)
            label = "(the networks alone)" if part == "nets" else part
            p50[name, part] = np.percentile(a, 50)
            print(
                f"  {name:7s} {label:24s} {len(a):5d} ticks: p50 {np.percentile(a, 50):6.1f} us, "
                f"p90 {np.percentile(a, 90):6.1f} us, p99 {np.percentile(a, 99):6.1f} us"
            )
    for part in ("network only", "nets"):
        if ("numpy", part) in p50 and (model.kernel, part) in p50 and model.kernel != "numpy":
            ratio = p50["numpy", part] / p50[model.kernel, part]
            print(f"  numpy / {model.kernel} p50, {part}: {ratio:.1f}x")


if __name__ == "__main__":
    main()
