"""``flowdrone px4-sitl``: a PX4 SITL of the user's build, started, watched and stopped, for a ground station
or ``flowdrone fly --backend mavsdk`` on its ports (``flowdrone fly --backend px4-sitl`` starts its own).

With ``--physics flowdrone`` (the default) FlowDrone's vehicle is its simulator (the PX4 simulator bridge,
``sim.px4_sitl.bridge``) and the mission's wind starts when PX4 first enters OFFBOARD
(:class:`sim.px4_sitl.offboard_watch.OffboardWatch`): whoever flies it, its controller meets the gust at
its own mission time 0. The MAST side channel goes to ``link.mast_url``'s port + 10 x the instance."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import sys
from pathlib import Path
from typing import Any

from flowdrone_app.config.loader import ConfigError, add_config_arguments, load_config


def add_px4_sitl_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "px4-sitl",
        help="run a PX4 SITL build (FlowDrone's vehicle as its simulator, or SIH; headless) until Ctrl-C, "
        "for a ground station or --backend mavsdk",
        description=(
            "Starts PX4 SITL from your build (docs/PX4_SITL.md) in a fresh working folder, says when it has "
            "started and which ports it uses, prints PX4's warnings and errors, and stops it on Ctrl-C or "
            "SIGTERM. Fly it with: flowdrone fly --backend mavsdk --url udpin://127.0.0.1:14540+N (and, with "
            "--physics sih, --daq none)."
        ),
    )
    p.add_argument(
        "--px4-build", type=Path, default=None, metavar="DIR", help="the build (default: as fly's)"
    )
    p.add_argument("--px4-speed-factor", type=float, default=1.0, metavar="K", help="PX4_SIM_SPEED_FACTOR")
    p.add_argument("--px4-instance", type=int, default=None, metavar="N", help="0..9 (default: a free one)")
    p.add_argument(
        "--physics",
        choices=("flowdrone", "sih"),
        default="flowdrone",
        help="flowdrone (default): FlowDrone's vehicle, drag, gust and MAST as PX4's simulator, the wind "
        "keyed at PX4's first OFFBOARD; sih: PX4's built-in SIH quad-X (still air)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="--physics flowdrone: the gust's, MAST's and sensors' seed"
    )
    add_config_arguments(p)
    p.add_argument(
        "--keep-logs", type=Path, default=None, metavar="DIR", help="keep PX4's console log and ULog"
    )
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long (tests)")
    p.set_defaults(func=run_px4_sitl)
    return p


def run_px4_sitl(args: argparse.Namespace) -> int:
    from sim.px4_sitl.bridge_process import BridgeProcessError
    from sim.px4_sitl.locate import Px4BuildError
    from sim.px4_sitl.process import Px4SitlError

    bridges: list[Any] = []
    try:
        px4 = _px4_from_args(args, bridges)
    except (Px4BuildError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    try:
        asyncio.run(_serve(px4, bridges, args.duration_s))
    except (Px4SitlError, BridgeProcessError) as exc:
        print(f"px4-sitl: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _px4_from_args(args: argparse.Namespace, bridges: list[Any]) -> Any:
    """The PX4 SITL the options ask for (its bridge, with FlowDrone's physics, started before it into
    ``bridges``); ValueError or Px4BuildError names a bad option."""
    from sim.px4_sitl.locate import find_build
    from sim.px4_sitl.process import Px4Sitl, check_speed_factor

    build = find_build(args.px4_build)
    speed = check_speed_factor(args.px4_speed_factor)
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise ValueError(f"--duration-s {args.duration_s}: must be positive")
    if args.physics == "sih":
        if args.config or args.overrides or args.seed:
            raise ValueError("--config, --set, --seed: only --physics flowdrone simulates the vehicle")
        return Px4Sitl(build, speed_factor=speed, instance=args.px4_instance, keep_dir=args.keep_logs,
                       say=_say, on_line=_echo_warnings)  # fmt: skip
    from sim.px4_sitl.bridge import BridgeOptions, px4_airframe_params

    cfg = load_config(args.config, args.overrides)
    options = BridgeOptions(seed=args.seed, speed_factor=speed).validated()
    return Px4Sitl(
        build,
        speed_factor=speed,
        instance=args.px4_instance,
        keep_dir=args.keep_logs,
        say=_say,
        on_line=_echo_warnings,
        simulator="bridge",
        params=px4_airframe_params(cfg),
        before_start=lambda instance: _start_bridge(cfg, options, instance, args, bridges),
    )


def _say(text: str) -> None:
    print(f"px4-sitl: {text}", flush=True)


async def _serve(px4: Any, bridges: list[Any], duration_s: float | None) -> None:
    """Until Ctrl-C / SIGTERM, ``duration_s``, or PX4 or its bridge ending (an error then)."""
    from sim.px4_sitl.process import Px4SitlError

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(sig, stop.set)
    try:
        async with px4, contextlib.AsyncExitStack() as stack:
            fly = f"--backend mavsdk --url {px4.mavsdk_url}"
            if bridges:
                from sim.px4_sitl.offboard_watch import OffboardWatch

                bridge = bridges[0]
                await bridge.tell_px4(px4.pid)
                await stack.enter_async_context(OffboardWatch(px4.instance, bridge.key_wind))
                fly += f" --daq udp:{bridge.options.mast_url.removeprefix('udp://')}"
            else:
                fly += " --daq none"
            print(f"px4-sitl: running; Ctrl-C stops it (fly: {fly})", flush=True)
            waiters = [asyncio.ensure_future(stop.wait()), asyncio.ensure_future(px4.wait_exit())]
            waiters += [asyncio.ensure_future(b.wait_ended()) for b in bridges]  # PX4 stops with it
            await asyncio.wait(waiters, timeout=duration_s, return_when=asyncio.FIRST_COMPLETED)
            for w in waiters:
                w.cancel()
            if not px4.running:
                raise Px4SitlError(f"PX4 SITL exited by itself{px4.tail()}")
            for b in bridges:
                if not b.running:
                    raise Px4SitlError(f"the PX4 simulator bridge stopped: PX4 has no physics{b.tail()}")
    finally:
        for bridge in bridges:
            await bridge.__aexit__(None, None, None)
    kept = [*px4.kept, *(k for b in bridges for k in b.kept)]
    print(f"px4-sitl: stopped (status {px4.returncode}); kept: {', '.join(map(str, kept)) or 'nothing'}")


async def _start_bridge(
    cfg: Any, options: Any, instance: int, args: argparse.Namespace, out: list[Any]
) -> None:
    """The bridge on the instance's simulator port (before PX4 starts: PX4 connects to it)."""
    import dataclasses

    from flowdrone_app.backends.mast_link import parse_mast_url
    from sim.px4_sitl.bridge_process import BridgeProcess

    host, port = parse_mast_url(cfg.link.mast_url)
    options = dataclasses.replace(options, instance=instance, mast_url=f"udp://{host}:{port + 10 * instance}")
    bridge = BridgeProcess(cfg, options, keep_dir=args.keep_logs, say=lambda line: print(line, flush=True))
    out.append(bridge)
    await bridge.__aenter__()


def _echo_warnings(line: str) -> None:
    if line.startswith(("WARN", "ERROR")) or "Ready for takeoff" in line:
        print(f"px4: {line}", flush=True)
