"""Frames and rotations.

Conventions used everywhere in FlowDrone:

* World frame: ENU (x East, y North, z Up), as in the paper. PX4/MAVSDK use NED; convert at the
  backend edge with :func:`enu_to_ned` / :func:`ned_to_enu` and :func:`quat_enu_flu_to_ned_frd`.
* Body frame: FLU (x Forward, y Left, z Up). PX4 uses FRD; :func:`flu_to_frd` converts.
* Quaternions are Hamilton, scalar first ``(w, x, y, z)``, and rotate body vectors into the world
  frame: ``v_world = R(q) @ v_body``.
* Euler angles are roll, pitch, yaw (intrinsic Z-Y-X), in radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Array = np.ndarray


def quat_normalize(q: Array) -> Array:
    n = float(np.linalg.norm(q))
    if n < 1e-12 or not math.isfinite(n):
        raise ValueError(f"cannot normalize quaternion {q!r}")
    return np.asarray(q, dtype=float) / n


def quat_canonical(q: Array) -> Array:
    """The same rotation with a non-negative scalar part."""
    return -q if q[0] < 0.0 else q


def quat_to_rotmat(q: Array) -> Array:
    """Rotation matrix (body to world) of a unit quaternion."""
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(m: Array) -> Array:
    """Unit quaternion (scalar first, canonical) of a rotation matrix (Shepperd's method)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quat_canonical(quat_normalize(np.array(q)))


def body_to_world_batch(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate body vectors (..., 3) into the world frame with quaternions (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_from_euler_batch(
    roll: np.ndarray | np.float64, pitch: np.ndarray | np.float64, yaw: np.ndarray | np.float64
) -> np.ndarray:
    """Quaternions (..., 4), scalar first, of intrinsic Z-Y-X Euler angles (arrays of any shape)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Array:
    """Quaternion of intrinsic Z-Y-X Euler angles (yaw, then pitch, then roll)."""
    return quat_from_euler_batch(np.float64(roll_rad), np.float64(pitch_rad), np.float64(yaw_rad))


def quat_to_euler(q: Array | Sequence[float]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of a unit quaternion (intrinsic Z-Y-X)."""
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sinp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sinp)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def cross3(a: Array, b: Array) -> Array:
    """Cross product of two 3-vectors (several times faster than ``np.cross`` on one pair)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def norm3(v: Array) -> float:
    return math.sqrt(float(v[0]) ** 2 + float(v[1]) ** 2 + float(v[2]) ** 2)


def quat_from_two_vectors(src: Array, dst: Array) -> Array:
    """Shortest rotation that turns direction ``src`` into direction ``dst``."""
    a = src / norm3(src)
    b = dst / norm3(dst)
    cross = cross3(a, b)
    dot = float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])
    if dot < -1.0 + 1e-9:
        # Opposite vectors: rotate by pi about any axis perpendicular to a.
        axis = cross3(a, np.array([1.0, 0.0, 0.0]))
        if norm3(axis) < 1e-6:
            axis = cross3(a, np.array([0.0, 1.0, 0.0]))
        axis = axis / norm3(axis)
        return np.array([0.0, *axis])
    q = np.array([1.0 + dot, cross[0], cross[1], cross[2]])
    return q / math.sqrt(float(q @ q))


def tilt_rad(q: Array | Sequence[float]) -> float:
    """Angle between the body z axis and the world vertical."""
    _w, x, y, _z = q
    cos_tilt = 1 - 2 * (x * x + y * y)
    return math.acos(max(-1.0, min(1.0, cos_tilt)))


# --- frame conventions at the edge -------------------------------------------------------------

_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v_enu: Array) -> Array:
    """World vector ENU -> NED (the map is its own inverse)."""
    return np.array([v_enu[1], v_enu[0], -v_enu[2]])


def ned_to_enu(v_ned: Array) -> Array:
    """World vector NED -> ENU."""
    return np.array([v_ned[1], v_ned[0], -v_ned[2]])


def flu_to_frd(v_flu: Array) -> Array:
    """Body vector FLU -> FRD (the map is its own inverse)."""
    return np.array([v_flu[0], -v_flu[1], -v_flu[2]])


def quat_enu_flu_to_ned_frd(q_enu_flu: Array) -> Array:
    """Attitude body(FLU)->world(ENU) as body(FRD)->world(NED): R_ned_frd = T_ne R T_fb."""
    r = _ENU_TO_NED @ quat_to_rotmat(q_enu_flu) @ _FLU_TO_FRD
    return rotmat_to_quat(r)


def quat_ned_frd_to_enu_flu(q_ned_frd: Array) -> Array:
    """Attitude body(FRD)->world(NED) as body(FLU)->world(ENU)."""
    r = _ENU_TO_NED @ quat_to_rotmat(q_ned_frd) @ _FLU_TO_FRD
    return rotmat_to_quat(r)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi
