"""What the configuration builds that every layer above needs alike: the PX4 controller port, its command
limits and the envelope, and the hover rotor speed the feedforward assumes.

Here, low in the layers (configuration over the pure core), so that the simulator's Gymnasium env and
MAVLink vehicle build the very controller the application flies without reaching up into it.
"""

from __future__ import annotations

import math

import numpy as np

from flowdrone_app.config.models import GRAVITY_M_S2, FlowdroneConfig
from flowdrone_app.core.disturbance_observer import DisturbanceObserver, ObserverGains
from flowdrone_app.core.aero import DragModel
from flowdrone_app.core.envelope import EnvelopeLimits, FlightEnvelope
from flowdrone_app.core.hover_thrust_estimator import HteParams
from flowdrone_app.core.policy_monitor import MonitorLimits, PolicyMonitor
from flowdrone_app.core.wind_prior import WindModelPrior
from flowdrone_app.core.wind_prior_batched import BatchedDisturbanceObserver, BatchedWindModelPrior
from flowdrone_app.core.px4_control import Px4Controller, Px4Gains
from flowdrone_app.core.px4_control_batched import BatchedPx4Controller
from flowdrone_app.core.safety import CommandLimits


def hte_params(cfg: FlowdroneConfig) -> HteParams | None:
    """PX4's hover-thrust estimator's parameters, None where MPC_USE_HTE is off."""
    c = cfg.controller
    return HteParams.from_params(c.model_dump()) if c.MPC_USE_HTE else None


def build_px4(cfg: FlowdroneConfig) -> Px4Controller:
    return Px4Controller(
        Px4Gains.from_params(cfg.controller.model_dump()),
        cfg.vehicle.mass_kg,
        cfg.vehicle.hover_thrust,
        cfg.controller.profile,
        hte_params(cfg),
    )


def observer_gains(cfg: FlowdroneConfig) -> ObserverGains:
    """``controller.observer``'s tuning, for the observer and its batched twin alike."""
    o = cfg.controller.observer
    return ObserverGains(o.cutoff_hz, o.max_accel_m_s2)


def build_observer(cfg: FlowdroneConfig) -> DisturbanceObserver:
    """The disturbance observer of the controllers that use one, tuned by ``controller.observer``."""
    return DisturbanceObserver(
        cfg.vehicle.mass_kg,
        1.0 / cfg.sim.control_rate_hz,
        cfg.vehicle.motor_time_constant_s,
        observer_gains(cfg),
    )


def build_batched_prior(cfg: FlowdroneConfig, n: int) -> BatchedWindModelPrior:
    """The wind-aware controller's model prior (``flight_setup``'s), for N vehicles at once."""
    observer = BatchedDisturbanceObserver(
        n,
        cfg.vehicle.mass_kg,
        1.0 / cfg.sim.control_rate_hz,
        cfg.vehicle.motor_time_constant_s,
        observer_gains(cfg),
    )
    drag = DragModel.from_params(**cfg.vehicle.aero.model_dump())
    return BatchedWindModelPrior(drag, cfg.vehicle.mass_kg, hover_rotor_speed_sum_rad_s(cfg), observer)


def build_prior(cfg: FlowdroneConfig) -> WindModelPrior:
    """The wind-aware controller's model prior: the nominal drag model and the observer."""
    drag = DragModel.from_params(**cfg.vehicle.aero.model_dump())
    return WindModelPrior(drag, cfg.vehicle.mass_kg, hover_rotor_speed_sum_rad_s(cfg), build_observer(cfg))


def hover_rotor_speed_sum_rad_s(cfg: FlowdroneConfig) -> float:
    v = cfg.vehicle
    return 4.0 * math.sqrt(v.mass_kg * GRAVITY_M_S2 / (4.0 * v.thrust_coeff_n_s2))


def command_limits(cfg: FlowdroneConfig) -> CommandLimits:
    c = cfg.controller
    hover_n = cfg.vehicle.mass_kg * GRAVITY_M_S2
    max_n = hover_n / cfg.vehicle.hover_thrust
    return CommandLimits(
        max_rate_flu_rad_s=tuple(
            np.radians([c.MC_ROLLRATE_MAX, c.MC_PITCHRATE_MAX, c.MC_YAWRATE_MAX]).tolist()
        ),  # type: ignore[arg-type]
        min_thrust_n=c.MPC_THR_MIN * max_n,
        max_thrust_n=c.MPC_THR_MAX * max_n,
        hover_thrust_n=hover_n,
    )


def build_envelope(cfg: FlowdroneConfig) -> FlightEnvelope:
    """The flight envelope every controller flies inside; home is the ENU origin (z = 0 on the ground)."""
    return FlightEnvelope(
        EnvelopeLimits.from_params(cfg.envelope.model_dump()),
        home_alt_m=0.0,
        widened=tuple(cfg.envelope.widened()),
    )


def build_monitor(cfg: FlowdroneConfig) -> PolicyMonitor:
    """The policy monitor a learned residual flies under (``FDE_SAT``, ``FDE_CHATTER``)."""
    e = cfg.envelope
    return PolicyMonitor(MonitorLimits(sat=e.FDE_SAT, chatter=e.FDE_CHATTER))


def build_batched_px4(cfg: FlowdroneConfig, n: int) -> BatchedPx4Controller:
    """:func:`build_px4`'s controller for N vehicles at once (training)."""
    return BatchedPx4Controller(
        n,
        Px4Gains.from_params(cfg.controller.model_dump()),
        cfg.vehicle.mass_kg,
        cfg.vehicle.hover_thrust,
        cfg.controller.profile,
        hte_params(cfg),
    )
