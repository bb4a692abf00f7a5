"""The MAVSDK edge in real time: setpoint delivery, call-to-arrival latency and control-loop jitter.

    .venv/bin/python benchmarks/bench_mavsdk.py [--rates 40 200] [--duration-s 30]

For each control rate it starts the MAVLink vehicle (``flowdrone sim-vehicle``'s ``MavlinkSimVehicle``) in
a process of its own, as PX4 would be, and flies the hover-gust mission through the app's real
``MavsdkVehicle`` and control loop (the baseline controller, the MAST over its UDP side channel). The
vehicle stamps every SET_ATTITUDE_TARGET as it arrives (``time.monotonic()``, shared by the processes)
with its thrust field; the app stamps every ``set_attitude_rate`` call with the thrust it sent. MAVSDK
also repeats the last setpoint every 50 ms by itself: an arrival is matched to the first call with the
same float32 thrust before it, so the repeats are set apart. Reported: setpoints sent and arrived, the
largest gap between arrivals of the app's own setpoints, call-to-arrival latency p50 / p99 / max, and
the loop's wake-up lateness after each tick's deadline (jitter) p50 / p99 / max, with overruns
(late by more than 5 ms) and the tick compute time.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from flowdrone_app.config.builders import command_limits
from flowdrone_app.flight_setup import build_controller, build_mission
from flowdrone_app.backends.factory import make_daq
from flowdrone_app.backends.mavsdk_vehicle import MavsdkVehicle
from flowdrone_app.config import load_config
from flowdrone_app.runtime.clock import WallClock
from flowdrone_app.runtime.flight import run_flight
from flowdrone_app.runtime.flight_log import FlightLog
from flowdrone_app.runtime.sensing import SensingPipeline
from flowdrone_app.sensing.estimator import WindEstimator


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _vehicle(conn, overrides: list[str], port: int, mast_port: int) -> None:  # the child process
    from sim.mavlink_vehicle import MavlinkSimVehicle, SimVehicleOptions

    async def run() -> None:
        options = SimVehicleOptions(
            urls=(f"udpout://127.0.0.1:{port}",),
            mast_url=f"udp://127.0.0.1:{mast_port}",
            seed=0,
            ready_after_s=1.0,
            estimator="ideal",
        )
        async with MavlinkSimVehicle(load_config([], overrides), options) as v:
            conn.send("ready")
            while not conn.poll():
                await asyncio.sleep(0.05)
            conn.recv()
            conn.send((list(v.setpoint_arrivals), list(v.protocol.setpoint_thrusts)))

    asyncio.run(run())


async def _fly(overrides: list[str], port: int, mast_port: int, log_dir: Path) -> tuple[MavsdkVehicle, dict]:
    from flowdrone_app.flight_setup import load_sensor_models

    cfg = load_config([], overrides)
    clock = WallClock()
    mission = build_mission("hover-gust", cfg)
    log = FlightLog.create(log_dir, f"bench_{cfg.sim.control_rate_hz:.0f}hz", {"bench": "mavsdk"})
    async with MavsdkVehicle(cfg, clock, mission.setpoint_enu_m, url=f"udpin://127.0.0.1:{port}") as vehicle:
        daq = make_daq(f"udp:127.0.0.1:{mast_port}", vehicle, clock, np.random.default_rng(0))
        async with daq:
            sensing = SensingPipeline(daq, WindEstimator("sensor", *load_sensor_models(None)))
            result = await run_flight(
                vehicle=vehicle,
                controller=build_controller("baseline", cfg),
                mission=mission,
                clock=clock,
                log=log,
                rate_hz=cfg.sim.control_rate_hz,
                limits=command_limits(cfg),
                seed=0,
                sensing=sensing,
                stall_margin_s=cfg.link.stall_margin_s,
            )
    log.close(result.as_dict())
    return vehicle, result.loop


def _match(sent: list[tuple[float, float]], arrivals: list[float], thrusts: list[float]) -> np.ndarray:
    """Call-to-arrival latency (s) of each app setpoint that arrived: its first arrival."""
    arr = np.asarray(arrivals)
    thr = np.asarray(thrusts, dtype=np.float32)
    lat = np.full(len(sent), np.nan)
    j = 0
    for i, (t_call, thrust) in enumerate(sent):
        f = np.float32(thrust)
        while j < len(arr) and arr[j] < t_call:
            j += 1
        k = j
        while k < len(arr) and thr[k] != f:
            k += 1
        if k < len(arr) and arr[k] - t_call < 0.5:
            lat[i] = arr[k] - t_call
            j = k + 1
    return lat


def bench(rate_hz: float, duration_s: float) -> dict:
    overrides = [
        f"sim.control_rate_hz={rate_hz}",
        f"sim.physics_rate_hz={1200 if 1200 % rate_hz == 0 else 240}",
        f"mission.calm_time_s={duration_s * 0.4}",
        f"mission.gust_time_s={duration_s * 0.6}",
        "link.ready_hold_s=0",  # the sim vehicle's estimator has converged when it reports healthy
    ]
    port, mast_port = _free_port(), _free_port()
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_vehicle, args=(child, overrides, port, mast_port), daemon=True)
    proc.start()
    assert parent.poll(60) and parent.recv() == "ready"
    with tempfile.TemporaryDirectory() as tmp:
        vehicle, loop = asyncio.run(_fly(overrides, port, mast_port, Path(tmp)))
    parent.send("done")
    arrivals, thrusts = parent.recv()
    proc.join(10)
    mission_sent = vehicle.sent  # one per tick (the hover setpoint before offboard is not in it)
    lat = _match(mission_sent, arrivals, thrusts)
    got = np.isfinite(lat)
    t_arr = np.array([t + d for (t, _), d in zip(mission_sent, lat, strict=True) if np.isfinite(d)])
    gaps = np.diff(t_arr) if len(t_arr) > 1 else np.zeros(1)
    return {
        "rate_hz": rate_hz,
        "sent": len(mission_sent),
        "arrived": int(got.sum()),
        "max_gap_ms": float(gaps.max() * 1e3),
        "lat_p50_ms": float(np.nanpercentile(lat, 50) * 1e3),
        "lat_p99_ms": float(np.nanpercentile(lat, 99) * 1e3),
        "lat_max_ms": float(np.nanmax(lat) * 1e3),
        "late_p50_ms": loop["late_us_p50"] / 1e3,
        "late_p99_ms": loop["late_us_p99"] / 1e3,
        "late_max_ms": loop["late_us_max"] / 1e3,
        "overruns": loop["overruns"],
        "compute_p99_ms": loop["compute_us_p99"] / 1e3,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", type=float, nargs="+", default=[40.0, 200.0])
    ap.add_argument("--duration-s", type=float, default=30.0)
    args = ap.parse_args()
    print(
        "rate   sent arrived  max gap | latency p50   p99   max | late p50   p99   max | overruns"
        " | compute p99"
    )
    for rate in args.rates:
        t0 = time.perf_counter()
        r = bench(rate, args.duration_s)
        print(
            f"{r['rate_hz']:4.0f} Hz {r['sent']:5d} {r['arrived']:5d} {r['max_gap_ms']:7.1f} ms |"
            f" {r['lat_p50_ms']:6.2f} {r['lat_p99_ms']:5.2f} {r['lat_max_ms']:5.2f} ms |"
            f" {r['late_p50_ms']:5.2f} {r['late_p99_ms']:5.2f} {r['late_max_ms']:5.2f} ms |"
            f" {r['overruns']:4d} | {r['compute_p99_ms']:.2f} ms   ({time.perf_counter() - t0:.0f} s)"
        )


if __name__ == "__main__":
    main()
