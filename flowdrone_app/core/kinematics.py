"""What one tick derives from the vehicle's attitude, computed once per state and read by everyone.

``VehicleState.kinematics`` builds a :class:`Kinematics` the first time it is asked and keeps it, so the
estimator (MAST -> world), the simulated DAQ (world -> MAST), the observation of a residual policy, the
feedforward, the flight envelope, the flight log and the telemetry read the same rotation, Euler angles,
tilt and world-frame body rate instead of deriving them again each with its own function.

The attitude is the state's quaternion (w, x, y, z), body FLU -> world ENU. The backends deliver unit
quaternions; one whose norm is off by more than ``UNIT_TOLERANCE`` (a float32 link, a hand-built state)
is normalized here first, and ``quat_norm`` keeps its norm for the checks that refuse a broken one. A
non-finite attitude gives NaN angles and a NaN rotation (never a made-up attitude).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.frames import quat_to_euler, tilt_rad

UNIT_TOLERANCE = 1e-9  # |norm^2 - 1| below this: used as it is (bit for bit what the backend gave)
_NAN3 = (math.nan, math.nan, math.nan)

Rows3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True, slots=True)
class Kinematics:
    rot_rows: Rows3  # body FLU -> world ENU, row by row, plain floats (the scalar code's form)
    euler_rad: tuple[float, float, float]  # roll, pitch, yaw (intrinsic Z-Y-X)
    tilt_rad: float  # angle between the body's up axis and the world's
    rotmat: np.ndarray  # the same rotation as a (3, 3) array
    rate_enu_rad_s: np.ndarray  # the body's angular velocity in the world frame
    quat_norm: float  # the state's quaternion norm before any normalization

    def to_body(self, v: tuple[float, float, float]) -> np.ndarray:
        """``R^T v``: a world vector (ENU) in the body frame (FLU)."""
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.rot_rows
        vx, vy, vz = v
        return np.array(
            (
                r00 * vx + r10 * vy + r20 * vz,
                r01 * vx + r11 * vy + r21 * vz,
                r02 * vx + r12 * vy + r22 * vz,
            )
        )

    @classmethod
    def of(cls, quat_enu_flu: np.ndarray, rate_flu_rad_s: np.ndarray) -> Kinematics:
        q = np.asarray(quat_enu_flu, dtype=float)
        w, x, y, z = q.tolist()
        n2 = w * w + x * x + y * y + z * z
        if not math.isfinite(n2) or n2 == 0.0:
            nan_rows = (_NAN3, _NAN3, _NAN3)
            nan = np.full(3, math.nan)
            return cls(nan_rows, _NAN3, math.nan, np.array(nan_rows), nan, 0.0 if n2 == 0.0 else math.nan)
        norm = math.sqrt(n2)
        if abs(n2 - 1.0) > UNIT_TOLERANCE:
            w, x, y, z = w / norm, x / norm, y / norm, z / norm
        rows: Rows3 = (
            (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
        )
        # the world-frame rate as frames.body_to_world_batch computes it (v + w t + u x t, t = 2 u x v),
        # in plain floats: the same operations in the same order, so the same bits, at a tenth of the cost
        v0, v1, v2 = np.asarray(rate_flu_rad_s, dtype=float).tolist()
        t0, t1, t2 = 2.0 * (y * v2 - z * v1), 2.0 * (z * v0 - x * v2), 2.0 * (x * v1 - y * v0)
        rate_enu = np.array(
            (
                v0 + w * t0 + (y * t2 - z * t1),
                v1 + w * t1 + (z * t0 - x * t2),
                v2 + w * t2 + (x * t1 - y * t0),
            )
        )
        return cls(rows, quat_to_euler((w, x, y, z)), tilt_rad((w, x, y, z)), np.array(rows), rate_enu, norm)
