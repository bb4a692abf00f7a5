"""Choose the vehicle backend from the command line. ``sim`` is imported lazily: the flight
computer needs no pybullet."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.runtime.clock import Clock

if TYPE_CHECKING:
    from flowdrone_app.backends.vehicle import VehicleBackend
    from missions.hover_gust import HoverGustMission

BACKENDS = ("sim",)


def make_vehicle(
    backend: str,
    cfg: FlowdroneConfig,
    mission: HoverGustMission,
    clock: Clock,
    rng: np.random.Generator,
) -> VehicleBackend:
    if backend == "sim":
        from sim.backend import SimVehicle
        from sim.build import mission_gust

        gust_rng, start_rng = rng.spawn(2)
        return SimVehicle(
            cfg, clock, wind=mission_gust(cfg.mission, gust_rng), start_pos_enu_m=mission.initial_position(start_rng)
        )
    raise ValueError(f"unknown backend {backend!r}; known: {', '.join(BACKENDS)}")
