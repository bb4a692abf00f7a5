"""What the live dashboard and the telemetry server cost the 40 Hz control loop.

    .venv/bin/python benchmarks/bench_telemetry.py [--duration-s 10]

Flies the simulated hover-gust mission in real time (``--realtime``: the loop sleeps between ticks, as
it does on the vehicle) three times: with no observer, with the terminal dashboard (rich, 10 Hz,
120 x 40, drawn into a pseudo-terminal file), and with the dashboard plus the server streaming every
tick to one WebSocket client (in another process, as a browser would be). Reported: this process's
CPU time per tick (``time.process_time``), the difference to the bare flight as a share of the 25 ms
tick, and the loop's tick compute p99 and wake-up lateness p99.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console

from flowdrone_app.app import FlightRequest, TelemetryOptions, fly
from flowdrone_app.config import load_config

CLIENT = """
import asyncio, sys, aiohttp
async def main():
    url = sys.argv[1]
    for _ in range(200):
        try:
            async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
                n = 0
                async for _msg in ws:
                    n += 1
                print(n, flush=True)
                return
        except aiohttp.ClientError:
            await asyncio.sleep(0.05)
asyncio.run(main())
"""


def run(mode: str, duration_s: float, port: int) -> dict:
    cfg = load_config([], [f"mission.calm_time_s={duration_s / 2}", f"mission.gust_time_s={duration_s / 2}"])
    console = None
    if mode != "none":
        console = Console(file=open(os.devnull, "w"), force_terminal=True, width=120, height=40)
    client = None
    if mode == "dashboard+server":
        client = subprocess.Popen(
            [sys.executable, "-c", CLIENT, f"ws://127.0.0.1:{port}/api/stream"],
            stdout=subprocess.PIPE,
            text=True,
        )
    telemetry = TelemetryOptions(dashboard=console, serve=("127.0.0.1", port) if client else None)
    with tempfile.TemporaryDirectory() as tmp:
        req = FlightRequest(realtime=True, log_dir=Path(tmp))
        cpu0 = time.process_time()
        res = asyncio.run(fly(req, cfg, telemetry))
        cpu = time.process_time() - cpu0
    received = None
    if client is not None:
        out, _ = client.communicate(timeout=10)
        received = int(out.strip() or 0)
    ticks = res.loop["ticks"]
    return {
        "mode": mode,
        "cpu_per_tick_ms": cpu / ticks * 1e3,
        "compute_p99_ms": res.loop["compute_us_p99"] / 1e3,
        "late_p99_ms": res.loop["late_us_p99"] / 1e3,
        "ws_messages": received,
        "ticks": ticks,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--port", type=int, default=8765)
    args = ap.parse_args()
    base = None
    for mode in ("none", "dashboard", "dashboard+server"):
        r = run(mode, args.duration_s, args.port)
        base = r["cpu_per_tick_ms"] if base is None else base
        extra = r["cpu_per_tick_ms"] - base
        ws = (
            f", {r['ws_messages']} WebSocket messages for {r['ticks']} ticks"
            if r["ws_messages"] is not None
            else ""
        )
        share = extra / 25 * 100
        print(
            f"{mode:17s} CPU {r['cpu_per_tick_ms']:5.2f} ms/tick (+{extra:4.2f} ms = {share:4.1f} % of the"
            f" 25 ms tick); compute p99 {r['compute_p99_ms']:.2f} ms, late p99 {r['late_p99_ms']:.2f} ms{ws}"
        )


if __name__ == "__main__":
    main()
