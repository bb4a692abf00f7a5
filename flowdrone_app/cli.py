"""The ``flowdrone`` command line.

Exit status: 0 success; 2 bad usage or configuration (the message names the field, value and why);
1 the flight failed, left the flight envelope, or its policy was handed back by the policy monitor (the
  log written so far is kept and named).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from typing import Any
from collections.abc import Sequence
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from flowdrone_app import __version__
from flowdrone_app.app import FlightError, FlightRequest, TelemetryOptions, fly_sync
from flowdrone_app.core.controllers import AUTOPILOT_HOLD
from flowdrone_app.flight_setup import CONTROLLERS, MISSIONS, SENSOR_KERNELS
from flowdrone_app.backends.factory import BACKENDS, Px4SitlChoice
from flowdrone_app.backends.daq import DaqError
from flowdrone_app.config.loader import ConfigError, add_config_arguments, load_config
from flowdrone_app.models.policy import PolicyError
from flowdrone_app.core.faults import Fault, FaultSpecError
from flowdrone_app.sensing.calibration import CalibrationError
from flowdrone_app.sensing.sensor_card import SensorModelError
from flowdrone_app.ui.dashboard import should_show

# The paper's Table I (hardware, mean over 10 flights), for reference next to each result.
PAPER_TABLE_I = {
    "baseline": {"max_error_m": 0.780, "mse_m2": 0.057, "range_m": 0.962},
    "wind-unaware": {"max_error_m": 0.582, "mse_m2": 0.079, "range_m": 0.773},
    "wind-aware": {"max_error_m": 0.441, "mse_m2": 0.035, "range_m": 0.538},
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # exit 2 with the usage, as argparse does, named
        self.print_usage(sys.stderr)
        self.exit(2, f"flowdrone: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="flowdrone", description="Wind-aware multirotor flight with MEMS hot-wire wind sensing."
    )
    parser.add_argument("--version", action="version", version=f"flowdrone {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    fly = sub.add_parser("fly", help="fly a mission (the paper's 30 s hover-gust protocol)")
    fly.add_argument(
        "--backend",
        choices=BACKENDS,
        default="sim",
        help="sim: the bundled simulator (lockstep); mavsdk: a PX4 autopilot through MAVSDK (real time); "
        "px4-sitl: start a PX4 SITL build for the flight (FlowDrone's vehicle, gust and MAST as its "
        "simulator, or --px4-physics sih) and fly it through MAVSDK",
    )
    fly.add_argument(
        "--px4-build",
        type=Path,
        default=None,
        metavar="DIR",
        help="--backend px4-sitl: the PX4 SITL build folder (bin/px4 + etc/; default $FLOWDRONE_PX4_BUILD, "
        "else ~/PX4-Autopilot/build/px4_sitl_default). docs/PX4_SITL.md",
    )
    fly.add_argument(
        "--px4-speed-factor",
        type=float,
        default=1.0,
        metavar="K",
        help="--backend px4-sitl: PX4_SIM_SPEED_FACTOR (default 1: real time)",
    )
    fly.add_argument(
        "--px4-physics",
        choices=("flowdrone", "sih"),
        default="flowdrone",
        help="--backend px4-sitl: flowdrone (default): FlowDrone's vehicle, drag, gust and MAST as PX4's "
        "simulator (lockstep, simulator_mavlink); sih: PX4's built-in SIH quad-X (still air, --daq none)",
    )
    fly.add_argument(
        "--px4-sensor-noise",
        type=float,
        default=1.0,
        metavar="K",
        help="--backend px4-sitl with flowdrone physics: the simulated IMU, magnetometer, barometer and GPS "
        "errors times K, 0..10 (default 1: Gazebo Classic's sizes; docs/PX4_SITL.md)",
    )
    fly.add_argument(
        "--px4-gps-wander-m",
        type=float,
        default=None,
        metavar="M",
        help="--backend px4-sitl with flowdrone physics: the simulated GPS position wanders by M metres "
        "(1 sigma, horizontal; 0..5), as a receiver outdoors does (0.3: a u-blox M8/M9); default: Gazebo "
        "Classic's millimetres, the position quality of an indoor motion-capture setting",
    )
    fly.add_argument(
        "--px4-instance",
        type=int,
        default=None,
        metavar="N",
        help="--backend px4-sitl: PX4's instance, 0..9 (its ports: 14540+N, 18570+N; default: a free one)",
    )
    fly.add_argument(
        "--url",
        default=None,
        metavar="URL",
        help="--backend mavsdk: the autopilot (default link.url: udpin://0.0.0.0:14540, PX4 SITL's port; "
        "serial:///dev/ttyAMA0:921600 for a Pixhawk on the Pi's UART)",
    )
    fly.add_argument(
        "--controller",
        choices=(*CONTROLLERS, AUTOPILOT_HOLD),
        default="baseline",
        help=f"the controller under test (default baseline: the PX4 port); {AUTOPILOT_HOLD}: no offboard, "
        "PX4's own position controller holds the hover point (Hold), the reference through a real "
        "autopilot (--backend px4-sitl or mavsdk)",
    )
    fly.add_argument("--mission", choices=MISSIONS, default="hover-gust")
    fly.add_argument("--seed", type=int, default=None, help="random seed (default: sim.seed in the config)")
    fly.add_argument(
        "--gust-direction-deg", type=float, default=None, help="gust toward this heading, from +X CCW"
    )
    fly.add_argument("--log-dir", type=Path, default=Path("flight_logs"))
    fly.add_argument("--json", action="store_true", help="print one JSON object with the result")
    fly.add_argument(
        "--plot", type=Path, default=None, metavar="FILE", help="write a PNG of X, Y, Z and wind"
    )
    fly.add_argument("--realtime", action="store_true", help="fly the simulator in wall-clock time")
    fly.add_argument(
        "--no-dashboard",
        action="store_true",
        help="no live terminal dashboard (off anyway when not a terminal)",
    )
    fly.add_argument(
        "--serve",
        nargs="?",
        const="",
        default=None,
        metavar="HOST:PORT",
        help="serve live telemetry (read-only): a page, /api/status and a WebSocket at /api/stream "
        "(default 127.0.0.1:8080: this machine only; 0.0.0.0 or an interface's address lets anyone on that "
        "network read it). Requests naming another Host (DNS rebinding) and pages from other origins are "
        "refused",
    )
    fly.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="URL",
        help="with --serve, repeatable: pages from this origin, http[s]://HOST[:PORT], may read the "
        "telemetry too (e.g. a ground station's dashboard, or a DNS name or port forward of this server)",
    )
    fly.add_argument(
        "--wind-source",
        choices=("sensor", "truth"),
        default="sensor",
        help="controllers' wind: estimated from the MAST voltages, or the simulator's true wind",
    )
    fly.add_argument(
        "--daq",
        default=None,
        metavar="SPEC",
        help="sim (default with --backend sim), udp[:HOST:PORT] (default with --backend mavsdk: the MAST "
        "side channel of flowdrone sim-vehicle), mcc118[:ADDRESS] (the HAT on the Pi), "
        "replay:FILE.daq.npy, none",
    )
    fly.add_argument(
        "--inject-fault",
        action="append",
        default=[],
        metavar="TARGET:TYPE@T:S",
        help="drill, repeatable: TARGET fails as TYPE from mission time T for S seconds, as PX4's "
        "MAV_CMD_INJECT_FAILURE: mast0-4|mast|daq|policy|estimator|link|loop, off|stuck|garbage|wrong|"
        "slow|delayed|intermittent (daq also overrun); e.g. mast2:stuck@12:5, policy:off@14:2; "
        "loop:slow@T:S (or stall@T:S) blocks the control loop (the watchdog must stop offboard; real time "
        "only: --realtime or a MAVLink backend). A drill that cannot fire (after the mission's end, a "
        "target the controller lacks) is refused. docs/RELIABILITY.md",
    )
    fly.add_argument(
        "--policy",
        type=Path,
        default=None,
        metavar="DIR",
        help="residual policy directory (default: the shipped policies/<controller>)",
    )
    fly.add_argument(
        "--sensor-model",
        type=Path,
        default=None,
        metavar="DIR",
        help="sensor model directory (default: the shipped policies/sensor/mast_unit1)",
    )
    fly.add_argument(
        "--sensor-kernel",
        choices=SENSOR_KERNELS,
        default="auto",
        help="the sensor network's per-tick path: the compiled kernel where it is built (auto), or numpy "
        "only, to rule the kernel out (default: auto; the flight summary says which ran)",
    )
    add_config_arguments(fly)
    fly.set_defaults(func=_cmd_fly)

    train = sub.add_parser("train", help="train a residual policy in the simulator (PPO by default)")
    train.add_argument(
        "--controller",
        choices=("wind-aware", "wind-unaware", "wind-aware-x"),
        required=True,
        help="wind-aware-x: the paper's +X-only policy; wind-aware: gusts from any direction",
    )
    train.add_argument(
        "--recipe",
        default="ppo-fast",
        help="ppo-fast (default: ~4 min on 2 cores, ~7 beside another job; docs/TRAINING.md), ppo-smoke "
        "(a short check), paper-sac (the paper's SAC: days)",
    )
    train.add_argument("--steps", type=int, default=None, help="environment steps (default: the recipe's)")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="DIR",
        help="run directory: checkpoint (rerun to resume), policy, card, learning curve",
    )
    train.set_defaults(func=_cmd_train)

    from flowdrone_app.sensor_cli import add_sensor_parser

    add_sensor_parser(sub)

    from flowdrone_app.campaign.cli import add_campaign_parsers

    add_campaign_parsers(sub)

    from sim.vehicle_cli import add_sim_vehicle_parser

    add_sim_vehicle_parser(sub)

    from sim.px4_sitl.cli import add_px4_sitl_parser

    add_px4_sitl_parser(sub)

    check = sub.add_parser(
        "check", help="check this installation for a job: simulator, vehicle (MAVSDK, MCC118) or training"
    )
    check.add_argument(
        "--for",
        dest="role",
        choices=("sim", "vehicle", "training", "px4-sitl", "all"),
        default="sim",
        help="the job whose needs decide the exit status (default: sim, the README's main job; px4-sitl: "
        "flying a PX4 SITL build, --backend px4-sitl)",
    )
    check.add_argument(
        "--px4-build",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --for px4-sitl: the PX4 SITL build to check (default $FLOWDRONE_PX4_BUILD, else "
        "~/PX4-Autopilot/build/px4_sitl_default)",
    )
    check.add_argument("--sensor-model", type=Path, default=None, metavar="DIR", help="the model to check")
    check.add_argument("--json", action="store_true", help="print the checks as JSON")
    check.set_defaults(func=_cmd_check)
    return parser


def _cmd_check(args: argparse.Namespace) -> int:
    from flowdrone_app.install_check import failures, run_checks

    checks = run_checks(
        args.sensor_model,
        with_torch=args.role in ("training", "all"),
        px4_build=args.px4_build,
        with_px4=args.role in ("px4-sitl", "all") or args.px4_build is not None,
    )
    failed = failures(checks, args.role)
    if args.json:
        doc = {"role": args.role, "ok": not failed, "checks": [c.as_dict() for c in checks]}
        print(json.dumps(doc, indent=2))
        return 1 if failed else 0
    console = Console(highlight=False)
    table = Table(title=f"flowdrone check: ready for {args.role}?")
    for col in ("check", "status", "needed for", "detail"):
        table.add_column(col, overflow="fold")
    style = {"ok": "green", "warn": "yellow", "fail": "bold red"}
    for c in checks:
        table.add_row(
            c.name, f"[{style[c.status]}]{c.status}[/]", ", ".join(sorted(c.roles)), escape(c.detail)
        )
    console.print(table)
    if failed:
        console.print(f"[bold red]not ready for {args.role}:[/] {', '.join(c.name for c in failed)}")
        return 1
    console.print(f"[green]ready for {args.role}[/]")
    return 0


def _pace(ratio: float) -> str:
    return f"{ratio:.0f}x" if ratio >= 10 else f"{ratio:.1f}x"


def _estimate_line(truth: dict | None, console: Console) -> None:
    if truth is not None:
        rms = ", ".join(f"{v:.3f}" for v in truth["estimate_error_rms_enu_m"])
        console.print(
            f"[dim]the controller saw the autopilot's estimate; against the simulator's truth it was off by "
            f"RMS {rms} m (E, N, U), at most {truth['estimate_error_max_m']:.3f} m[/dim]"
        )


_METRIC_ROWS = (
    ("max error (m)", "max_error_m"),
    ("  from the gust's onset (m)", "gust_max_error_m"),
    ("  start-up, before it (m)", "startup_max_error_m"),
    ("MSE (m²)", "mse_m2"),
    ("range (m)", "range_m"),
)


def _metric_cell(metrics: dict[str, Any], key: str) -> str:
    v = metrics.get(key)
    return "-" if v is None else f"{v:.3f}"


def _metrics_table(result: dict, console: Console) -> None:
    m = result["metrics"]
    paper = PAPER_TABLE_I.get(result["controller"])
    table = Table(
        title=f"{result['mission']} | {result['controller']} | {result['backend']} | seed {result['seed']}",
        caption=f"metrics on the {result['metrics_axis']} trajectory over {result['sim_time_s']:.1f} s"
        + (
            "; 'this flight': the autopilot's estimate (what the controller saw), not an external truth"
            if result.get("metrics_source") == "estimate" and not result.get("truth")
            else ""
        )
        + (
            "; the PX4 port with PX4 v1.15's velocity-loop semantics: the paper's port applied the gains "
            "as newtons (--set controller.profile=paper; docs/CALIBRATION.md)"
            if paper and result.get("controller_profile") == "px4"
            else ""
        ),
    )
    truth = result.get("truth")
    table.add_column("metric")
    table.add_column("this flight" if truth is None else "as the controller saw it", justify="right")
    if truth is not None:
        table.add_column("true (simulator)", justify="right")
    if paper:
        table.add_column("paper, hardware (mean of 10)", justify="right")
    for label, key in _METRIC_ROWS:
        row = [label, _metric_cell(m, key)]
        if truth is not None:
            row.append(_metric_cell(truth["metrics"], key))
        if paper:
            row.append(_metric_cell(paper, key))
        table.add_row(*row)
    console.print(table)
    _estimate_line(truth, console)
    loop = result["loop"]
    console.print(
        f"[dim]{loop['ticks']} ticks, {result['sim_time_s']:.1f} s flown in "
        f"{result['wall_time_s']:.2f} s wall "
        f"({_pace(result['sim_time_s'] / max(result['wall_time_s'], 1e-9))} real time, set-up included); "
        f"tick compute p99 {loop['compute_us_p99']:.0f} us; overruns {loop['overruns']}[/dim]"
    )
    sensing = result.get("sensing")
    if sensing:
        reasons = ", ".join(f"{k} x{v}" for k, v in sensing["invalid_reasons"].items()) or "none"
        console.print(
            f"[dim]wind: {result.get('wind_source', 'sensor')} via the MAST pipeline "
            f"({sensing.get('sensor_kernel', '?')}), "
            f"{sensing['samples']} samples "
            f"at 1 kHz; invalid ticks {sensing['invalid_ticks']} ({reasons}); "
            f"physical-inversion samples {sensing['physical_fallback_samples']}[/dim]"
        )
        link = sensing.get("link")  # a DAQ behind a network link (the MAST link, docs/MAST_LINK.md)
        if link:
            odd = link["conflicts"] or link["foreign"] or link["rejected_jumps"] or link["resyncs"]
            console.print(
                f"[{'yellow' if odd else 'dim'}]MAST link: {link['received']} packets; lost {link['lost']}, "
                f"late {link['late']}, bad {link['bad']}, rejected jumps {link['rejected_jumps']}, "
                f"resyncs {link['resyncs']}, foreign {link['foreign']}, conflicts {link['conflicts']}[/]"
            )
    _print_faults(result, console)
    for name, st in (result.get("storage") or {}).items():
        if st and st.get("ok") is False:
            console.print(
                f"[bold red]{name.replace('_', ' ')} lost from t = {st.get('logging_stopped_at_t_s')} s: "
                f"{st.get('reason')}; {st.get('rows_written')} rows kept, {st.get('rows_lost')} lost[/]"
            )
    widened = (result.get("envelope") or {}).get("widened") or []
    if widened:
        console.print(
            f"[bold yellow]WARNING: flight envelope limits set wider than their defaults (less protection): "
            f"{'; '.join(widened)}[/]"
        )
    console.print(f"flight log: {result['log_path']}")
    if not result.get("success", True):
        console.print(f"[bold red]FLIGHT NOT A SUCCESS: {result['outcome']}[/]")


def _print_faults(result: dict, console: Console) -> None:
    """What each injected fault did; one that never fired is said to prove nothing."""
    for f in result.get("faults") or []:
        when = "never active" if f["first_active_t_s"] is None else f"from t = {f['first_active_t_s']:.2f} s"
        if f["first_active_t_s"] is None or not f["effects"]:
            console.print(
                f"[bold red]injected fault {f['fault']}: {when}, {f['effects']} effects: the drill never "
                "fired and proves nothing[/]"
            )
        else:
            console.print(f"[yellow]injected fault {f['fault']}: {when}, {f['effects']} effects[/]")


def _serve_address(text: str | None) -> tuple[str, int] | None:
    if text is None:
        return None
    from flowdrone_app.ui.server import parse_host_port

    try:
        return parse_host_port(text or None)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _allowed_origins(serve: str | None, values: Sequence[str]) -> tuple[str, ...]:
    """``--allow-origin`` values, checked and normalized (a bad one, or one without --serve, exits 2)."""
    if values and serve is None:
        raise ConfigError(f"--allow-origin {values[0]!r}: only with --serve (nothing is served)")
    from flowdrone_app.ui.server import parse_origin

    try:
        return tuple(parse_origin(v) for v in values)
    except ValueError as exc:
        raise ConfigError(f"--allow-origin {exc}") from None


def _parse_faults(texts: list[str]) -> tuple[Fault, ...]:
    try:
        return tuple(Fault.parse(t) for t in texts)
    except FaultSpecError as exc:
        raise ConfigError(str(exc)) from None


def _px4_choice(args: argparse.Namespace) -> Px4SitlChoice | None:
    """The ``--px4-*`` options, checked; only ``--backend px4-sitl`` takes them."""
    given = [
        name
        for name, value, default in (
            ("--px4-build", args.px4_build, None),
            ("--px4-speed-factor", args.px4_speed_factor, 1.0),
            ("--px4-instance", args.px4_instance, None),
            ("--px4-physics", args.px4_physics, "flowdrone"),
            ("--px4-sensor-noise", args.px4_sensor_noise, 1.0),
            ("--px4-gps-wander-m", args.px4_gps_wander_m, None),
        )
        if value != default
    ]
    if args.backend != "px4-sitl":
        if given:
            raise ConfigError(f"{', '.join(given)}: only --backend px4-sitl starts a PX4 SITL")
        return None
    from sim.px4_sitl.process import MAX_INSTANCES, check_speed_factor

    try:
        speed = check_speed_factor(args.px4_speed_factor)
    except ValueError as exc:
        raise ConfigError(f"--px4-speed-factor: {exc}") from None
    if args.px4_instance is not None and not 0 <= args.px4_instance < MAX_INSTANCES:
        raise ConfigError(f"--px4-instance {args.px4_instance}: must be 0..{MAX_INSTANCES - 1}")
    from sim.px4_sitl.locate import Px4BuildError, find_build

    try:
        find_build(args.px4_build)  # before anything is written: say now that there is no build
    except Px4BuildError as exc:
        raise ConfigError(str(exc)) from None
    from sim.px4_sitl.sensors import SensorErrors

    try:
        SensorErrors().scaled(args.px4_sensor_noise)
    except ValueError as exc:
        raise ConfigError(f"--px4-sensor-noise: {exc}") from None
    if args.px4_gps_wander_m is not None:
        try:
            SensorErrors().with_gps_wander(args.px4_gps_wander_m)
        except ValueError as exc:
            raise ConfigError(f"--px4-gps-wander-m: {exc}") from None
    if args.px4_physics == "sih" and (args.px4_sensor_noise != 1.0 or args.px4_gps_wander_m is not None):
        raise ConfigError(
            "--px4-sensor-noise, --px4-gps-wander-m: only --px4-physics flowdrone simulates the sensors "
            "(SIH has its own)"
        )
    return Px4SitlChoice(
        build_dir=args.px4_build,
        speed_factor=speed,
        instance=args.px4_instance,
        physics=args.px4_physics,
        sensor_noise=args.px4_sensor_noise,
        gps_wander_m=args.px4_gps_wander_m,
    )


def _check_link_options(args: argparse.Namespace) -> None:
    if args.controller == AUTOPILOT_HOLD and args.backend == "sim":
        raise ConfigError(
            f"--controller {AUTOPILOT_HOLD}: PX4's own position controller flies only in PX4 (--backend "
            "px4-sitl, or mavsdk); the lockstep simulator's reference is --controller baseline (its port)"
        )
    if args.wind_source == "truth" and args.backend != "sim" and not (args.daq or "udp").startswith("udp"):
        raise ConfigError(
            "--wind-source truth needs a simulator: --backend sim, or --backend mavsdk with the MAST side "
            "channel of flowdrone sim-vehicle (--daq udp)"
        )
    if args.url is not None:
        if args.backend != "mavsdk":
            raise ConfigError(f"--url {args.url!r}: only --backend mavsdk connects to a URL")
        from flowdrone_app.backends.mavsdk_vehicle import check_url

        try:
            check_url(args.url)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None


def _show_progress() -> None:
    """The real-time backends' progress (PX4 starting, waiting for health, arming, takeoff, offboard) on
    stderr as it happens, one plain line each (a pipe or a CI log reads it as well as a terminal): a
    flight through an autopilot takes a minute before its mission starts."""
    import logging

    class _Stderr(logging.StreamHandler):  # type: ignore[type-arg]
        """sys.stderr as it is at each line: the dashboard's live display redirects it while it runs, and
        a line then prints above the display instead of through it."""

        @property  # type: ignore[override]
        def stream(self):
            return sys.stderr

        @stream.setter
        def stream(self, _value) -> None:
            pass

    handler = _Stderr()
    handler.setFormatter(logging.Formatter("flowdrone: %(message)s"))
    handler.set_name("flowdrone-progress")
    for name in ("flowdrone_app.backends.mavsdk_vehicle", "sim.px4_sitl"):
        logger = logging.getLogger(name)
        logger.setLevel(logging.INFO)
        if not any(h.get_name() == "flowdrone-progress" for h in logger.handlers):
            logger.addHandler(handler)


def _cmd_fly(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.gust_direction_deg is not None:
        overrides.append(f"mission.direction_deg={args.gust_direction_deg}")
    cfg = load_config(args.config, overrides)
    seed = cfg.sim.seed if args.seed is None else args.seed
    if not 0 <= seed <= 2**63 - 1:  # sim.seed's range
        raise ConfigError(f"--seed {seed}: must be in [0, 2**63 - 1]")
    req = FlightRequest(
        backend=args.backend,
        controller=args.controller,
        mission=args.mission,
        seed=seed,
        log_dir=args.log_dir,
        realtime=args.realtime,
        wind_source=args.wind_source,
        daq=args.daq,
        sensor_model=args.sensor_model,
        sensor_kernel=args.sensor_kernel,
        policy=args.policy,
        url=args.url,
        faults=_parse_faults(args.inject_fault),
    )
    _check_link_options(args)
    req = dataclasses.replace(req, px4=_px4_choice(args))
    console = Console(stderr=args.json)
    if args.backend != "sim":
        _show_progress()
    telemetry = TelemetryOptions(
        dashboard=console if should_show(console, args.no_dashboard) else None,
        serve=_serve_address(args.serve),
        allow_origins=_allowed_origins(args.serve, args.allow_origin),
        on_serving=lambda url: console.print(f"live telemetry: {url} (read-only)"),
    )
    try:
        result = fly_sync(req, cfg, telemetry)
    except FlightError as exc:
        if args.json:  # a script reading the JSON learns of the abort too
            print(json.dumps({"success": False, "outcome": f"aborted: {exc}", "log_path": str(exc.log_path)}))
        raise
    out = result.as_dict()
    out["wind_source"] = req.wind_source
    out["controller_profile"] = cfg.controller.profile
    if args.plot is not None:
        from flowdrone_app.plotting import plot_flight
        from flowdrone_app.runtime.flight_log import read_log

        plot_flight(
            read_log(result.log_path), args.plot, title=f"{req.mission}, {req.controller}, seed {seed}"
        )
        out["plot_path"] = str(args.plot)
    if args.json:
        print(json.dumps(out))
    else:
        _metrics_table(out, console)
        if args.plot is not None:
            console.print(f"plot: {args.plot}")
    return 0 if result.success else 1


def _cmd_train(args: argparse.Namespace) -> int:
    from sim.training.run import RECIPES, train

    if args.recipe not in RECIPES:
        raise ConfigError(f"--recipe {args.recipe!r}: unknown; known: {', '.join(RECIPES)}")
    if args.steps is not None and args.steps <= 0:
        raise ConfigError(f"--steps {args.steps}: must be positive")
    try:
        card = train(args.controller, args.out, recipe_name=args.recipe, steps=args.steps, seed=args.seed)
    except ValueError as exc:  # e.g. a checkpoint in --out from another run
        raise ConfigError(str(exc)) from None
    ev = card.get("final_eval", {})
    Console().print(
        f"trained {args.controller} ({card['recipe']['name']}, seed {args.seed}): "
        f"{card['env_steps']:,} steps in {card['train_wall_s']:.0f} s; evaluation mean distance "
        f"{ev.get('eval_mean_dist_m', float('nan')):.3f} m, "
        f"max in the gust {ev.get('eval_gust_max_m', float('nan')):.3f} m\n"
        f"policy: {args.out}/policy.npz, card: {args.out}/card.json, "
        f"curve: {args.out}/learning_curve.png"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    err = Console(stderr=True, highlight=False)
    try:
        return int(args.func(args))
    except (ConfigError, CalibrationError, SensorModelError, DaqError, PolicyError) as exc:
        err.print(f"flowdrone: error: {exc}", markup=False, soft_wrap=True)
        return 2
    except FlightError as exc:
        err.print(
            f"flowdrone: {exc}\nflowdrone: the flight log so far is kept: {exc.log_path}",
            markup=False,
            soft_wrap=True,
        )
        return 1
    except KeyboardInterrupt:
        err.print("flowdrone: interrupted; the flight log so far is kept", markup=False)
        return 130


if __name__ == "__main__":
    sys.exit(main())
