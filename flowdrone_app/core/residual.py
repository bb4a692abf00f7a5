"""Residual composition (paper Sec. IV-B, Eq. 1-2): Omega_net = Omega_sp + Omega_res, T_net = T_sp + T_res.

For the residual controllers the PX4 body-rate setpoint is clipped to +-0.1 rad/s first (the paper found
large setpoints hinder training; a prototype found the clip is what lets the residual act at all); the
baseline is not clipped. The policy's raw outputs are squashed by tanh and scaled to +-0.3 rad/s and
+-1 N. Works on one vehicle (arrays of shape (3,) / scalars) or a batch (N, 3) / (N,) alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# The most authority a residual may be given, whatever its card says: the policy's residual is bounded
# here, and the flight envelope (``core.envelope``) hands control back to the unclipped PX4 baseline
# when the vehicle leaves it. The paper's values (0.3 rad/s, 1 N, 0.1 rad/s clip) sit inside.
MAX_RESIDUAL_RATE_RAD_S = 0.5
MAX_RESIDUAL_THRUST_N = 2.0
MAX_PX4_RATE_CLIP_RAD_S = 1.0


@dataclass(frozen=True, slots=True)
class ResidualSpec:
    rate_scale_rad_s: float = 0.3
    thrust_scale_n: float = 1.0
    px4_rate_clip_rad_s: float = 0.1

    def __post_init__(self) -> None:
        for name, value, lo, hi in (
            ("rate_scale_rad_s", self.rate_scale_rad_s, 0.0, MAX_RESIDUAL_RATE_RAD_S),
            ("thrust_scale_n", self.thrust_scale_n, 0.0, MAX_RESIDUAL_THRUST_N),
            ("px4_rate_clip_rad_s", self.px4_rate_clip_rad_s, 0.0, MAX_PX4_RATE_CLIP_RAD_S),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"residual.{name}: {value!r} is not a number")
            if not math.isfinite(value) or not lo <= value <= hi:
                raise ValueError(f"residual.{name} = {value!r}: must be finite, in [{lo}, {hi}]")

    def as_dict(self) -> dict[str, float]:
        return {
            "rate_scale_rad_s": self.rate_scale_rad_s,
            "thrust_scale_n": self.thrust_scale_n,
            "px4_rate_clip_rad_s": self.px4_rate_clip_rad_s,
        }


def residual_from_action(action: np.ndarray, spec: ResidualSpec) -> tuple[np.ndarray, np.ndarray]:
    """Raw policy output (..., 4) -> (rate residual (..., 3) rad/s FLU, thrust residual (...) N)."""
    return scale_residual(np.tanh(np.asarray(action, dtype=float)), spec)


def scale_residual(squashed: np.ndarray, spec: ResidualSpec) -> tuple[np.ndarray, np.ndarray]:
    """A squashed action (..., 4) in [-1, 1] -> (rate residual (..., 3) rad/s FLU, thrust residual (...) N):
    the one place the residual is scaled (flight, both training envs)."""
    return squashed[..., :3] * spec.rate_scale_rad_s, squashed[..., 3] * spec.thrust_scale_n


def compose(
    px4_rate_flu_rad_s: np.ndarray,
    px4_thrust_n: np.ndarray | float,
    res_rate_flu_rad_s: np.ndarray,
    res_thrust_n: np.ndarray | float,
    spec: ResidualSpec,
) -> tuple[np.ndarray, np.ndarray | float]:
    """Clip the PX4 rate setpoint, add the residual."""
    clip = spec.px4_rate_clip_rad_s
    rate = np.clip(px4_rate_flu_rad_s, -clip, clip) + res_rate_flu_rad_s
    return rate, px4_thrust_n + res_thrust_n
