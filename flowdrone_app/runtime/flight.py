"""The supervisor and its coroutines: one flight of one mission with one controller.

``run_flight`` owns the tasks in an ``asyncio.TaskGroup``: the control loop (40 Hz by default) and
the logger. The control loop is the only place that advances mission time; with a ``VirtualClock``
the simulated vehicle steps in lockstep, with a ``WallClock`` the same code flies in real time.
A failing task cancels the others; the log is flushed on the way out either way.
"""

from __future__ import annotations

import asyncio
import gc
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from flowdrone_app.backends.vehicle import VehicleBackend
from flowdrone_app.core.command_latency import LATE_LINK_MAVLINK_S, LATE_LINK_S, LateLinkJudge
from flowdrone_app.core.controllers import AUTOPILOT_HOLD, ControlOutput, FlightController
from flowdrone_app.core.envelope import INSIDE, EnvelopeVerdict, FlightEnvelope
from flowdrone_app.core.metrics import AxisMetrics, axis_metrics, gust_onset_index
from flowdrone_app.core.safety import CommandLimits, limit_command
from flowdrone_app.core.types import (
    NO_WIND_ESTIMATE,
    PositionSetpoint,
    RateThrustCommand,
    VehicleState,
    WindEstimate,
)
from flowdrone_app.runtime.clock import Clock
from flowdrone_app.runtime.fault_injection import FaultInjector
from flowdrone_app.runtime.flight_log import FLUSH_PERIOD_S, FlightLog, make_row
from flowdrone_app.runtime.sensing import SensingPipeline
from flowdrone_app.runtime.watchdog import LoopWatchdog


class LoopStalled(RuntimeError):
    """The control loop missed its deadline by more than the margin; the vehicle was told to stop."""


@dataclass(frozen=True)
class LoopFault:
    """A fault injected on purpose, for tests and drills: at mission time ``at_s`` the control loop
    blocks its thread for ``for_s`` (a hung computation)."""

    at_s: float
    for_s: float

    @classmethod
    def parse(cls, text: str) -> LoopFault:
        """``stall@T:S``: stall for S seconds at mission time T."""
        kind, _, rest = text.partition("@")
        at, _, dur = rest.partition(":")
        try:
            fault = cls(float(at), float(dur))
        except ValueError:
            fault = None
        if kind != "stall" or fault is None or fault.at_s < 0 or fault.for_s <= 0:
            raise ValueError(f"--inject-fault {text!r}: expected stall@T:S (seconds, e.g. stall@10:1.5)")
        return fault


class TickHook(Protocol):
    def __call__(
        self,
        t_s: float,
        state: VehicleState,
        setpoint: PositionSetpoint,
        out: ControlOutput,
        command: RateThrustCommand,
        wind: WindEstimate,
        wind_true: WindEstimate | None,
        stats: LoopStats,
    ) -> None: ...


class Mission(Protocol):
    name: str
    duration_s: float
    setpoint_enu_m: np.ndarray
    gust_axis_enu: np.ndarray

    def setpoint(self, t_s: float) -> PositionSetpoint: ...

    def phase(self, t_s: float) -> str: ...


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    fallback_ticks: int = 0
    limited_ticks: int = 0
    compute_us: list[float] = field(default_factory=list)
    late_us: list[float] = field(default_factory=list)  # wake-up after each tick's deadline (wall clock)
    envelope_state: str = ""  # what the operator is shown of the flight envelope (telemetry)
    link: LateLinkJudge | None = None  # the command link's latency, as measured in the loop

    def summary(self) -> dict[str, Any]:
        c = np.array(self.compute_us) if self.compute_us else np.zeros(1)
        late = np.array(self.late_us) if self.late_us else np.zeros(1)
        return {
            "late_us_p50": float(np.percentile(late, 50)),
            "late_us_p99": float(np.percentile(late, 99)),
            "late_us_max": float(late.max()),
            "ticks": self.ticks,
            "overruns": self.overruns,
            "fallback_ticks": self.fallback_ticks,
            "limited_ticks": self.limited_ticks,
            "compute_us_p50": float(np.percentile(c, 50)),
            "compute_us_p99": float(np.percentile(c, 99)),
            "command_latency_max_s": None if self.link is None else round(self.link.max_latency_s, 3),
            "command_late_ticks": None if self.link is None else self.link.late_ticks,
        }


@dataclass
class FlightResult:
    controller: str
    mission: str
    backend: str
    seed: int
    metrics: AxisMetrics
    metrics_axis: str
    sim_time_s: float
    wall_time_s: float
    log_path: Path
    loop: dict[str, Any]
    sensing: dict[str, Any] | None = None
    vehicle_events: list[dict[str, Any]] = field(default_factory=list)
    envelope: dict[str, Any] | None = None
    faults: list[dict[str, Any]] | None = None  # what the injected faults did (drills)
    storage: dict[str, Any] | None = None  # what reached the disk: flight log and DAQ recording
    # what ``metrics`` were taken from: the state the controller saw, which is the simulator's truth
    # (lockstep) or an autopilot's estimate (MAVLink: a real vehicle's, PX4 SITL's EKF2)
    metrics_source: str = "estimate"
    truth: dict[str, Any] | None = None  # a simulated vehicle's truth against what the controller saw
    # (mission time s, position ENU m) of every tick, as the controller saw them (not serialized)
    trajectory: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False, compare=False)

    @property
    def outcome(self) -> str:
        """ "ok", or why the flight is not a success (it left the flight envelope, or was ended)."""
        env = self.envelope or {}
        if env.get("terminated"):
            return f"ended by the flight envelope at t = {env['terminated_at_s']:.2f} s: {env['terminated']}"
        if env.get("left"):
            return (
                f"left the flight envelope at t = {env['first_left_at_s']:.2f} s ({env['first_reason']}); "
                f"{env['ticks_outside']} ticks outside"
            )
        if env.get("handed_back"):
            at = env["handed_back_at_s"]
            return f"handed back to the baseline at t = {at:.2f} s ({env['handed_back']})"
        return "ok"

    @property
    def success(self) -> bool:
        return self.outcome == "ok"

    def as_dict(self) -> dict[str, Any]:
        return {
            "success": self.success,
            "outcome": self.outcome,
            "controller": self.controller,
            "mission": self.mission,
            "backend": self.backend,
            "seed": self.seed,
            "metrics": self.metrics.as_dict(),
            "metrics_axis": self.metrics_axis,
            "metrics_source": self.metrics_source,
            "sim_time_s": self.sim_time_s,
            "wall_time_s": self.wall_time_s,
            "log_path": str(self.log_path),
            "loop": self.loop,
            "sensing": self.sensing,
            "vehicle_events": self.vehicle_events,
            "envelope": self.envelope,
            "faults": self.faults,
            "storage": self.storage,
        } | ({"truth": self.truth} if self.truth is not None else {})


def _fault_summary(injector: FaultInjector | None, vehicle: VehicleBackend) -> list[dict[str, Any]] | None:
    """What each injected fault did, the simulated vehicle's link faults included."""
    if injector is None:
        return None
    link = getattr(vehicle, "link_fault_effects", None) or {}
    for f in injector.faults:
        if f.target == "link" and f.text in link:
            first, n = link[f.text]
            injector.acted_elsewhere(f, first, int(n or 0))
    return injector.summary()


def axis_label(axis_enu: np.ndarray) -> str:
    deg = float(np.degrees(np.arctan2(axis_enu[1], axis_enu[0]))) % 360.0
    return "x" if abs(deg) < 1e-9 else f"gust axis ({deg:.0f} deg from +X)"


def _check_envelope(
    envelope: FlightEnvelope | None,
    controller: FlightController,
    stats: LoopStats,
    t_s: float,
    state: VehicleState,
    setpoint: PositionSetpoint,
) -> EnvelopeVerdict:
    """The envelope first: a controller that left it has handed back before it computes this tick."""
    if envelope is None:
        return INSIDE
    verdict = envelope.check(t_s, state, setpoint)
    if verdict.outside:
        controller.hand_back(verdict.outside)
    if verdict.terminate:
        stats.envelope_state = f"ENDED: {verdict.terminate}"
    elif verdict.outside:
        stats.envelope_state = f"OUTSIDE: {verdict.outside}"
    elif envelope.left:
        stats.envelope_state = (
            f"left at t = {envelope.first_left_t_s:.2f} s ({envelope.first_left}); inside now"
        )
    return verdict


def _stall(fault: LoopFault, injector: FaultInjector | None, t_s: float) -> None:
    """The injected hang: blocks the event loop, as a real one would (and the drill says it acted)."""
    time.sleep(fault.for_s)
    if injector is not None:
        for f in injector.faults:
            if f.target == "loop":
                injector.acted_elsewhere(f, t_s, 1)


def _note_monitor(
    envelope: FlightEnvelope | None, controller: FlightController, stats: LoopStats, t_s: float
) -> None:
    """The policy monitor handed the policy back this tick: the flight's result and the operator know."""
    if envelope is None or envelope.handed_back:
        return
    trip = getattr(controller, "monitor_trip", "")
    if trip:
        envelope.note_handed_back(t_s, f"policy monitor: {trip}")
        stats.envelope_state = f"HANDED BACK (policy monitor): {trip}"


def _judge_link(
    judge: LateLinkJudge | None,
    envelope: FlightEnvelope | None,
    stats: LoopStats,
    t_s: float,
    command: RateThrustCommand,
    state: VehicleState,
) -> EnvelopeVerdict | None:
    """The command link's latency from this tick's command and the rates measured: a late link ends
    offboard (Hold, flown onboard, rides it out). Returns that verdict (None while the flight goes on)."""
    if judge is None:
        return None
    late = judge.observe(command.rate_flu_rad_s, state.rate_flu_rad_s)
    if not late or envelope is None:
        return None
    reason = envelope.end(t_s, f"command link late: {late}")
    stats.envelope_state = f"ENDED: {reason}"
    return EnvelopeVerdict(outside=reason, terminate=reason)


async def _sense(
    vehicle: VehicleBackend,
    sensing: SensingPipeline | None,
    injector: FaultInjector | None,
    state: VehicleState,
) -> tuple[WindEstimate, WindEstimate | None]:
    """(the controllers' wind, the simulator's true wind or None)."""
    wind_true = vehicle.true_wind()
    if sensing is not None:
        wind = await sensing.tick(state)
    else:
        wind = wind_true if wind_true is not None else NO_WIND_ESTIMATE
    if injector is not None:
        wind = injector.wind(wind)
    return wind, wind_true


def _on_time(
    clock: Clock, deadline_s: float, stats: LoopStats, overrun_margin_s: float, watchdog: LoopWatchdog | None
) -> None:
    """The tick has woken: kick the watchdog (or stop, if it tripped meanwhile) and note how late."""
    if watchdog is not None:
        if watchdog.tripped:
            raise LoopStalled(f"{watchdog.tripped}; offboard stopped (Hold) and landing")
        watchdog.kick()
    if not clock.virtual:
        late_s = clock.now() - deadline_s
        stats.late_us.append(late_s * 1e6)
        stats.overruns += late_s > overrun_margin_s


async def _end_by_envelope(vehicle: VehicleBackend, watchdog: LoopWatchdog | None, reason: str) -> None:
    """Hold, then Land (a real vehicle); the app commands nothing more."""
    if watchdog is not None:
        watchdog.stop()
    await asyncio.get_running_loop().run_in_executor(
        None, vehicle.emergency_stop, f"flight envelope: {reason}"
    )


async def _control_loop(
    *,
    vehicle: VehicleBackend,
    controller: FlightController,
    mission: Mission,
    clock: Clock,
    log: FlightLog,
    rate_hz: float,
    limits: CommandLimits,
    sensing: SensingPipeline | None,
    overrun_margin_s: float,
    positions: list[np.ndarray],
    tick_times: list[float],
    stats: LoopStats,
    watchdog: LoopWatchdog | None,
    fault: LoopFault | None,
    on_tick: TickHook | None,
    envelope: FlightEnvelope | None,
    injector: FaultInjector | None,
) -> float:
    dt_s = 1.0 / rate_hz
    n_ticks = round(mission.duration_s * rate_hz)
    # the command link is judged where commands are sent (px4-hold sends none: PX4 flies its own Hold)
    judge = LateLinkJudge(dt_s, LATE_LINK_S if vehicle.name == "sim" else LATE_LINK_MAVLINK_S)
    stats.link = judge if controller.name != AUTOPILOT_HOLD else None
    controller.reset()
    if envelope is not None:
        envelope.reset()
    await vehicle.start_mission()
    t0 = clock.now()
    if sensing is not None:
        sensing.start()
    if watchdog is not None:
        watchdog.start()
    t_s = 0.0
    for k in range(n_ticks):
        t_s = k * dt_s
        await clock.sleep_until(t0 + t_s)
        _on_time(clock, t0 + t_s, stats, overrun_margin_s, watchdog)
        if fault is not None and t_s >= fault.at_s:
            _stall(fault, injector, t_s)
            fault = None
        c0 = time.perf_counter()
        if injector is not None:
            injector.t_s = t_s
        state = await vehicle.read_state()
        setpoint = mission.setpoint(t_s)
        wind, wind_true = await _sense(vehicle, sensing, injector, state)
        verdict = _check_envelope(envelope, controller, stats, t_s, state, setpoint)
        out = controller.step(state, setpoint, wind, dt_s)
        _note_monitor(envelope, controller, stats, t_s)
        command, limit_reason = limit_command(out.command, limits)
        if not verdict.terminate:
            await vehicle.send(command)
            verdict = _judge_link(stats.link, envelope, stats, t_s, command, state) or verdict
        compute_us = (time.perf_counter() - c0) * 1e6
        stats.ticks += 1
        stats.compute_us.append(compute_us)
        stats.fallback_ticks += bool(out.fallback_reason)
        stats.limited_ticks += bool(limit_reason)
        positions.append(state.pos_enu_m)
        tick_times.append(t_s)
        log.append(
            make_row(
                t_s=t_s,
                phase=mission.phase(t_s),
                in_charge=out.in_charge,
                state=state,
                setpoint=setpoint,
                out=out,
                command=command,
                wind_true=wind_true,
                wind_est=wind,
                limited=bool(limit_reason),
                compute_us=compute_us,
            )
        )
        if on_tick is not None:
            on_tick(t_s, state, setpoint, out, command, wind, wind_true, stats)
        if verdict.terminate:
            await _end_by_envelope(vehicle, watchdog, verdict.terminate)
            return t_s + dt_s
    if watchdog is not None:
        watchdog.stop()
        if watchdog.tripped:
            raise LoopStalled(f"{watchdog.tripped}; offboard stopped (Hold) and landing")
    await vehicle.finish_mission()
    return t_s + dt_s


async def _log_writer(
    log: FlightLog, sensing: SensingPipeline | None, done: asyncio.Event, in_thread: bool
) -> None:
    async def flush() -> None:
        if in_thread:  # real time: the disk work in a thread, the control loop never waits for it
            await log.flush_async()
        else:  # virtual time: nobody waits, and a thread's GIL hand-offs cost ~10 % of a simulated flight
            log.flush()
        if sensing is not None:
            sensing.flush()

    try:
        while not done.is_set():
            try:
                await asyncio.wait_for(done.wait(), FLUSH_PERIOD_S)
            except TimeoutError:
                pass
            await flush()
    finally:
        log.flush()
        if sensing is not None:
            sensing.flush()


async def run_flight(
    *,
    vehicle: VehicleBackend,
    controller: FlightController,
    mission: Mission,
    clock: Clock,
    log: FlightLog,
    rate_hz: float,
    limits: CommandLimits,
    seed: int,
    sensing: SensingPipeline | None = None,
    overrun_margin_s: float = 0.005,
    stall_margin_s: float | None = None,
    fault: LoopFault | None = None,
    on_tick: TickHook | None = None,
    envelope: FlightEnvelope | None = None,
    injector: FaultInjector | None = None,
) -> FlightResult:
    """Fly ``mission`` once; the vehicle must already be entered (``async with``).

    ``sensing`` (DAQ -> estimator) gives the controllers' wind each tick; without it, the backend's
    ground truth where it has one (the simulator), else no wind estimate. With a wall clock and
    ``stall_margin_s``, a :class:`LoopWatchdog` thread calls the vehicle's ``emergency_stop`` when a tick
    is later than its deadline by more than the margin (the flight then ends with :class:`LoopStalled`).
    ``on_tick`` sees every tick's values (the telemetry snapshot for the dashboard and the server).
    ``envelope`` is checked every tick before the controller runs: leaving it hands the controller back to
    the baseline, breaching its hard limits ends the flight through the vehicle's ``emergency_stop``; the
    result's ``success`` is False either way.
    """
    positions: list[np.ndarray] = []
    tick_times: list[float] = []
    stats = LoopStats()
    done = asyncio.Event()
    wall0 = time.perf_counter()
    watchdog = None
    if stall_margin_s is not None and not clock.virtual:
        # on the flight's clock: the autopilot's where the loop follows it (PX4 SITL faster than real time)
        watchdog = LoopWatchdog(1.0 / rate_hz, stall_margin_s, vehicle.emergency_stop, monotonic=clock.now)
    if not clock.virtual:
        # Everything alive now (libraries, models, the vehicle link) goes to the collector's permanent
        # generation: a full collection in flight then walks only what the flight itself allocates,
        # instead of stalling a tick for tens of milliseconds (measured: 24 ms).
        gc.collect()
        gc.freeze()

    try:
        async with asyncio.TaskGroup() as tg:
            tg.create_task(_log_writer(log, sensing, done, in_thread=not clock.virtual))
            loop_task = tg.create_task(
                _control_loop(
                    vehicle=vehicle,
                    controller=controller,
                    mission=mission,
                    clock=clock,
                    log=log,
                    rate_hz=rate_hz,
                    limits=limits,
                    sensing=sensing,
                    overrun_margin_s=overrun_margin_s,
                    positions=positions,
                    tick_times=tick_times,
                    stats=stats,
                    watchdog=watchdog,
                    fault=fault,
                    on_tick=on_tick,
                    envelope=envelope,
                    injector=injector,
                )
            )
            loop_task.add_done_callback(lambda _t: done.set())
    finally:
        if watchdog is not None:
            watchdog.stop()
        if not clock.virtual:
            gc.unfreeze()
        log.flush()
    sim_time_s = loop_task.result()
    wall_time_s = time.perf_counter() - wall0
    metrics = axis_metrics(
        np.array(positions),
        mission.setpoint_enu_m,
        mission.gust_axis_enu,
        gust_onset_index(np.array(tick_times), mission.config.calm_time_s),
    )
    return FlightResult(
        controller=controller.name,
        mission=mission.name,
        backend=vehicle.name,
        seed=seed,
        metrics=metrics,
        metrics_axis=axis_label(mission.gust_axis_enu),
        metrics_source="truth" if getattr(vehicle, "state_is_truth", False) else "estimate",
        sim_time_s=sim_time_s,
        wall_time_s=wall_time_s,
        log_path=log.csv_path,
        loop=stats.summary(),
        sensing=sensing.summary() if sensing is not None else None,
        vehicle_events=list(getattr(vehicle, "events", [])),
        envelope=envelope.summary() if envelope is not None else None,
        faults=_fault_summary(injector, vehicle),
        trajectory=(np.array(tick_times), np.array(positions)),
    )
