"""Drone control ticks per second of the batched twins (core.px4_control_batched, sim.quadrotor_batched),
single-threaded.

    .venv/bin/python benchmarks/bench_batched.py [--sizes 64 256 1024] [--seconds 2.0]

One tick per vehicle = the batched PX4 controller + 6 physics steps (rate loop, mixer, motors, drag in
a turbulent step gust, rigid body) + one turbulence update: what a training env runs at 40 Hz. The
single-vehicle pybullet loop (``QuadrotorSim`` + ``Px4Controller``) is timed alongside for reference.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # single-threaded, whatever numpy links against

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from flowdrone_app.config import FlowdroneConfig, load_config  # noqa: E402
from flowdrone_app.config.builders import build_batched_px4  # noqa: E402
from sim.quadrotor_batched import build_batched_quadrotor  # noqa: E402
from sim.wind import BatchedGusts, GustRanges  # noqa: E402


def batched_ticks_per_s(cfg: FlowdroneConfig, n: int, seconds: float, seed: int = 0) -> tuple[float, float]:
    """(vehicle ticks per second, share of the time in the controller) for a batch of ``n``."""
    rng = np.random.default_rng(seed)
    sim, ctl = build_batched_quadrotor(cfg, n), build_batched_px4(cfg, n)
    gusts = BatchedGusts(n)
    ranges = GustRanges.from_mission(cfg.mission)
    gusts.resample(None, rng, GustRanges(**{**_fields(ranges), "start_s": (0.0, 2.0)}))
    sim.reset(None, np.array([0.0, 0.0, 1.0]) + rng.uniform(-0.3, 0.3, (n, 3)))
    sp = np.array([0.0, 0.0, 1.0])
    dt = 1.0 / cfg.sim.control_rate_hz
    steps = cfg.sim.physics_steps_per_tick
    norm = cfg.vehicle.thrust_n_to_norm(1.0)
    frd = np.array([1.0, -1.0, -1.0])

    def tick() -> float:
        t0 = time.perf_counter()
        o = ctl.step(sim.pos_enu_m, sim.vel_enu_m_s, sim.quat_enu_flu, sp, 0.0, dt)
        t1 = time.perf_counter()
        sim.set_command(o.rate_sp_flu_rad_s * frd, o.thrust_n * norm)
        sim.step(steps, gusts.velocities_enu_m_s)
        gusts.advance_turbulence(dt, rng)
        return t1 - t0

    for _ in range(10):  # warm up
        tick()
    ticks, ctl_s = 0, 0.0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        ctl_s += tick()
        ticks += 1
    elapsed = time.perf_counter() - start
    if sim.crashed.any():
        raise RuntimeError(f"{int(sim.crashed.sum())} of {n} vehicles crashed during the benchmark")
    return ticks * n / elapsed, ctl_s / elapsed


def _fields(r: GustRanges) -> dict[str, object]:
    return {name: getattr(r, name) for name in r.__dataclass_fields__}


def pybullet_ticks_per_s(cfg: FlowdroneConfig, seconds: float) -> float:
    """The single-vehicle reference: pybullet QuadrotorSim + the float PX4 controller."""
    from flowdrone_app.config.builders import build_px4
    from flowdrone_app.core.types import PositionSetpoint
    from sim.build import build_quadrotor
    from sim.px4_onboard import OnboardCommand

    ctl = build_px4(cfg)
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    dt = 1.0 / cfg.sim.control_rate_hz
    norm = cfg.vehicle.thrust_n_to_norm(1.0)
    ticks = 0
    with build_quadrotor(cfg) as sim:
        sim.reset()
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            o = ctl.step(sim.state(), sp, dt)
            r = o.rate_sp_flu_rad_s
            sim.set_command(OnboardCommand((r[0], -r[1], -r[2]), o.thrust_n * norm))
            sim.step(cfg.sim.physics_steps_per_tick)
            ticks += 1
        return ticks / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 256, 1024])
    ap.add_argument("--seconds", type=float, default=2.0, help="timed seconds per size")
    args = ap.parse_args()
    cfg = load_config()
    print(f"{'vehicles':>9} {'ticks/s':>12} {'us/batch tick':>14} {'controller':>11}")
    ref = pybullet_ticks_per_s(cfg, args.seconds / 2)
    print(f"{'1 (pyb)':>9} {ref:>12,.0f} {1e6 / ref:>14.0f} {'':>11}")
    for n in args.sizes:
        rate, ctl_share = batched_ticks_per_s(cfg, n, args.seconds)
        print(f"{n:>9} {rate:>12,.0f} {1e6 * n / rate:>14.0f} {ctl_share:>10.0%}")


if __name__ == "__main__":
    main()
