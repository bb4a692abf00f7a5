"""Fly one flight: its parts (:mod:`flowdrone_app.flight_setup`) checked before anything is written, the
flight log opened, the vehicle, the DAQ and the live telemetry brought up, the mission flown, and one
ending for every outcome: telemetry ended, the DAQ recording and the flight log closed with the result or
the reason the flight was aborted."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from rich.console import Console

from flowdrone_app.backends.factory import Px4SitlChoice, make_vehicle
from flowdrone_app.backends.vehicle import VehicleBackend
from flowdrone_app.config.builders import build_envelope, command_limits
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.controllers import AUTOPILOT_HOLD, FlightController
from flowdrone_app.core.faults import Fault, faults_for
from flowdrone_app.core.metrics import truth_comparison
from flowdrone_app.flight_setup import (
    build_controller,
    build_mission,
    build_sensing,
    check_daq,
    check_faults,
    fault_injector,
    fit_controller,
    load_sensor_models,
    telemetry_hook,
)
from flowdrone_app.runtime.clock import AutopilotClock, Clock, VirtualClock, WallClock
from flowdrone_app.runtime.fault_injection import FaultInjector
from flowdrone_app.runtime.flight import FlightResult, LoopFault, run_flight
from flowdrone_app.runtime.flight_log import FlightLog
from flowdrone_app.runtime.sensing import SensingPipeline
from flowdrone_app.runtime.telemetry_hub import TelemetryHub
from flowdrone_app.sensing.estimator import SpeedAngleModel
from missions.hover_gust import HoverGustMission

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TelemetryOptions:
    """Who watches the flight live: the terminal dashboard, the web server (read-only), or both."""

    dashboard: Console | None = None  # draw the dashboard on this console
    serve: tuple[str, int] | None = None  # (host, port) of the live telemetry server
    allow_origins: tuple[str, ...] = ()  # origins besides the server's own whose pages may read it
    on_serving: Callable[[str], None] | None = None  # told the server's URL once it listens
    dashboard_hz: float = 5.0  # an operator reads a few updates a second; each frame costs ~4 ms here

    @property
    def any(self) -> bool:
        return self.dashboard is not None or self.serve is not None


class FlightError(RuntimeError):
    """The flight was aborted; ``log_path`` holds every tick recorded before it."""

    def __init__(self, message: str, log_path: Path) -> None:
        super().__init__(message)
        self.log_path = log_path


def _root_cause(exc: BaseException) -> BaseException:
    while isinstance(exc, BaseExceptionGroup) and exc.exceptions:
        exc = exc.exceptions[0]
    return exc


@dataclass(frozen=True)
class FlightRequest:
    backend: str = "sim"
    controller: str = "baseline"
    mission: str = "hover-gust"
    seed: int = 0
    log_dir: Path = Path("flight_logs")
    realtime: bool = False
    wind_source: str = "sensor"  # "sensor": from the MAST voltages; "truth": the simulator's wind
    daq: str | None = None  # None: "sim" with the sim backend
    sensor_model: Path | None = None  # None: the shipped model (policies/sensor/mast_unit1)
    sensor_kernel: str = "auto"  # "auto": the compiled kernel where it is built; "numpy": numpy only
    policy: Path | None = None  # None: the shipped policy of the residual controller
    url: str | None = None  # --backend mavsdk: the autopilot's MAVSDK URL (None: link.url)
    fault: LoopFault | None = None  # the control loop's stall drill (also loop:slow in ``faults``)
    faults: tuple[Fault, ...] = ()  # faults injected on purpose (drills): --inject-fault TARGET:TYPE@T:S
    px4: Px4SitlChoice | None = None  # --backend px4-sitl: the build, speed factor and instance

    @property
    def daq_spec(self) -> str:
        """The DAQ flown: ``daq``, or by default the synthetic MAST in the simulator; over MAVSDK, the MAST
        side channel of ``flowdrone sim-vehicle`` (``udp``: nothing arriving there makes the wind invalid,
        visibly, and the wind-aware controller fall back), and of PX4 SITL's simulator bridge; PX4's SIH
        has no wind and no MAST: none.
        On the Pi with the real MAST: ``--daq mcc118``."""
        if self.daq is not None:
            return self.daq
        if self.backend == "px4-sitl" and (self.px4 or Px4SitlChoice()).physics == "sih":
            return "none"
        return "sim" if self.backend == "sim" else "udp"


@dataclass
class _Prepared:
    """What a flight needs, loaded and checked before anything is flown or written."""

    mission: HoverGustMission
    controller: FlightController
    models: tuple[SpeedAngleModel, SpeedAngleModel | None] | None
    clock: Clock
    loop_fault: LoopFault | None
    injector: FaultInjector | None


def _prepare(req: FlightRequest, cfg: FlowdroneConfig) -> _Prepared:
    """Every input checked (faults, policy, sensor model, replay file): bad input raises here, with
    nothing written yet."""
    mission = build_mission(req.mission, cfg)
    loop_fault = check_faults(
        req.faults,
        req.fault,
        req.backend,
        req.daq_spec,
        mission_s=mission.duration_s,
        controller=req.controller,
        virtual_clock=req.backend == "sim" and not req.realtime,
    )
    controller = build_controller(req.controller, cfg, req.policy)
    needs_model = req.wind_source == "sensor" and req.daq_spec != "none"
    models = load_sensor_models(req.sensor_model, req.sensor_kernel) if needs_model else None
    check_daq(req.daq_spec, req.backend, cfg)
    clock = _clock(req, cfg)
    injector = fault_injector(req.faults, req.seed, mission)
    fit_controller(controller, clock, injector)
    return _Prepared(mission, controller, models, clock, loop_fault, injector)


def _clock(req: FlightRequest, cfg: FlowdroneConfig) -> Clock:
    """Virtual time for the lockstep simulator; the autopilot's time for PX4 SITL (which may run faster
    than real time) and where ``link.follow_autopilot_time`` asks; the wall's otherwise."""
    if req.backend == "sim":
        return WallClock() if req.realtime else VirtualClock()
    if req.backend == "px4-sitl":
        return AutopilotClock(rate_hint=(req.px4 or Px4SitlChoice()).speed_factor)
    return AutopilotClock() if cfg.link.follow_autopilot_time else WallClock()


def _open_log(req: FlightRequest, cfg: FlowdroneConfig) -> FlightLog:
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return FlightLog.create(
        req.log_dir,
        f"{stamp}_{req.mission}_{req.controller}_{req.backend}_s{req.seed}",
        {
            "mission": req.mission,
            "controller": req.controller,
            "backend": req.backend,
            "seed": req.seed,
            "wind_source": req.wind_source,
            "daq": req.daq_spec,
            "url": (req.url or cfg.link.url) if req.backend == "mavsdk" else None,
            "px4_sitl": _px4_info(req) if req.backend == "px4-sitl" else None,
            "faults": [f.text for f in req.faults],
            "started_utc": stamp,
            "config": cfg.model_dump(mode="json"),
        },
    )


def _px4_info(req: FlightRequest) -> dict[str, object]:
    choice = req.px4 or Px4SitlChoice()
    return {
        "build_dir": None if choice.build_dir is None else str(choice.build_dir),
        "speed_factor": choice.speed_factor,
        "instance": choice.instance,
        "physics": choice.physics,
        "sensor_noise": choice.sensor_noise if choice.physics == "flowdrone" else None,
        "gps_wander_m": choice.gps_wander_m if choice.physics == "flowdrone" else None,
    }


def _judge_on_truth(
    vehicle: VehicleBackend | None, result: FlightResult, mission: HoverGustMission
) -> dict[str, object] | None:
    """Where the vehicle reports its true state after the flight (PX4 SITL on FlowDrone's simulator):
    the metrics from the truth, and the estimate's error against it."""
    truth_record = getattr(vehicle, "truth_record", None)
    record = truth_record() if truth_record is not None else None
    if record is None or result.trajectory is None:
        return None
    t_s, pos, mission_t0_s = record
    tick_t, tick_pos = result.trajectory
    try:
        judged = truth_comparison(
            t_s,
            pos,
            mission_t0_s,
            tick_t,
            tick_pos,
            mission.setpoint_enu_m,
            mission.gust_axis_enu,
            mission.config.calm_time_s,
        )
    except ValueError as exc:
        log.warning("the flight could not be judged on the truth: %s", exc)
        return None
    return {"source": getattr(vehicle, "truth_source", "simulator"), **judged.as_dict()}


def _keep_truth(vehicle: VehicleBackend | None, result: FlightResult, flight_log: FlightLog) -> None:
    """The true state beside the log (``<log>.truth.npz``) where the vehicle keeps one itself (the
    lockstep simulator under an estimate model); the PX4 bridge keeps its own in ``<log>.px4/``."""
    keep = getattr(vehicle, "keep_truth", None)
    if keep is None or result.truth is None:
        return
    path = flight_log.csv_path.with_suffix(".truth.npz")
    try:
        kept = keep(path)
    except OSError as exc:
        log.warning("the true state could not be kept in %s: %s", path, exc)
        return
    if kept is not None:
        result.truth["kept"] = str(kept)


def _storage(flight_log: FlightLog, sensing: SensingPipeline | None) -> dict[str, object]:
    recorder = sensing.recorder if sensing is not None else None
    return {
        "flight_log": flight_log.storage,
        "daq_recording": recorder.storage if recorder is not None else None,
    }


async def fly(
    req: FlightRequest, cfg: FlowdroneConfig, telemetry: TelemetryOptions | None = None
) -> FlightResult:
    """Fly one mission and return its result; the flight log is written as it goes. ``telemetry``:
    the live dashboard and web server, fed one snapshot per control tick."""
    t0 = time.perf_counter()
    prep = _prepare(req, cfg)
    mission, clock = prep.mission, prep.clock
    rng = np.random.default_rng(np.random.SeedSequence(req.seed))
    if telemetry is not None and telemetry.serve is not None:  # a port in use: refused before any file
        _check_port_free(*telemetry.serve)
    flight_log = _open_log(req, cfg)
    vehicle_rng, daq_rng = rng.spawn(2)
    telemetry = telemetry or TelemetryOptions()
    hub = TelemetryHub() if telemetry.any else None
    vehicle: VehicleBackend | None = None
    sensing: SensingPipeline | None = None
    dashboard: asyncio.Task[None] | None = None
    result: FlightResult | None = None
    error: str | None = None  # why the flight was aborted
    try:
        async with contextlib.AsyncExitStack() as stack:
            if hub is not None and telemetry.serve is not None:  # a port in use fails before any flying
                info = {"log_path": str(flight_log.csv_path), "seed": req.seed}
                await _start_server(stack, hub, telemetry, info)
            vehicle = await stack.enter_async_context(
                make_vehicle(
                    req.backend,
                    cfg,
                    mission,
                    clock,
                    vehicle_rng,
                    url=req.url,
                    faults=faults_for(req.faults, "link"),
                    px4=dataclasses.replace(
                        req.px4 or Px4SitlChoice(),
                        keep_dir=flight_log.csv_path.with_suffix(".px4"),
                        seed=req.seed,
                    ),
                    autopilot_holds=req.controller == AUTOPILOT_HOLD,
                )
            )
            autopilot_time = getattr(vehicle, "autopilot_time", None)
            if isinstance(clock, AutopilotClock) and autopilot_time is not None:
                clock.follow(autopilot_time)
            built = build_sensing(
                req.daq_spec, cfg, prep.models, vehicle, clock, daq_rng, flight_log, prep.injector
            )
            if built is not None:
                daq, sensing = built
                await stack.enter_async_context(daq)
            on_tick = None
            if hub is not None:
                on_tick = telemetry_hook(req.controller, cfg, mission, clock, hub, vehicle, sensing)
                dashboard = _start_dashboard(hub, telemetry)
            result = await run_flight(
                vehicle=vehicle,
                controller=prep.controller,
                mission=mission,
                clock=clock,
                log=flight_log,
                rate_hz=cfg.sim.control_rate_hz,
                limits=command_limits(cfg),
                seed=req.seed,
                sensing=sensing,
                stall_margin_s=cfg.link.stall_margin_s,
                fault=prep.loop_fault,
                on_tick=on_tick,
                envelope=build_envelope(cfg),
                injector=prep.injector,
            )
        result.wall_time_s = time.perf_counter() - t0
        result.vehicle_events = list(getattr(vehicle, "events", []))  # with what leaving the vehicle did
        result.truth = _judge_on_truth(vehicle, result, mission)
        _keep_truth(vehicle, result, flight_log)
        return result
    except (KeyboardInterrupt, asyncio.CancelledError):
        error = "interrupted (Ctrl-C)"
        raise
    except Exception as exc:
        cause = _root_cause(exc)
        error = f"{type(cause).__name__}: {cause}"
        if isinstance(cause, ConfigError):  # bad usage found on the way (a port in use): exit 2, not 1
            raise cause from exc
        raise FlightError(f"flight aborted: {error}", flight_log.csv_path) from exc
    finally:  # the one ending, whatever the outcome
        await _end_telemetry(hub, dashboard)
        if sensing is not None:
            sensing.close()
        storage = _storage(flight_log, sensing)
        if result is not None and error is None:
            result.storage = storage
            flight_log.close(result.as_dict())
            result.storage["flight_log"] = flight_log.storage  # after the last rows and the sidecar
        else:
            vehicle_events = list(getattr(vehicle, "events", []))
            flight_log.close(
                {"aborted": True, "error": error, "vehicle_events": vehicle_events, "storage": storage}
            )


def _check_port_free(host: str, port: int) -> None:
    """:class:`ConfigError` when ``--serve``'s address cannot be listened on (checked by binding it once,
    before the flight writes anything; the server binds it again when it starts)."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        for family, kind, proto, _, addr in infos[:1]:
            with socket.socket(family, kind, proto) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(addr)
    except OSError as exc:
        raise ConfigError(f"--serve {host}:{port}: cannot listen there: {exc.strerror or exc}") from None


async def _start_server(
    stack: contextlib.AsyncExitStack, hub: TelemetryHub, telemetry: TelemetryOptions, info: dict[str, object]
) -> None:
    from flowdrone_app.ui.server import serve

    assert telemetry.serve is not None
    host, port = telemetry.serve
    try:
        server = await stack.enter_async_context(
            serve(hub, host, port, flight_info=info, allowed_origins=telemetry.allow_origins)
        )
    except OSError as exc:
        raise ConfigError(f"--serve {host}:{port}: cannot listen there: {exc.strerror or exc}") from None
    if telemetry.on_serving is not None:
        telemetry.on_serving(server.url)


def _start_dashboard(hub: TelemetryHub, telemetry: TelemetryOptions) -> asyncio.Task[None] | None:
    if telemetry.dashboard is None:
        return None
    from flowdrone_app.ui.dashboard import run_dashboard

    return asyncio.create_task(run_dashboard(hub, telemetry.dashboard, refresh_hz=telemetry.dashboard_hz))


async def _end_telemetry(hub: TelemetryHub | None, dashboard: asyncio.Task[None] | None) -> None:
    """The flight is over: the dashboard draws its last frame and stops, stream clients are told. A
    dashboard failing here is reported, not raised: watching a flight never decides how it ended."""
    if hub is not None:
        hub.close()
    if dashboard is not None and not dashboard.done():
        try:
            await asyncio.wait_for(dashboard, 2.0)
        except (TimeoutError, asyncio.CancelledError):
            dashboard.cancel()
        except Exception as exc:
            log.warning("the dashboard failed at the end of the flight: %s: %s", type(exc).__name__, exc)


def fly_sync(
    req: FlightRequest, cfg: FlowdroneConfig, telemetry: TelemetryOptions | None = None
) -> FlightResult:
    return asyncio.run(fly(req, cfg, telemetry))
