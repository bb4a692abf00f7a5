"""The parts of one flight, checked and built from a request's choices and a configuration: the controller,
the mission, the sensor models, the faults of a drill, the sensing pipeline and the live telemetry hook.

Nothing here flies, opens a vehicle or writes a file; :mod:`flowdrone_app.app` puts the parts together
and flies them.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from flowdrone_app.backends.daq import DaqRecorder, DaqSource, load_recording
from flowdrone_app.backends.factory import check_daq_spec, make_daq
from flowdrone_app.backends.vehicle import VehicleBackend
from flowdrone_app.config.builders import (
    build_monitor,
    build_observer,
    build_prior,
    build_px4,
    hover_rotor_speed_sum_rad_s,
)
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.aero import DragModel
from flowdrone_app.core.controllers import (
    AUTOPILOT_HOLD,
    CONTROLLERS,
    AutopilotHoldController,
    BaselineController,
    DisturbanceObserverController,
    FlightController,
    ResidualController,
    WindFeedforwardController,
    WindModelObserverController,
)
from flowdrone_app.core.faults import Fault, faults_for, never_fires_for, never_fires_in
from flowdrone_app.core.wind_prior import PRIOR_NAME
from flowdrone_app.models.policy import PolicyError
from flowdrone_app.runtime.clock import Clock
from flowdrone_app.runtime.fault_injection import FaultInjector, FaultyDaq, FaultyPolicy
from flowdrone_app.runtime.flight import LoopFault, TickHook
from flowdrone_app.runtime.flight_log import FlightLog
from flowdrone_app.runtime.sensing import SensingPipeline
from flowdrone_app.runtime.telemetry_hub import TelemetryHub
from flowdrone_app.sensing.estimator import SpeedAngleModel, WindEstimator
from missions.hover_gust import HoverGustMission

MISSIONS = ("hover-gust",)
SENSOR_KERNELS = ("auto", "numpy")

log = logging.getLogger(__name__)


def build_controller(name: str, cfg: FlowdroneConfig, policy_dir: Path | None = None) -> FlightController:
    """The named controller; residual ones load their policy (shipped, or ``policy_dir``)."""
    from flowdrone_app.models.policy import ResidualPolicy, shipped_policy_dir

    if name == "baseline":
        return BaselineController(build_px4(cfg))
    if name == AUTOPILOT_HOLD:
        return AutopilotHoldController(build_px4(cfg))
    if name == "wind-feedforward":
        drag = DragModel.from_params(**cfg.vehicle.aero.model_dump())
        return WindFeedforwardController(
            build_px4(cfg), drag, cfg.vehicle.mass_kg, hover_rotor_speed_sum_rad_s(cfg)
        )
    if name == "disturbance-observer":
        return DisturbanceObserverController(build_px4(cfg), build_observer(cfg))
    if name == PRIOR_NAME:
        return WindModelObserverController(build_px4(cfg), build_prior(cfg))
    if name == "wind-unaware":
        policy = ResidualPolicy.load(policy_dir or shipped_policy_dir(name), expect_layout="wind-unaware")
        if policy.prior != "none":  # a residual flown without the prior it learned over is a wrong controller
            raise PolicyError(
                f"{policy_dir or shipped_policy_dir(name)}: prior = {policy.prior!r}: the wind-unaware "
                "controller flies its residual over PX4 alone"
            )
        return ResidualController(name, build_px4(cfg), policy, monitor=build_monitor(cfg))
    if name == "wind-aware":
        return _wind_aware(cfg, policy_dir)
    raise ValueError(f"unknown controller {name!r}; known: {', '.join((*CONTROLLERS, AUTOPILOT_HOLD))}")


def _wind_aware(cfg: FlowdroneConfig, policy_dir: Path | None) -> FlightController:
    """The wind-aware controller: its policy over the model prior its card names (or over PX4 alone, with
    the shipped wind-unaware policy as its fallback when the wind is lost)."""
    from flowdrone_app.models.policy import ResidualPolicy, shipped_policy_dir

    where = policy_dir or shipped_policy_dir("wind-aware")
    policy = ResidualPolicy.load(where)
    if not policy.layout.wind_axes:
        raise PolicyError(f"{where}: a wind-aware policy must observe the wind")
    px4 = build_px4(cfg)
    if policy.prior == PRIOR_NAME:  # over the model prior, whose observer flies when the wind is lost
        return ResidualController(
            "wind-aware", px4, policy, prior=build_prior(cfg), monitor=build_monitor(cfg)
        )
    if policy.layout.prior_inputs:
        raise PolicyError(
            f"{where}: layout {policy.layout.name!r} observes the model "
            f"prior, but prior = {policy.prior!r}: a card that observes it must name it ({PRIOR_NAME})"
        )
    fallback = None
    unaware_dir = shipped_policy_dir("wind-unaware")
    if (unaware_dir / "card.json").is_file():
        fallback = ResidualController("wind-unaware", px4, ResidualPolicy.load(unaware_dir, "wind-unaware"))
    return ResidualController("wind-aware", px4, policy, fallback, monitor=build_monitor(cfg))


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


def check_faults(
    faults: tuple[Fault, ...],
    stall: LoopFault | None,
    backend: str,
    daq: str,
    *,
    mission_s: float | None = None,
    controller: str | None = None,
    virtual_clock: bool = False,
) -> LoopFault | None:
    """The faults this flight (``backend``, DAQ ``daq``, ``controller``, a mission of ``mission_s``) can
    inject, or :class:`ConfigError` naming the one it cannot and why (a drill that cannot fire would
    report a pass it never earned); returns the control loop's stall drill (``stall``, or loop:slow in
    ``faults``), if any."""
    loop = [f for f in faults if f.target == "loop"]
    if len(loop) + (stall is not None) > 1:
        raise ConfigError("--inject-fault: at most one loop stall per flight")
    drills = [*faults, *([Fault("loop", "slow", stall.at_s, stall.for_s)] if stall is not None else [])]
    for f in drills:
        why = "" if mission_s is None else never_fires_in(f, mission_s, virtual_clock=virtual_clock)
        why = why or ("" if controller is None else never_fires_for(f, controller))
        if why:
            raise ConfigError(f"--inject-fault {f.text}: {why}")
    if faults_for(faults, "link") and backend != "sim":
        raise ConfigError(
            "--inject-fault link:...: over MAVSDK the link is the vehicle's: run flowdrone sim-vehicle "
            "--inject-fault link:TYPE@T:S (a real PX4: MAV_CMD_INJECT_FAILURE)"
        )
    sensor = faults_for(faults, "mast", "daq")
    if sensor and daq == "none":
        raise ConfigError(f"--inject-fault {sensor[0].text}: there is no DAQ to fail (--daq none)")
    if loop:
        return LoopFault(loop[0].at_s, loop[0].for_s)
    return stall


def check_daq(daq: str, backend: str, cfg: FlowdroneConfig) -> None:
    """:class:`ConfigError` for a DAQ the flight cannot open; a replayed recording is read through (a bad
    one raises DaqError, exit 2 as well)."""
    if daq == "none":
        return
    try:
        kind, arg = check_daq_spec(daq, backend, cfg.link.mast_url)
    except ValueError as exc:  # a bad MAST URL raises MastLinkError, a DaqError: exit 2 as well
        raise ConfigError(str(exc)) from None
    if kind == "replay":
        load_recording(Path(arg))


def fault_injector(faults: tuple[Fault, ...], seed: int, mission: HoverGustMission) -> FaultInjector | None:
    """The flight's faults on their own random stream: the flight without them is unchanged."""
    if not faults:
        return None
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xFA17]))
    return FaultInjector(tuple(faults), rng, mission.gust_axis_enu)


def fit_controller(controller: FlightController, clock: Clock, injector: FaultInjector | None) -> None:
    """A residual controller made ready for this flight: its policy's time budget read on the flight's
    kind of clock, and its policies (the fallback's too) behind the drill's faults."""
    if not isinstance(controller, ResidualController):
        return
    # a policy's answer later than its budget is not used: wall time where the clock is the wall's;
    # in virtual time the thread's CPU time (a busy machine's preemption is no fault of the policy's)
    controller.timer = time.perf_counter if not clock.virtual else time.thread_time
    if injector is not None:
        controller.policy = FaultyPolicy(controller.policy, injector)
        if controller.fallback is not None:
            controller.fallback.policy = FaultyPolicy(controller.fallback.policy, injector)


def build_sensing(
    daq_spec: str,
    cfg: FlowdroneConfig,
    models: tuple[SpeedAngleModel, SpeedAngleModel | None] | None,
    vehicle: VehicleBackend,
    clock: Clock,
    rng: np.random.Generator,
    flight_log: FlightLog,
    injector: FaultInjector | None = None,
) -> tuple[DaqSource, SensingPipeline] | None:
    """The DAQ ``daq_spec`` and the pipeline from it to the wind estimate (from ``models``, or the
    simulator's true wind without them), recording next to ``flight_log``; None without a DAQ."""
    if daq_spec == "none":
        return None
    # a vehicle that runs its own MAST side channel (PX4 SITL's bridge, one port per instance) names it
    mast_url = getattr(vehicle, "mast_url", None) or cfg.link.mast_url
    daq = make_daq(daq_spec, vehicle, clock, rng, mast_url=mast_url)
    if injector is not None and faults_for(injector.faults, "mast", "daq"):
        daq = FaultyDaq(daq, injector)
    if models is not None:
        estimator = WindEstimator("sensor", *models)
    else:
        estimator = WindEstimator("truth")
    recorder = DaqRecorder(flight_log.csv_path.with_suffix(".daq.npy"))
    return daq, SensingPipeline(daq, estimator, recorder)


def telemetry_hook(
    controller: str,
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
        controller=controller,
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
