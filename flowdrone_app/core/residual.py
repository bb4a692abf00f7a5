"""Residual composition (paper Sec. IV-B, Eq. 1-2): Omega_net = Omega_sp + Omega_res, T_net = T_sp + T_res.

For the residual controllers the PX4 body-rate setpoint is clipped to +-0.1 rad/s first (the paper found
large setpoints hinder training; a prototype found the clip is what lets the residual act at all); the
baseline is not clipped. The policy's raw outputs are squashed by tanh and scaled to +-0.3 rad/s and
+-1 N. Works on one vehicle (arrays of shape (3,) / scalars) or a batch (N, 3) / (N,) alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class ResidualSpec:
    rate_scale_rad_s: float = 0.3
    thrust_scale_n: float = 1.0
    px4_rate_clip_rad_s: float = 0.1

    def as_dict(self) -> dict[str, float]:
        return {
            "rate_scale_rad_s": self.rate_scale_rad_s,
            "thrust_scale_n": self.thrust_scale_n,
            "px4_rate_clip_rad_s": self.px4_rate_clip_rad_s,
        }


def residual_from_action(action: np.ndarray, spec: ResidualSpec) -> tuple[np.ndarray, np.ndarray]:
    """Raw policy output (..., 4) -> (rate residual (..., 3) rad/s FLU, thrust residual (...) N)."""
    squashed = np.tanh(np.asarray(action, dtype=float))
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
