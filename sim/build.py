"""Build simulator parts from the validated configuration."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig, MissionConfig
from sim.aero import DragModel
from sim.px4_onboard import RateGains
from sim.airframe import QuadrotorParams, drag_model, quadrotor_params
from sim.quadrotor import QuadrotorSim
from sim.wind import GustRanges, StepGust, WindProfile


def mission_gust(mission: MissionConfig, rng: np.random.Generator) -> StepGust:
    """The mission's gust: calm until ``calm_time_s``, then the step-like gust toward ``direction_deg``."""
    return StepGust.draw(rng, GustRanges.from_mission(mission), mission.duration_s)


def true_drag_model(cfg: FlowdroneConfig) -> DragModel | None:
    """The simulated vehicle's drag: the nominal model times ``sim.drag_scale`` (None with drag off)."""
    if not cfg.sim.drag:
        return None
    return drag_model(cfg.vehicle).scaled(cfg.sim.drag_scale)


def true_quadrotor_params(cfg: FlowdroneConfig) -> QuadrotorParams:
    """The simulated airframe: the configured vehicle with ``sim.mass_scale`` and ``sim.thrust_scale``
    applied, which the controllers do not know (they fly by ``vehicle.*``)."""
    p = quadrotor_params(cfg.vehicle)
    if cfg.sim.mass_scale == 1.0 and cfg.sim.thrust_scale == 1.0:
        return p
    return replace(
        p,
        mass_kg=p.mass_kg * cfg.sim.mass_scale,
        thrust_coeff_n_s2=p.thrust_coeff_n_s2 * cfg.sim.thrust_scale,
    )


def build_quadrotor(cfg: FlowdroneConfig, wind: WindProfile | None = None) -> QuadrotorSim:
    return QuadrotorSim(
        true_quadrotor_params(cfg),
        RateGains.from_params(cfg.sim.rate_loop.model_dump()),
        physics_rate_hz=cfg.sim.physics_rate_hz,
        drag=true_drag_model(cfg),
        wind=wind,
    )
