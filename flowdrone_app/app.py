"""Assemble one flight from the configuration: mission, clock, vehicle backend, controller, log."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from flowdrone_app.backends.factory import make_vehicle
from flowdrone_app.config.models import GRAVITY_M_S2, FlowdroneConfig
from flowdrone_app.core.controllers import BaselineController, FlightController
from flowdrone_app.core.px4_control import Px4Controller, Px4Gains
from flowdrone_app.core.safety import CommandLimits
from flowdrone_app.runtime.clock import Clock, VirtualClock, WallClock
from flowdrone_app.runtime.flight import FlightResult, run_flight
from flowdrone_app.runtime.flight_log import FlightLog
from missions.hover_gust import HoverGustMission

CONTROLLERS = ("baseline",)
MISSIONS = ("hover-gust",)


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


def build_px4(cfg: FlowdroneConfig) -> Px4Controller:
    return Px4Controller(
        Px4Gains.from_params(cfg.controller.model_dump()), cfg.vehicle.mass_kg, cfg.vehicle.hover_thrust
    )


def build_controller(name: str, cfg: FlowdroneConfig) -> FlightController:
    if name == "baseline":
        return BaselineController(build_px4(cfg))
    raise ValueError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")


def command_limits(cfg: FlowdroneConfig) -> CommandLimits:
    c = cfg.controller
    hover_n = cfg.vehicle.mass_kg * GRAVITY_M_S2
    max_n = hover_n / cfg.vehicle.hover_thrust
    return CommandLimits(
        max_rate_flu_rad_s=tuple(np.radians([c.MC_ROLLRATE_MAX, c.MC_PITCHRATE_MAX, c.MC_YAWRATE_MAX]).tolist()),  # type: ignore[arg-type]
        min_thrust_n=c.MPC_THR_MIN * max_n,
        max_thrust_n=c.MPC_THR_MAX * max_n,
        hover_thrust_n=hover_n,
    )


def build_mission(name: str, cfg: FlowdroneConfig) -> HoverGustMission:
    if name == "hover-gust":
        return HoverGustMission(cfg.mission)
    raise ValueError(f"unknown mission {name!r}; known: {', '.join(MISSIONS)}")


async def fly(req: FlightRequest, cfg: FlowdroneConfig) -> FlightResult:
    """Fly one mission and return its result; the flight log is written as it goes."""
    t0 = time.perf_counter()
    mission = build_mission(req.mission, cfg)
    controller = build_controller(req.controller, cfg)
    clock: Clock = WallClock() if (req.realtime or req.backend != "sim") else VirtualClock()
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
            "started_utc": stamp,
            "config": cfg.model_dump(mode="json"),
        },
    )
    result: FlightResult | None = None
    try:
        async with make_vehicle(req.backend, cfg, mission, clock, rng) as vehicle:
            result = await run_flight(
                vehicle=vehicle,
                controller=controller,
                mission=mission,
                clock=clock,
                log=log,
                rate_hz=cfg.sim.control_rate_hz,
                limits=command_limits(cfg),
                seed=req.seed,
            )
        result.wall_time_s = time.perf_counter() - t0
    except Exception as exc:
        cause = _root_cause(exc)
        log.close({"aborted": True, "error": f"{type(cause).__name__}: {cause}"})
        raise FlightError(f"flight aborted: {type(cause).__name__}: {cause}", log.csv_path) from exc
    log.close(result.as_dict())
    return result


def fly_sync(req: FlightRequest, cfg: FlowdroneConfig) -> FlightResult:
    return asyncio.run(fly(req, cfg))
