"""Build simulator parts from the validated configuration."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig, MissionConfig, VehicleConfig
from sim.aero import DragModel
from sim.px4_onboard import RateGains
from sim.quadrotor import QuadrotorParams, QuadrotorSim
from sim.wind import GustRanges, StepGust, WindProfile


def quadrotor_params(vehicle: VehicleConfig) -> QuadrotorParams:
    return QuadrotorParams(
        mass_kg=vehicle.mass_kg,
        inertia_kg_m2=tuple(vehicle.inertia_kg_m2),  # type: ignore[arg-type]
        arm_length_m=vehicle.arm_length_m,
        thrust_coeff_n_s2=vehicle.thrust_coeff_n_s2,
        torque_coeff_nm_s2=vehicle.torque_coeff_nm_s2,
        motor_time_constant_s=vehicle.motor_time_constant_s,
        max_omega_rad_s=vehicle.max_omega_rad_s,
        min_omega_rad_s=vehicle.min_omega_rad_s,
    )


def drag_model(vehicle: VehicleConfig) -> DragModel:
    return DragModel.from_params(**vehicle.aero.model_dump())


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
