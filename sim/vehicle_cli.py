"""``flowdrone sim-vehicle``'s command line: its options and defaults, without the simulator.

``flowdrone --help`` (and every other subcommand) builds this parser; the vehicle itself (pybullet,
pymavlink, the PX4 port) is imported only when ``sim-vehicle`` runs (:func:`run_sim_vehicle`).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import asyncio
from typing import Any

from flowdrone_app.backends.mast_link import DEFAULT_URL as DEFAULT_MAST_URL
from flowdrone_app.config.loader import add_config_arguments, load_config

DEFAULT_URL = (
    "udpout://127.0.0.1:14540"  # the vehicle's MAVLink link: what MAVSDK's udpin://0.0.0.0:14540 hears
)
DEFAULT_BIND = "127.0.0.1"  # every MAVLink socket's local address: loopback, nothing beyond this machine
OF_LOSS_ACTION_NAMES = ("hold", "land", "return")  # COM_OBL_RC_ACT's offboard-loss failsafes


def add_sim_vehicle_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``sim-vehicle`` on the ``flowdrone`` command line; ``func`` runs it."""
    p = subparsers.add_parser(
        "sim-vehicle",
        help="run the simulator in real time behind a PX4-like MAVLink interface (for MAVSDK / QGC)",
        description=(
            "The bundled simulator in real time, speaking MAVLink like PX4 SITL: fly it with "
            "'flowdrone fly --backend mavsdk', MAVSDK or QGroundControl. The MAST's voltages go to "
            "--mast-url (see docs/MAST_LINK.md). Wind time 0 is the first OFFBOARD entry. Ctrl-C stops it."
        ),
    )
    p.add_argument(
        "--url",
        action="append",
        default=None,
        metavar="URL",
        help=f"MAVLink link, udpout://HOST:PORT or udpin://HOST:PORT; repeatable (default {DEFAULT_URL}, "
        "which MAVSDK's udpin://0.0.0.0:14540 hears)",
    )
    p.add_argument(
        "--bind",
        default=DEFAULT_BIND,
        metavar="HOST",
        help=f"the IPv4 address the MAVLink sockets bind to (default {DEFAULT_BIND}: reachable from this "
        "machine only); 0.0.0.0 or a LAN address lets other hosts (QGC on a laptop, a companion computer) "
        "command the vehicle, with a warning: see docs/SIM_VEHICLE.md",
    )
    p.add_argument(
        "--mast-url",
        default=DEFAULT_MAST_URL,
        metavar="URL",
        help=f"where the MAST samples go, or 'none' (default {DEFAULT_MAST_URL})",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="random seed: gust and MAST (default: sim.seed in the config)"
    )
    add_config_arguments(p)
    p.add_argument(
        "--of-loss-action",
        choices=OF_LOSS_ACTION_NAMES,
        default="hold",
        help="offboard loss failsafe (COM_OBL_RC_ACT)",
    )
    p.add_argument(
        "--of-loss-timeout-s",
        type=float,
        default=1.0,
        help="offboard loss timeout, s (COM_OF_LOSS_T, default 1.0)",
    )
    p.add_argument(
        "--takeoff-alt-m",
        type=float,
        default=None,
        help="takeoff altitude above home (MIS_TAKEOFF_ALT; default: the mission's 1 m)",
    )
    p.add_argument(
        "--disarm-land-s", type=float, default=2.0, help="auto-disarm after landing, s (COM_DISARM_LAND)"
    )
    p.add_argument(
        "--ready-after-s",
        type=float,
        default=36.0,
        help="healthy and armable this long after boot, s (default 36: PX4 v1.15 SITL's EKF2 waiting for GPS "
        "quality; 0..600)",
    )
    p.add_argument(
        "--estimator",
        choices=("px4-sitl", "ideal"),
        default="px4-sitl",
        help="what the telemetry reports: px4-sitl (default) the truth with EKF2's errors as measured in "
        "PX4 SITL (an origin offset per boot, wandering position and velocity: docs/PX4_SITL.md); ideal: "
        "the truth",
    )
    p.add_argument(
        "--origin-offset-m",
        default=None,
        metavar="E,N,U",
        help="with --estimator px4-sitl: the estimator's origin offset (estimate - truth, ENU m; default: "
        "drawn per seed within PX4 SITL's measured ranges)",
    )
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--duration-s", type=float, default=None, help="exit after this long (tests)")
    p.add_argument(
        "--ignore-setpoints",
        action="store_true",
        help="fault injection: drop every incoming setpoint (a broken link)",
    )
    p.add_argument(
        "--inject-fault",
        action="append",
        default=None,
        metavar="link:TYPE@T:S",
        help="fault injection on the MAVLink link, from mission time T s (the first OFFBOARD entry) for "
        "S s, on the setpoints only: link:off (all dropped; the offboard-loss failsafe fires after "
        "COM_OF_LOSS_T), link:delayed (each reaches the rate loop 0.3 s late), link:intermittent "
        "(every other one dropped); repeatable, e.g. --inject-fault link:off@10:2",
    )
    p.add_argument("--no-mast-truth", action="store_true", help="send the voltages only, not the true wind")
    p.add_argument(
        "--truth-out",
        type=Path,
        default=None,
        metavar="FILE.npz",
        help="keep the vehicle's true state (50 Hz, and the wind's start: a client's mission time 0) in "
        "this file when the vehicle stops, in the PX4 simulator bridge's truth.npz format",
    )
    p.set_defaults(func=run_sim_vehicle)
    return p


def run_sim_vehicle(args: argparse.Namespace) -> int:
    """``flowdrone sim-vehicle``: run until Ctrl-C / SIGTERM (or ``--duration-s``); 0 on a clean stop."""
    from sim.mavlink_vehicle import options_from_args, serve  # the simulator, only when it runs

    cfg = load_config(args.config, args.overrides)
    options = options_from_args(args, cfg)
    asyncio.run(serve(cfg, options, duration_s=args.duration_s))
    return 0
