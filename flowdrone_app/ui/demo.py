"""A synthetic flight for the dashboard and the web page: no simulator, no vehicle, no DAQ hardware.

The hover-gust protocol, faked: hover at [0, 0, 1] m ENU, calm until ``calm_time_s``, then a gust
toward +X; the "wind-aware" controller falls back to "wind-unaware" while the MAST reports a frozen
channel between ``dropout_s``. Every snapshot goes through a real :class:`SnapshotBuilder` from real
``VehicleState``/``WindEstimate``/``ControlOutput`` objects, so the views see what a flight gives them.

    python -m flowdrone_app.ui.demo [--serve [HOST:PORT]] [--no-dashboard] [--duration-s 30]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.px4_control import Px4Output
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate
from flowdrone_app.core.telemetry_snapshot import TelemetrySnapshot
from flowdrone_app.runtime.snapshot_builder import SnapshotBuilder
from flowdrone_app.runtime.telemetry_hub import TelemetryHub

FROZEN_REASON = "frozen channel v3 (no change in 100 samples)"


@dataclass
class _LoopStats:  # what runtime.flight.LoopStats gives the builder
    overruns: int = 0
    compute_us: list[float] = field(default_factory=list)


@dataclass
class _DaqStats:  # what runtime.sensing.SensingStats gives the builder
    samples: int = 0
    invalid_ticks: int = 0
    daq_errors: int = 0


class SyntheticFlight:
    """Builds one snapshot per tick of a made-up hover-gust flight (deterministic for a seed)."""

    def __init__(
        self,
        *,
        duration_s: float = 30.0,
        rate_hz: float = 40.0,
        calm_time_s: float = 12.0,
        gust_speed_m_s: float = 5.0,
        dropout_s: tuple[float, float] = (20.0, 21.0),
        with_daq: bool = True,
        seed: int = 0,
        controller: str = "wind-aware",
    ) -> None:
        self.duration_s = duration_s
        self.rate_hz = rate_hz
        self.calm_time_s = calm_time_s
        self.gust_speed_m_s = gust_speed_m_s
        self.dropout_s = dropout_s
        self.with_daq = with_daq
        self.controller = controller
        self.rng = np.random.default_rng(seed)
        self.setpoint = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
        self.loop = _LoopStats()
        self.daq = _DaqStats()
        self.builder = SnapshotBuilder(
            mission="hover-gust",
            controller=controller,
            backend="synthetic",
            duration_s=duration_s,
            rate_hz=rate_hz,
        )
        self._filtered = np.zeros(3)
        self.n_ticks = round(duration_s * rate_hz)

    def phase(self, t_s: float) -> str:
        return "calm" if t_s < self.calm_time_s else "gust"

    def true_wind_m_s(self, t_s: float) -> float:
        tg = t_s - self.calm_time_s
        return 0.0 if tg < 0.0 else self.gust_speed_m_s * min(1.0, tg / 0.5)

    def _state(self, t_s: float) -> VehicleState:
        tg = max(0.0, t_s - self.calm_time_s)
        push = 0.25 * (1.0 - math.exp(-tg / 0.8)) * math.exp(-tg / 5.0) if t_s >= self.calm_time_s else 0.0
        pos = np.array(
            [0.03 * math.sin(0.9 * t_s) + push, 0.02 * math.cos(0.7 * t_s), 1.0 + 0.01 * math.sin(t_s)]
        )
        pos = pos + self.rng.normal(0.0, 0.003, 3)
        vel = np.array([0.027 * math.cos(0.9 * t_s), -0.014 * math.sin(0.7 * t_s), 0.01 * math.cos(t_s)])
        pitch = -0.12 * min(1.0, tg / 0.5) if t_s >= self.calm_time_s else 0.0
        quat = quat_from_euler(0.01 * math.sin(2.0 * t_s), pitch, 0.005)
        return VehicleState(t_s, pos, vel, np.asarray(quat, dtype=float), np.zeros(3))

    def _wind(self, t_s: float, state: VehicleState) -> tuple[WindEstimate, WindEstimate, np.ndarray]:
        speed = self.true_wind_m_s(t_s)
        true = np.array([speed, 0.0, 0.0])
        truth = WindEstimate(t_s, true, true - state.vel_enu_m_s, True, "truth")
        raw = true + np.array([*self.rng.normal(0.0, 0.35, 2), 0.0])
        raw[2] = 0.0
        self._filtered = np.maximum(raw, 0.8 * self._filtered + 0.2 * raw)
        angles = np.radians(np.arange(5) * 72.0)
        volts = 1.8 + 0.35 * math.sqrt(max(speed, 0.0)) * (1.0 + np.cos(angles)) + self.rng.normal(0, 0.01, 5)
        lo, hi = self.dropout_s
        if lo <= t_s < hi:
            volts[2] = 2.5
            est = WindEstimate(t_s, self._filtered.copy(), np.full(3, np.nan), False, "sensor", FROZEN_REASON)
        else:
            est = WindEstimate(
                t_s, self._filtered.copy(), self._filtered - state.vel_enu_m_s, True, "sensor", "", raw
            )
        return est, truth, volts

    def _output(self, wind: WindEstimate) -> ControlOutput:
        px4 = Px4Output(np.zeros(3), 14.7, np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), 0.5)
        cmd = RateThrustCommand(np.array([0.01, -0.02, 0.0]), 14.7)
        if wind.valid or self.controller != "wind-aware":
            return ControlOutput(cmd, px4, np.zeros(3), 0.0, self.controller)
        reason = f"wind estimate invalid ({wind.reason})"
        return ControlOutput(cmd, px4, np.zeros(3), 0.0, "wind-unaware", reason)

    def snapshot(self, k: int) -> TelemetrySnapshot:
        """Tick ``k``'s snapshot (call with k = 0, 1, 2, ... in order)."""
        t_s = k / self.rate_hz
        state = self._state(t_s)
        est, truth, volts = self._wind(t_s, state)
        out = self._output(est)
        self.loop.compute_us.append(float(900.0 + 150.0 * self.rng.random()))
        if self.with_daq:
            self.daq.samples += 25
            self.daq.invalid_ticks += not est.valid
        return self.builder.update(
            t_s,
            self.phase(t_s),
            state,
            self.setpoint,
            out,
            out.command,
            est if self.with_daq else None,
            truth,
            volts if self.with_daq else None,
            self.loop,
            0.004 + 0.002 * float(self.rng.random()),
            self.daq if self.with_daq else None,
        )


async def publish_synthetic(
    hub: TelemetryHub,
    flight: SyntheticFlight | None = None,
    *,
    realtime: bool = True,
    loop_forever: bool = False,
    close: bool = True,
) -> int:
    """Publish ``flight``'s snapshots into ``hub`` at its rate (or as fast as possible); the count.

    ``loop_forever`` starts the flight again when it ends (for the tmux and browser demos).
    """
    flight = flight or SyntheticFlight()
    loop = asyncio.get_running_loop()
    dt = 1.0 / flight.rate_hz
    t0 = loop.time()
    n = 0
    try:
        while True:
            for k in range(flight.n_ticks):
                hub.publish(flight.snapshot(k))
                n += 1
                if realtime:
                    await asyncio.sleep(max(0.0, t0 + n * dt - loop.time()))
                elif k % 40 == 0:
                    await asyncio.sleep(0)
            if not loop_forever:
                return n
            flight.builder.reset()
    finally:
        if close:
            hub.close()


def bench_tick_cost(n_ticks: int = 2400, subscribers: int = 2) -> dict[str, float]:
    """Microseconds per tick of ``SnapshotBuilder.update`` + ``TelemetryHub.publish`` alone (the inputs
    are made beforehand), with ``subscribers`` attached: what the control loop pays for telemetry."""
    import time

    flight = SyntheticFlight(duration_s=n_ticks / 40.0)
    hub = TelemetryHub()
    subs = [hub.subscribe() for _ in range(subscribers)]
    inputs = []
    for k in range(flight.n_ticks):
        t_s = k / flight.rate_hz
        state = flight._state(t_s)
        est, truth, volts = flight._wind(t_s, state)
        out = flight._output(est)
        flight.loop.compute_us.append(1000.0)
        flight.daq.samples += 25
        inputs.append((t_s, flight.phase(t_s), state, flight.setpoint, out, out.command, est, truth, volts))
    cost = []
    for args in inputs:
        t0 = time.perf_counter()
        hub.publish(flight.builder.update(*args, flight.loop, 0.005, flight.daq))
        cost.append((time.perf_counter() - t0) * 1e6)
        for sub in subs:
            while sub.pending:
                sub._buf.popleft()
    c = np.array(cost[40:])  # after the first second (the buffers full)
    return {
        "ticks": float(len(c)),
        "p50_us": float(np.percentile(c, 50)),
        "p99_us": float(np.percentile(c, 99)),
    }


async def _demo(args: argparse.Namespace) -> int:
    from rich.console import Console

    from flowdrone_app.ui.dashboard import run_dashboard, should_show
    from flowdrone_app.ui.server import parse_host_port, serve

    hub = TelemetryHub()
    console = Console()
    flight = SyntheticFlight(
        duration_s=args.duration_s,
        calm_time_s=args.calm_time_s,
        dropout_s=(args.calm_time_s + 8.0, args.calm_time_s + 9.0),
        with_daq=not args.no_daq,
    )
    async with contextlib.AsyncExitStack() as stack:
        if args.serve is not None:
            host, port = parse_host_port(args.serve or None)
            site = await stack.enter_async_context(serve(hub, host, port, {"demo": True}))
            console.print(f"telemetry on {site.url}")
        async with asyncio.TaskGroup() as tg:
            tg.create_task(publish_synthetic(hub, flight, loop_forever=args.forever))
            if should_show(console, args.no_dashboard):
                tg.create_task(run_dashboard(hub, console))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowdrone_app.ui.demo", description=__doc__.split("\n")[0])
    p.add_argument("--serve", nargs="?", const="", default=None, metavar="HOST:PORT")
    p.add_argument("--no-dashboard", action="store_true")
    p.add_argument("--no-daq", action="store_true", help="a flight without a DAQ (wind from nowhere)")
    p.add_argument("--duration-s", type=float, default=30.0)
    p.add_argument("--calm-time-s", type=float, default=12.0, help="the gust starts then")
    p.add_argument("--forever", action="store_true", help="fly the synthetic flight again and again")
    p.add_argument("--bench", action="store_true", help="measure SnapshotBuilder.update + publish per tick")
    args = p.parse_args(argv)
    if args.bench:
        r = bench_tick_cost()
        print(f"update + publish, {r['ticks']:.0f} ticks: p50 {r['p50_us']:.1f} us, p99 {r['p99_us']:.1f} us")
        return 0
    with contextlib.suppress(KeyboardInterrupt):
        return asyncio.run(_demo(args))
    return 130


if __name__ == "__main__":
    sys.exit(main())
