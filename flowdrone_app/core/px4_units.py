"""The one conversion of a command to what PX4's offboard attitude-rate setpoint takes.

FlowDrone's controllers command body rates in FLU (rad/s) and a collective thrust in newtons
(``core.types.RateThrustCommand``); PX4 takes body rates in FRD and a normalized thrust 0..1 (MAVLink
SET_ATTITUDE_TARGET; MAVSDK's ``AttitudeRate`` carries the same in deg/s). The thrust goes through the
hover calibration: ``thrust_norm_per_n = VehicleConfig.thrust_n_to_norm(1.0)`` (hover thrust norm over
m g). Every backend and both training envs convert here, nowhere else.
"""

from __future__ import annotations

import numpy as np

FLU_TO_FRD = np.array([1.0, -1.0, -1.0])  # per-axis signs: FRD = (x, -y, -z) of FLU


def px4_rate_thrust(
    rate_flu_rad_s: np.ndarray, thrust_n: float, thrust_norm_per_n: float
) -> tuple[tuple[float, float, float], float]:
    """One command: (body rates FRD in rad/s, normalized thrust, not clamped), as plain floats."""
    r0, r1, r2 = np.asarray(rate_flu_rad_s, dtype=float).tolist()
    return (r0, -r1, -r2), float(thrust_n) * thrust_norm_per_n


def px4_rate_thrust_rows(
    rate_flu_rad_s: np.ndarray, thrust_n: np.ndarray, thrust_norm_per_n: float
) -> tuple[np.ndarray, np.ndarray]:
    """N commands at once: rates (N, 3) FLU and thrusts (N,) N -> rates (N, 3) FRD and thrusts (N,) 0..1."""
    return np.asarray(rate_flu_rad_s) * FLU_TO_FRD, np.asarray(thrust_n) * thrust_norm_per_n
