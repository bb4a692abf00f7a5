"""Build simulator parts from the validated configuration.

``lease_quadrotor`` / ``release_quadrotor``: a process keeps the simulated vehicles its flights are done
with and hands one to the next flight of the same airframe, reset as new. Making a pybullet world costs
~14 ms (``pybullet.connect``), 6 % of a simulated 30 s mission; a campaign flies hundreds in one worker.
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig, MissionConfig
from sim.aero import DragModel
from sim import sim_kernel
from sim.px4_onboard import RateGains
from sim.airframe import QuadrotorParams, drag_model, quadrotor_params
from sim.quadrotor import QuadrotorSim
from sim.wind import GustRanges, NoWind, StepGust, WindProfile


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


_IDLE_MAX = 2  # vehicles kept per airframe (one flight at a time per process, one spare)
_IDLE_TOTAL = 4  # vehicles kept in all
_idle: dict[tuple[object, ...], list[QuadrotorSim]] = {}
_idle_lock = threading.Lock()


def _pool_key(cfg: FlowdroneConfig) -> tuple[object, ...]:
    """What a pybullet world is made with (the drag and the wind are set per flight)."""
    gains = RateGains.from_params(cfg.sim.rate_loop.model_dump())
    return (true_quadrotor_params(cfg), gains, cfg.sim.physics_rate_hz, sim_kernel.module() is not None)


def lease_quadrotor(cfg: FlowdroneConfig, wind: WindProfile | None = None) -> QuadrotorSim:
    """:func:`build_quadrotor`'s vehicle, from the idle ones of this airframe where there is one: reset
    to the state a new one starts in (pose, velocities, clock, rate loop, motors, command), with this
    flight's drag and wind. Give it back with :func:`release_quadrotor`."""
    key = _pool_key(cfg)
    with _idle_lock:
        idle = _idle.get(key)
        sim = idle.pop() if idle else None
    if sim is None:
        sim = build_quadrotor(cfg, wind)
    else:
        sim.drag = true_drag_model(cfg)
        sim.wind = wind if wind is not None else NoWind()
        sim.reset()
    sim.pool_key = key
    return sim


def release_quadrotor(sim: QuadrotorSim) -> None:
    """A leased vehicle's flight is over: keep it for the next (or close it, when enough are idle: at
    most ``_IDLE_MAX`` of one airframe and ``_IDLE_TOTAL`` in all, the longest idle closed first, so that
    a campaign sweeping many airframes does not pile up worlds)."""
    key = sim.pool_key
    if key is None or sim.closed or not sim.collisions:
        sim.close()
        return
    evicted: list[QuadrotorSim] = []
    with _idle_lock:
        idle = _idle.setdefault(key, [])
        if any(s is sim for s in idle):  # released twice: it is idle already
            return
        if len(idle) >= _IDLE_MAX:
            evicted.append(sim)
        else:
            idle.append(sim)
            _idle[key] = _idle.pop(key)  # this airframe is the most recently used
            while sum(len(v) for v in _idle.values()) > _IDLE_TOTAL:
                oldest = next(k for k, v in _idle.items() if v)
                evicted.append(_idle[oldest].pop(0))
    for s in evicted:
        s.close()
