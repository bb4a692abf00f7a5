"""The paper's 30 s hover-gust protocol (Sec. V-A).

Hover at [0, 0, 1] m ENU, yaw 0, for the whole flight; calm for ``calm_time_s`` (12 s), then the
fans blow toward ``direction_deg`` (+X, East, by default: from behind the drone at yaw 0) at about
``peak_speed_m_s`` (5 m/s) for ``gust_time_s`` (18 s). Time 0 is when the controller under test takes
over, in hover. Metrics are taken along the gust axis (X for the paper's +X gust).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowdrone_app.config.models import MissionConfig
from flowdrone_app.core.types import PositionSetpoint

NAME = "hover-gust"


@dataclass(frozen=True)
class HoverGustMission:
    config: MissionConfig

    @property
    def name(self) -> str:
        return NAME

    @property
    def duration_s(self) -> float:
        return self.config.duration_s

    @property
    def setpoint_enu_m(self) -> np.ndarray:
        return np.array(self.config.setpoint_enu_m, dtype=float)

    @property
    def gust_axis_enu(self) -> np.ndarray:
        a = np.radians(self.config.direction_deg)
        return np.array([np.cos(a), np.sin(a), 0.0])

    def setpoint(self, t_s: float) -> PositionSetpoint:
        """The hover setpoint: the same for the whole flight."""
        return self._setpoint

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "_setpoint", PositionSetpoint(self.setpoint_enu_m, yaw_rad=self.config.setpoint_yaw_rad)
        )

    def phase(self, t_s: float) -> str:
        return "calm" if t_s < self.config.calm_time_s else "gust"

    def initial_position(self, rng: np.random.Generator) -> np.ndarray:
        """Where the vehicle hovers when the controller takes over (the paper's start marks)."""
        off = self.config.initial_offset_m
        return self.setpoint_enu_m + rng.uniform(-off, off, size=3) * np.array([1.0, 1.0, 0.5])
