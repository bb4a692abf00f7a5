"""Flight controllers: what turns (state, setpoint, wind) into a rate+thrust command each tick.

``BaselineController`` is PX4 alone (the paper's "baseline"). Residual and model-based controllers
share the same interface, so the runtime never knows which one flies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flowdrone_app.core.px4_control import Px4Controller, Px4Output
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate


@dataclass(frozen=True, slots=True)
class ControlOutput:
    command: RateThrustCommand
    px4: Px4Output
    residual_rate_flu_rad_s: np.ndarray
    residual_thrust_n: float
    in_charge: str  # the controller that actually produced this tick's command
    fallback_reason: str = ""


class FlightController(Protocol):
    name: str

    def reset(self) -> None: ...

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput: ...


class BaselineController:
    """PX4 position + attitude control, unclipped, with no residual."""

    name = "baseline"

    def __init__(self, px4: Px4Controller) -> None:
        self.px4 = px4

    def reset(self) -> None:
        self.px4.reset()

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        out = self.px4.step(state, setpoint, dt_s)
        return ControlOutput(
            command=RateThrustCommand(out.rate_sp_flu_rad_s, out.thrust_n),
            px4=out,
            residual_rate_flu_rad_s=np.zeros(3),
            residual_thrust_n=0.0,
            in_charge=self.name,
        )
