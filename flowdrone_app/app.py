"""Assemble one flight from the configuration: mission, clock, vehicle backend, controller, log."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from rich.console import Console

from flowdrone_app.backends.daq import DaqRecorder, DaqSource, load_recording
from flowdrone_app.backends.factory import check_daq_spec, make_daq, make_vehicle
from flowdrone_app.backends.vehicle import VehicleBackend
from flowdrone_app.config.builders import (  # re-exported: the application's builders, from below it
    build_envelope,
    build_px4,
    command_limits,
    hover_rotor_speed_sum_rad_s,
)
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.aero import DragModel
from flowdrone_app.core.controllers import (
    BaselineController,
    FlightController,
    ResidualController,
    WindFeedforwardController,
)
from flowdrone_app.core.faults import Fault, faults_for
from flowdrone_app.runtime.clock import Clock, VirtualClock, WallClock
from flowdrone_app.runtime.fault_injection import FaultInjector, FaultyDaq, FaultyPolicy
from flowdrone_app.runtime.flight import FlightResult, LoopFault, TickHook, run_flight
from flowdrone_app.models.policy import PolicyError
from flowdrone_app.runtime.flight_log import FlightLog
from flowdrone_app.runtime.telemetry_hub import TelemetryHub
from flowdrone_app.runtime.sensing import SensingPipeline
from flowdrone_app.sensing.estimator import SpeedAngleModel, WindEstimator
from missions.hover_gust import HoverGustMission

CONTROLLERS = ("baseline", "wind-unaware", "wind-aware", "wind-feedforward")
MISSIONS = ("hover-gust",)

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


SENSOR_KERNELS = ("auto", "numpy")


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


def build_controller(name: str, cfg: FlowdroneConfig, policy_dir: Path | None = None) -> FlightController:
    """The named controller; residual ones load their policy (shipped, or ``policy_dir``)."""
    from flowdrone_app.models.policy import ResidualPolicy, shipped_policy_dir

    if name == "baseline":
        return BaselineController(build_px4(cfg))
    if name == "wind-feedforward":
        drag = DragModel.from_params(**cfg.vehicle.aero.model_dump())
        return WindFeedforwardController(
            build_px4(cfg), drag, cfg.vehicle.mass_kg, hover_rotor_speed_sum_rad_s(cfg)
        )
    if name == "wind-unaware":
        policy = ResidualPolicy.load(policy_dir or shipped_policy_dir(name), expect_layout="wind-unaware")
        return ResidualController(name, build_px4(cfg), policy)
    if name == "wind-aware":
        policy = ResidualPolicy.load(policy_dir or shipped_policy_dir(name))
        if not policy.layout.wind_axes:
            raise PolicyError(
                f"{policy_dir or shipped_policy_dir(name)}: a wind-aware policy must observe the wind"
            )
        px4 = build_px4(cfg)
        fallback = None
        unaware_dir = shipped_policy_dir("wind-unaware")
        if (unaware_dir / "card.json").is_file():
            fallback = ResidualController(
                "wind-unaware", px4, ResidualPolicy.load(unaware_dir, "wind-unaware")
            )
        return ResidualController(name, px4, policy, fallback)
    raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")


def check_faults(req: FlightRequest) -> LoopFault | None:
    """The faults this flight can inject, or :class:`ConfigError` naming the one it cannot; returns the
    control loop's stall drill, if any."""
    loop = [f for f in req.faults if f.target == "loop"]
    if len(loop) + (req.fault is not None) > 1:
        raise ConfigError("--inject-fault: at most one loop stall per flight")
    if faults_for(req.faults, "link") and req.backend != "sim":
        raise ConfigError(
            "--inject-fault link:...: over MAVSDK the link is the vehicle's: run flowdrone sim-vehicle "
            "--inject-fault link:TYPE@T:S (a real PX4: MAV_CMD_INJECT_FAILURE)"
        )
    sensor = faults_for(req.faults, "mast", "daq")
    if sensor and daq_spec(req) == "none":
        raise ConfigError(f"--inject-fault {sensor[0].text}: there is no DAQ to fail (--daq none)")
    if loop:
        return LoopFault(loop[0].at_s, loop[0].for_s)
    return req.fault


def fault_injector(req: FlightRequest, mission: HoverGustMission) -> FaultInjector | None:
    """The flight's faults on their own random stream: the flight without them is unchanged."""
    if not req.faults:
        return None
    rng = np.random.default_rng(np.random.SeedSequence([req.seed, 0xFA17]))
    return FaultInjector(tuple(req.faults), rng, mission.gust_axis_enu)


def build_mission(name: str, cfg: FlowdroneConfig) -> HoverGustMission:
    if name == "hover-gust":
        return HoverGustMission(cfg.mission)
    raise ValueError(f"unknown mission {name!r}; known: {', '.join(MISSIONS)}")


def load_sensor_models(
    model_dir: Path | None, kernel: str = "auto"
) -> tuple[SpeedAngleModel, SpeedAngleModel | None]:
    """The sensor network and the physical inversion fitted with it (its fallback). ``kernel``:
    "auto" runs the network's per-tick path in the compiled kernel where it is built, "numpy" never."""
    if kernel not in SENSOR_KERNELS:
        raise ValueError(f"sensor kernel must be one of {', '.join(SENSOR_KERNELS)}, got {kernel!r}")
    from flowdrone_app.sensing.mast_model import MastParams
    from flowdrone_app.sensing.physical import PhysicalInversion
    from flowdrone_app.sensing.sensor_card import DEFAULT_MODEL_DIR
    from flowdrone_app.sensing.sensor_model import SensorModel

    model = SensorModel.load(model_dir or DEFAULT_MODEL_DIR, kernel=kernel == "auto")
    params = model.card.get("physical_params")
    physical = PhysicalInversion(MastParams.from_dict(params)) if params else None
    return model, physical


def daq_spec(req: FlightRequest) -> str:
    """The DAQ by default: the synthetic MAST in the simulator; over MAVSDK, the MAST side channel of
    ``flowdrone sim-vehicle`` (``udp``: nothing arriving there makes the wind invalid, visibly, and the
    wind-aware controller fall back). On the Pi with the real MAST: ``--daq mcc118``."""
    return req.daq or ("sim" if req.backend == "sim" else "udp")


def build_sensing(
    req: FlightRequest,
    cfg: FlowdroneConfig,
    models: tuple[SpeedAngleModel, SpeedAngleModel | None] | None,
    vehicle: VehicleBackend,
    clock: Clock,
    rng: np.random.Generator,
    log: FlightLog,
    injector: FaultInjector | None = None,
) -> tuple[DaqSource, SensingPipeline] | None:
    if daq_spec(req) == "none":
        return None
    daq = make_daq(daq_spec(req), vehicle, clock, rng, mast_url=cfg.link.mast_url)
    if injector is not None and faults_for(injector.faults, "mast", "daq"):
        daq = FaultyDaq(daq, injector)
    if models is not None:
        estimator = WindEstimator("sensor", *models)
    else:
        estimator = WindEstimator("truth")
    recorder = DaqRecorder(log.csv_path.with_suffix(".daq.npy"))
    return daq, SensingPipeline(daq, estimator, recorder)


def _telemetry_hook(
    req: FlightRequest,
    cfg: FlowdroneConfig,
    mission: HoverGustMission,
    clock: Clock,
    hub: TelemetryHub,
    vehicle: VehicleBackend,
    sensing: SensingPipeline | None,
) -> TickHook:
    """The control loop's tick -> one snapshot into ``hub``; never raises into the loop."""
    from flowdrone_app.runtime.flight import axis_label
    from flowdrone_app.runtime.snapshot_builder import SnapshotBuilder

    builder = SnapshotBuilder(
        mission=mission.name,
        controller=req.controller,
        backend=vehicle.name,
        duration_s=mission.duration_s,
        rate_hz=cfg.sim.control_rate_hz,
        gust_axis_enu=tuple(mission.gust_axis_enu.tolist()),
        metrics_axis=axis_label(mission.gust_axis_enu),
        link_lost_after_s=cfg.link.link_lost_s,
        clock=clock.now if clock.virtual else time.perf_counter,
    )
    link_age = getattr(vehicle, "link_age_s", None)
    failed = [False]

    def on_tick(t_s, state, setpoint, out, command, wind, wind_true, stats) -> None:
        try:
            hub.publish(
                builder.update(
                    t_s,
                    mission.phase(t_s),
                    state,
                    setpoint,
                    out,
                    command,
                    wind,
                    wind_true,
                    sensing.last_volts if sensing is not None else None,
                    stats,
                    link_age() if link_age is not None else None,
                    sensing.stats if sensing is not None else None,
                )
            )
        except Exception as exc:  # telemetry must never stop the flight; said once, not every tick
            if not failed[0]:
                failed[0] = True
                log.warning("live telemetry failed (the flight goes on): %s: %s", type(exc).__name__, exc)

    return on_tick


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
    loop_fault = check_faults(req)
    controller = build_controller(req.controller, cfg, req.policy)
    needs_model = req.wind_source == "sensor" and daq_spec(req) != "none"
    models = load_sensor_models(req.sensor_model, req.sensor_kernel) if needs_model else None
    if daq_spec(req) != "none":
        try:
            kind, arg = check_daq_spec(daq_spec(req), req.backend, cfg.link.mast_url)
        except ValueError as exc:  # a bad MAST URL raises MastLinkError, a DaqError: exit 2 as well
            raise ConfigError(str(exc)) from None
        if kind == "replay":
            load_recording(Path(arg))  # a bad recording: DaqError, exit 2
    clock: Clock = WallClock() if (req.realtime or req.backend != "sim") else VirtualClock()
    if isinstance(controller, ResidualController):
        # a policy's answer later than its budget is not used: wall time where the clock is the wall's;
        # in virtual time the thread's CPU time (a busy machine's preemption is no fault of the policy's)
        controller.timer = time.perf_counter if not clock.virtual else time.thread_time
    injector = fault_injector(req, mission)
    if injector is not None and isinstance(controller, ResidualController):
        controller.policy = FaultyPolicy(controller.policy, injector)
        if controller.fallback is not None:
            controller.fallback.policy = FaultyPolicy(controller.fallback.policy, injector)
    return _Prepared(mission, controller, models, clock, loop_fault, injector)


def _storage(log: FlightLog, sensing: SensingPipeline | None) -> dict[str, object]:
    recorder = sensing.recorder if sensing is not None else None
    return {"flight_log": log.storage, "daq_recording": recorder.storage if recorder is not None else None}


async def fly(
    req: FlightRequest, cfg: FlowdroneConfig, telemetry: TelemetryOptions | None = None
) -> FlightResult:
    """Fly one mission and return its result; the flight log is written as it goes. ``telemetry``:
    the live dashboard and web server, fed one snapshot per control tick."""
    t0 = time.perf_counter()
    prep = _prepare(req, cfg)
    mission, clock = prep.mission, prep.clock
    rng = np.random.default_rng(np.random.SeedSequence(req.seed))
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    stem = f"{stamp}_{req.mission}_{req.controller}_{req.backend}_s{req.seed}"
    log = FlightLog.create(
        req.log_dir,
        stem,
        {
            "mission": req.mission,
            "controller": req.controller,
            "backend": req.backend,
            "seed": req.seed,
            "wind_source": req.wind_source,
            "daq": daq_spec(req),
            "url": (req.url or cfg.link.url) if req.backend == "mavsdk" else None,
            "faults": [f.text for f in req.faults],
            "started_utc": stamp,
            "config": cfg.model_dump(mode="json"),
        },
    )
    result: FlightResult | None = None
    vehicle_rng, daq_rng = rng.spawn(2)
    sensing: SensingPipeline | None = None
    vehicle: VehicleBackend | None = None

    def aborted(error: str) -> dict[str, object]:
        if sensing is not None:
            sensing.close()
        return {
            "aborted": True,
            "error": error,
            "vehicle_events": list(getattr(vehicle, "events", [])),
            "storage": _storage(log, sensing),
        }

    telemetry = telemetry or TelemetryOptions()
    hub = TelemetryHub() if telemetry.any else None
    dashboard: asyncio.Task[None] | None = None
    try:
        async with contextlib.AsyncExitStack() as stack:
            if hub is not None and telemetry.serve is not None:  # a port in use fails before any flying
                await _start_server(stack, hub, telemetry, {"log_path": str(log.csv_path), "seed": req.seed})
            vehicle = await stack.enter_async_context(
                make_vehicle(
                    req.backend,
                    cfg,
                    mission,
                    clock,
                    vehicle_rng,
                    url=req.url,
                    faults=faults_for(req.faults, "link"),
                )
            )
            built = build_sensing(req, cfg, prep.models, vehicle, clock, daq_rng, log, prep.injector)
            if built is not None:
                daq, sensing = built
                await stack.enter_async_context(daq)
            on_tick = None
            if hub is not None:
                on_tick = _telemetry_hook(req, cfg, mission, clock, hub, vehicle, sensing)
                dashboard = _start_dashboard(hub, telemetry)
            result = await run_flight(
                vehicle=vehicle,
                controller=prep.controller,
                mission=mission,
                clock=clock,
                log=log,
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
        for f in result.faults or []:  # the link's faults act in the vehicle, which counts them
            if f["target"] == "link":
                f["effects"] = getattr(vehicle, "setpoints_dropped", 0) + getattr(
                    vehicle, "setpoints_delayed", 0
                )
                f["first_active_t_s"] = f["at_s"] if result.sim_time_s > f["at_s"] else None
        await _end_telemetry(hub, dashboard)
    except (KeyboardInterrupt, asyncio.CancelledError):
        await _end_telemetry(hub, dashboard)
        log.close(aborted("interrupted (Ctrl-C)"))
        raise
    except Exception as exc:
        await _end_telemetry(hub, dashboard)
        cause = _root_cause(exc)
        log.close(aborted(f"{type(cause).__name__}: {cause}"))
        if isinstance(cause, ConfigError):  # bad usage found on the way (a port in use): exit 2, not 1
            raise cause from exc
        raise FlightError(f"flight aborted: {type(cause).__name__}: {cause}", log.csv_path) from exc
    if sensing is not None:
        sensing.close()
    result.storage = _storage(log, sensing)
    log.close(result.as_dict())
    result.storage["flight_log"] = log.storage  # after the last rows and the sidecar
    return result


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
    """The flight is over: the dashboard draws its last frame and stops, stream clients are told."""
    if hub is not None:
        hub.close()
    if dashboard is not None and not dashboard.done():
        try:
            await asyncio.wait_for(dashboard, 2.0)
        except (TimeoutError, asyncio.CancelledError):
            dashboard.cancel()


def fly_sync(
    req: FlightRequest, cfg: FlowdroneConfig, telemetry: TelemetryOptions | None = None
) -> FlightResult:
    return asyncio.run(fly(req, cfg, telemetry))
