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
from dataclasses import dataclass, field

import numpy as np

from flowdrone_app.core.frames import quat_to_euler, tilt_rad
from flowdrone_app.core.slot_init import slot_init

UNIT_TOLERANCE = 1e-9  # |norm^2 - 1| below this: used as it is (bit for bit what the backend gave)
_NAN3 = (math.nan, math.nan, math.nan)
_NAN4 = (math.nan, math.nan, math.nan, math.nan)

Rows3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class Kinematics:
    rot_rows: Rows3  # body FLU -> world ENU, row by row, plain floats (the scalar code's form)
    euler_rad: tuple[float, float, float]  # roll, pitch, yaw (intrinsic Z-Y-X)
    tilt_rad: float  # angle between the body's up axis and the world's
    quat_norm: float  # the state's quaternion norm before any normalization
    # the unit attitude (w, x, y, z) and the body rate the two derived-on-demand values below come from
    _quat: tuple[float, float, float, float] = field(repr=False, compare=False)
    _rate_flu: tuple[float, float, float] = field(repr=False, compare=False)
    _rotmat: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _rate_enu: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def rotmat(self) -> np.ndarray:
        """The rotation as a (3, 3) array (made on first use: most ticks only read ``rot_rows``)."""
        m = self._rotmat
        if m is None:
            m = np.array(self.rot_rows)
            object.__setattr__(self, "_rotmat", m)
        return m

    @property
    def rate_enu_rad_s(self) -> np.ndarray:
        """The body's angular velocity in the world frame, as ``frames.body_to_world_batch`` computes it
        (v + w t + u x t, t = 2 u x v) in plain floats: the same operations in the same order, so the same
        bits. Made on first use (a residual policy's observation reads it)."""
        r = self._rate_enu
        if r is None:
            w, x, y, z = self._quat
            v0, v1, v2 = self._rate_flu
            t0, t1, t2 = 2.0 * (y * v2 - z * v1), 2.0 * (z * v0 - x * v2), 2.0 * (x * v1 - y * v0)
            r = np.array(
                (
                    v0 + w * t0 + (y * t2 - z * t1),
                    v1 + w * t1 + (z * t0 - x * t2),
                    v2 + w * t2 + (x * t1 - y * t0),
                )
            )
            object.__setattr__(self, "_rate_enu", r)
        return r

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
        w, x, y, z = np.asarray(quat_enu_flu, dtype=float).tolist()
        v0, v1, v2 = np.asarray(rate_flu_rad_s, dtype=float).tolist()
        n2 = w * w + x * x + y * y + z * z
        if not math.isfinite(n2) or n2 == 0.0:
            nan_rows = (_NAN3, _NAN3, _NAN3)
            return cls(nan_rows, _NAN3, math.nan, 0.0 if n2 == 0.0 else math.nan, _NAN4, _NAN3)
        norm = math.sqrt(n2)
        if abs(n2 - 1.0) > UNIT_TOLERANCE:
            w, x, y, z = w / norm, x / norm, y / norm, z / norm
        rows: Rows3 = (
            (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
        )
        q = (w, x, y, z)
        return cls(rows, quat_to_euler(q), tilt_rad(q), norm, q, (v0, v1, v2))
