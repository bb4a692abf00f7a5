"""``flowdrone px4-sitl``: a PX4 SITL of the user's build, started, watched and stopped, for a ground station
or ``flowdrone fly --backend mavsdk`` on its ports (``flowdrone fly --backend px4-sitl`` starts its own)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import sys
from pathlib import Path
from typing import Any

from flowdrone_app.config.loader import ConfigError


def add_px4_sitl_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "px4-sitl",
        help="run a PX4 SITL build (SIH quad-X, headless) until Ctrl-C, for a ground station or "
        "--backend mavsdk",
        description=(
            "Starts PX4 SITL from your build (docs/PX4_SITL.md) in a fresh working folder, says when it has "
            "started and which ports it uses, prints PX4's warnings and errors, and stops it on Ctrl-C or "
            "SIGTERM. Fly it with: flowdrone fly --backend mavsdk --url udpin://127.0.0.1:14540+N --daq none."
        ),
    )
    p.add_argument(
        "--px4-build", type=Path, default=None, metavar="DIR", help="the build (default: as fly's)"
    )
    p.add_argument("--px4-speed-factor", type=float, default=1.0, metavar="K", help="PX4_SIM_SPEED_FACTOR")
    p.add_argument("--px4-instance", type=int, default=None, metavar="N", help="0..9 (default: a free one)")
    p.add_argument(
        "--keep-logs", type=Path, default=None, metavar="DIR", help="keep PX4's console log and ULog"
    )
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (tests)")
    p.set_defaults(func=run_px4_sitl)
    return p


def run_px4_sitl(args: argparse.Namespace) -> int:
    from sim.px4_sitl.build import Px4BuildError, find_build
    from sim.px4_sitl.process import Px4Sitl, Px4SitlError, check_speed_factor

    try:
        build = find_build(args.px4_build)
        speed = check_speed_factor(args.px4_speed_factor)
        if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
            raise ValueError(f"--duration-s {args.duration_s}: must be positive")
        px4 = Px4Sitl(
            build,
            speed_factor=speed,
            instance=args.px4_instance,
            keep_dir=args.keep_logs,
            say=lambda text: print(f"px4-sitl: {text}", flush=True),
            on_line=_echo_warnings,
        )
    except (Px4BuildError, ValueError) as exc:
        raise ConfigError(str(exc)) from None

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, stop.set)
        async with px4:
            print(
                f"px4-sitl: running; Ctrl-C stops it (fly: --backend mavsdk --url {px4.mavsdk_url})",
                flush=True,
            )
            waiters = [asyncio.ensure_future(stop.wait()), asyncio.ensure_future(px4.wait_exit())]
            await asyncio.wait(waiters, timeout=args.duration_s, return_when=asyncio.FIRST_COMPLETED)
            for w in waiters:
                w.cancel()
            if not px4.running:
                raise Px4SitlError(f"PX4 SITL exited by itself{px4.tail()}")
        print(
            f"px4-sitl: stopped (status {px4.returncode}); kept: {', '.join(map(str, px4.kept)) or 'nothing'}"
        )

    try:
        asyncio.run(run())
    except Px4SitlError as exc:
        print(f"px4-sitl: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _echo_warnings(line: str) -> None:
    if line.startswith(("WARN", "ERROR")) or "Ready for takeoff" in line:
        print(f"px4: {line}", flush=True)
