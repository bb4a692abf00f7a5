"""One scripted MAVLink session, run against PX4 SITL and against ``flowdrone sim-vehicle``: what a
FlowDrone flight depends on, measured the same way on both, for docs/PX4_SITL.md.

    python benchmarks/px4_session.py --target px4-sitl [--px4-build DIR] --out px4.json
    python benchmarks/px4_session.py --target sim-vehicle --out sim.json
    python benchmarks/px4_session.py --table px4.json sim.json      # the markdown table

The session, through MAVSDK (as the app flies) with a pymavlink ground station on UDP 14550 watching the
heartbeats: boot -> each health flag -> the estimate at rest (origin offset, noise) -> arm -> takeoff
(until Hold) -> 10 s of Hold (the estimate's wander) -> offboard at hover thrust for 5 s -> offboard stop
(Hold) -> land -> disarm; then arm, takeoff and offboard again, and the whole link dies (MAVSDK
destroyed: no setpoint, no heartbeat): which mode the vehicle's failsafe chooses, after how long, and
whether it comes down by itself. Times are seconds since the vehicle process started.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


class _Watch:
    """The newest telemetry from MAVSDK's threads, and a log of what changed when."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.latest: dict[str, Any] = {}
        self.pv: list[tuple[float, tuple[float, ...]]] = []

    def now(self) -> float:
        return time.monotonic() - self.t0


async def _until(what: str, ok, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not ok():
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what}: not within {timeout_s} s")
        await asyncio.sleep(0.02)


def _stats(rows: list[tuple[float, tuple[float, ...]]]) -> dict[str, float]:
    a = np.array([r[1] for r in rows])
    if a.size == 0:
        return {}
    speed = np.linalg.norm(a[:, 3:6], axis=1)
    return {
        "speed_p50_m_s": float(np.median(speed)),
        "speed_max_m_s": float(speed.max()),
        "speed_below_0.1": float(np.mean(speed < 0.1)),
        "pos_range_m": float(np.ptp(a[:, 0:3], axis=0).max()),
    }


async def session(url: str, t0: float, gcs: Any, hover_thrust: float) -> dict[str, Any]:  # noqa: C901 - one script, read top to bottom
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import AttitudeRate, Offboard
    from mavsdk.plugins.telemetry import Telemetry

    out: dict[str, Any] = {}
    w = _Watch(t0)
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER))
    sdk.add_any_connection_with_handle(url)
    loop = asyncio.get_running_loop()
    found: asyncio.Future[Any] = loop.create_future()
    handle = sdk.first_autopilot_async(120.0, lambda s: loop.call_soon_threadsafe(found.set_result, s))
    system = await found
    sdk.cancel_first_autopilot(handle)
    out["first_heartbeat_s"] = w.now()
    tel, action, offboard = Telemetry(system), Action(system), Offboard(system)
    subs = []

    def keep(name: str):
        def on(value, _u=None):
            w.latest[name] = value
            if name == "position_velocity_ned":
                p, v = value.position, value.velocity
                w.pv.append((w.now(), (p.north_m, p.east_m, p.down_m, v.north_m_s, v.east_m_s, v.down_m_s)))

        subs.append(getattr(tel, f"subscribe_{name}")(on))

    for name in ("health", "position_velocity_ned", "flight_mode", "armed", "landed_state"):
        keep(name)
    health_at: dict[str, float] = {}
    flags = ("is_local_position_ok", "is_global_position_ok", "is_home_position_ok", "is_armable")

    def health_ok() -> bool:
        h = w.latest.get("health")
        if h is not None:
            for f in flags:
                if getattr(h, f) and f not in health_at:
                    health_at[f] = w.now()
        return len(health_at) == len(flags)

    await _until("health", health_ok, 180.0)
    out["health_at_s"] = {
        k.removeprefix("is_").removesuffix("_ok"): round(v, 1) for k, v in health_at.items()
    }
    n0 = len(w.pv)
    await asyncio.sleep(5.0)
    rest = w.pv[n0:]
    a = np.array([r[1] for r in rest])
    out["at_rest"] = {"local_ned_mean_m": np.round(a[:, 0:3].mean(axis=0), 2).tolist(), **_stats(rest)}

    def mode() -> str:
        m = w.latest.get("flight_mode")
        return "?" if m is None else m.name

    async def fly_up() -> dict[str, Any]:
        r: dict[str, Any] = {}
        t = w.now()
        await loop.run_in_executor(None, action.set_takeoff_altitude, 1.0)
        await loop.run_in_executor(None, action.arm)
        r["arm_s"] = round(w.now() - t, 2)
        t = w.now()
        await loop.run_in_executor(None, action.takeoff)
        await _until("takeoff mode", lambda: mode() == "TAKEOFF", 10.0)
        await _until("hold after takeoff", lambda: mode() == "HOLD", 60.0)
        r["takeoff_to_hold_s"] = round(w.now() - t, 2)
        return r

    out["takeoff"] = await fly_up()
    n0 = len(w.pv)
    await asyncio.sleep(10.0)
    out["hold"] = _stats(w.pv[n0:])
    sp = AttitudeRate(0.0, 0.0, 0.0, hover_thrust)
    offboard.set_attitude_rate(sp)
    await asyncio.sleep(0.5)
    t = w.now()
    await loop.run_in_executor(None, offboard.start)
    await _until("offboard", lambda: mode() == "OFFBOARD", 5.0)
    out["offboard_start_s"] = round(w.now() - t, 2)
    for _ in range(200):  # 5 s at 40 Hz
        offboard.set_attitude_rate(sp)
        await asyncio.sleep(0.025)
    await loop.run_in_executor(None, offboard.stop)
    await _until("out of offboard", lambda: mode() != "OFFBOARD", 5.0)  # telemetry follows the ACK
    out["offboard_stop_mode"] = mode()
    t = w.now()
    await loop.run_in_executor(None, action.land)
    await _until("disarmed", lambda: w.latest.get("armed") is False, 120.0)
    out["land_to_disarmed_s"] = round(w.now() - t, 1)
    out["takeoff_2"] = await fly_up()
    offboard.set_attitude_rate(sp)
    await asyncio.sleep(0.5)
    await loop.run_in_executor(None, offboard.start)
    await _until("offboard", lambda: mode() == "OFFBOARD", 5.0)
    for _ in range(80):
        offboard.set_attitude_rate(sp)
        await asyncio.sleep(0.025)
    after = len(gcs.modes)
    sdk.destroy()  # the app's link dies: no setpoint, no heartbeat
    t_dead = time.monotonic()
    left = await asyncio.to_thread(gcs.wait_change, 15.0, after)
    out["link_dead"] = {"left_offboard_after_s": round(left.t_mono - t_dead, 2), "for_mode": left.mode}
    try:
        down = await asyncio.to_thread(gcs.wait_disarmed, 90.0)
        out["link_dead"]["disarmed_after_s"] = round(down.t_mono - t_dead, 1)
    except AssertionError:
        out["link_dead"]["disarmed_after_s"] = None
    out["link_dead"]["modes"] = gcs.mode_names()[after:]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--target", choices=("px4-sitl", "sim-vehicle"))
    ap.add_argument("--px4-build", default=None)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--table", nargs=2, type=Path, metavar=("PX4_JSON", "SIM_JSON"))
    args = ap.parse_args(argv)
    if args.table:
        print(table(json.loads(args.table[0].read_text()), json.loads(args.table[1].read_text())))
        return 0
    from px4_sitl_support import GroundStation

    from flowdrone_app.config import load_config

    hover = load_config().vehicle.hover_thrust
    gcs = GroundStation(sysid=1)
    t0 = time.monotonic()
    try:
        if args.target == "px4-sitl":
            from sim.px4_sitl.locate import find_build
            from sim.px4_sitl.process import Px4Sitl

            async def run_px4() -> dict[str, Any]:
                async with Px4Sitl(find_build(args.px4_build), instance=0) as px4:
                    return await session(px4.mavsdk_url, t0, gcs, hover)

            result = asyncio.run(run_px4())
        else:
            cmd = [
                sys.executable, "-m", "sim.mavlink_vehicle", "--url", "udpout://127.0.0.1:14541",
                "--url", "udpout://127.0.0.1:14550", "--mast-url", "none",
            ]  # fmt: skip
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                result = asyncio.run(session("udpin://127.0.0.1:14541", t0, gcs, hover))
            finally:
                proc.terminate()
                proc.wait(10)
    finally:
        gcs.close()
    result["target"] = args.target
    text = json.dumps(
        result, indent=2, default=lambda o: None if isinstance(o, float) and math.isnan(o) else o
    )
    if args.out:
        args.out.write_text(text)
    print(text)
    return 0


ROWS = [
    ("first heartbeat", lambda r: f"{r['first_heartbeat_s']:.1f} s"),
    (
        "health: local / global / home / armable",
        lambda r: (
            " / ".join(
                f"{r['health_at_s'][k]:g}"
                for k in ("local_position", "global_position", "home_position", "armable")
            )
            + " s"
        ),
    ),
    ("local position at rest (NED mean)", lambda r: str(r["at_rest"]["local_ned_mean_m"]) + " m"),
    (
        "speed at rest (estimate), p50 / max",
        lambda r: f"{r['at_rest']['speed_p50_m_s']:.3f} / {r['at_rest']['speed_max_m_s']:.3f} m/s",
    ),
    ("arm acknowledged", lambda r: f"{r['takeoff']['arm_s']:.2f} s"),
    ("takeoff command to Hold", lambda r: f"{r['takeoff']['takeoff_to_hold_s']:.1f} s"),
    (
        "speed in Hold (estimate), p50 / max / share < 0.1 m/s",
        lambda r: (
            f"{r['hold']['speed_p50_m_s']:.3f} / {r['hold']['speed_max_m_s']:.3f} m/s / "
            f"{100 * r['hold']['speed_below_0.1']:.0f} %"
        ),
    ),
    ("position wander in 10 s of Hold", lambda r: f"{r['hold']['pos_range_m']:.2f} m"),
    ("offboard start acknowledged", lambda r: f"{r['offboard_start_s']:.2f} s"),
    ("offboard stop: mode", lambda r: r["offboard_stop_mode"]),
    ("land to disarmed", lambda r: f"{r['land_to_disarmed_s']:.1f} s"),
    ("link dead in offboard: leaves after", lambda r: f"{r['link_dead']['left_offboard_after_s']:.2f} s"),
    ("link dead: failsafe mode", lambda r: r["link_dead"]["for_mode"]),
    (
        "link dead: disarmed after",
        lambda r: (
            "not within 90 s"
            if r["link_dead"]["disarmed_after_s"] is None
            else f"{r['link_dead']['disarmed_after_s']:.1f} s"
        ),
    ),
    ("link dead: modes", lambda r: ", ".join(r["link_dead"]["modes"])),
]


def table(px4: dict[str, Any], sim: dict[str, Any]) -> str:
    lines = ["| | PX4 v1.15.2 SITL (SIH) | flowdrone sim-vehicle |", "|---|---|---|"]
    for name, fmt in ROWS:
        cells = []
        for r in (px4, sim):
            try:
                cells.append(fmt(r))
            except (KeyError, TypeError):
                cells.append("-")
        lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
