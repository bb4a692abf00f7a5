"""Safety limits applied to every command before it reaches a vehicle backend."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.types import RateThrustCommand


@dataclass(frozen=True, slots=True)
class CommandLimits:
    max_rate_flu_rad_s: tuple[float, float, float]
    min_thrust_n: float
    max_thrust_n: float
    hover_thrust_n: float


def limit_command(cmd: RateThrustCommand, limits: CommandLimits) -> tuple[RateThrustCommand, str]:
    """Clip rates and thrust to the limits. A non-finite command becomes level hover thrust.

    Returns the safe command and a reason ("" when nothing was changed).
    """
    if not cmd.is_finite():
        return RateThrustCommand(np.zeros(3), limits.hover_thrust_n), "non-finite command replaced"
    r = cmd.rate_flu_rad_s.tolist()  # plain floats: this runs every tick
    (mx, my, mz) = limits.max_rate_flu_rad_s
    clipped = [max(-mx, min(mx, r[0])), max(-my, min(my, r[1])), max(-mz, min(mz, r[2]))]
    thrust = max(limits.min_thrust_n, min(limits.max_thrust_n, cmd.thrust_n))
    changed = (
        thrust != cmd.thrust_n
        or not math.isclose(clipped[0], r[0])
        or not math.isclose(clipped[1], r[1])
        or not math.isclose(clipped[2], r[2])
    )
    if not changed:
        return cmd, ""
    return RateThrustCommand(np.array(clipped), thrust), "command clipped to limits"
