"""Batched numpy twin of the simulator and the PX4 controller: N vehicles stepped at once, for training.

The same model as the single-vehicle code, vectorized over vehicles (float64, no Python loop over them):

* :class:`BatchedPx4Controller` is ``flowdrone_app.core.px4_control.Px4Controller`` (position P ->
  velocity PID -> tilt-limited, saturated thrust vector -> attitude P -> body-rate setpoint);
* :class:`BatchedQuadSim` is ``sim.quadrotor.QuadrotorSim`` with ``sim.px4_onboard.Px4Onboard``: the PX4
  rate PID and quad-X mixer, first-order motors, rotor thrust and drag torque, Craig et al. drag on the
  relative air velocity, and the rigid body integrated the way Bullet integrates a free multibody base;
* :class:`BatchedGusts` is ``sim.wind.StepGust`` with per-vehicle parameters drawn from ranges.

Frames and units as everywhere in FlowDrone: world ENU, body FLU, quaternions scalar first ``(w, x, y, z)``
rotating body vectors into the world; the onboard loop takes body rates in FRD (x, -y, -z of FLU) and a
normalized thrust 0..1; the controller's thrust is in newtons. Arrays are ``(N, 3)`` / ``(N, 4)`` / ``(N,)``
at the interface; inside, state is kept component-first (``(3, N)``) so that each component is a
contiguous row and the arithmetic reads like the scalar code it mirrors, term for term and mostly in the
same order (a few sums of products are einsums), so both round alike to the last bits or so
(``tests/test_batched.py`` holds them to each other). Branches of the scalar code become per-vehicle
masks; a branch that no vehicle takes is skipped, which is most of the speed at small N.

Rigid body, as Bullet (pybullet 3.2.7) does for a base without links, damping 0, at the physics rate:
``v += dt * (F_world / m + g)``; ``w_body += dt * I^-1 (tau_body - w_body x I w_body)``; then
``p += dt * v`` and ``q = q * exp(w_body dt / 2)`` (normalized), all with the new velocities
(semi-implicit Euler). Bullet keeps the angular velocity in the world frame and rotates by it on the
left; the body rate is unchanged by a rotation about itself, so keeping it in the body frame is the
same integrator. Not reproduced, as never reached in flight: Bullet's clamp of each velocity component at
100 (m/s, rad/s) and of the rotation per step at pi/4; the ground (vehicles below z = 0 are reported in
``crashed``, not stopped).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig, MissionConfig
from flowdrone_app.core.px4_control import (
    FLT_EPSILON,
    GRAVITY_M_S2,
    QUAT_TWO_VECTORS_EPS,
    Px4Gains,
    velocity_gain_scale,
    yaw_weight_and_gain,
)
from sim.aero import DragModel
from sim.px4_onboard import FLT_EPSILON as ALLOC_FLT_EPSILON  # 2**-23 exactly, as the scalar code
from sim.px4_onboard import (
    _I_FACTOR_SCALE,
    _YAW_MAX,
    MIX_FACTORS,
    MIX_ROLL_PITCH,
    MOTOR_POSITIONS_FRD_UNIT,
    MOTOR_SPIN_CCW,
    TORQUE_ACHIEVED_NORM_SQ,
    RateGains,
)
from sim.quadrotor import QuadrotorParams
from sim.wind import StepGust

Mask = np.ndarray | None
WindFn = Callable[[np.ndarray], np.ndarray]  # times t_s (N,) -> wind ENU (N, 3), m/s


def as_mask(mask: np.ndarray | None, n: int) -> np.ndarray:
    """A boolean mask over ``n`` vehicles from ``None`` (all), a boolean mask or indices."""
    if mask is None:
        return np.ones(n, dtype=bool)
    m = np.asarray(mask)
    if m.dtype == bool:
        if m.shape != (n,):
            raise ValueError(f"mask must have shape ({n},), got {m.shape}")
        return m
    out = np.zeros(n, dtype=bool)
    out[m] = True
    return out


def _rows(value: np.ndarray | float, width: int) -> np.ndarray:
    """Component-first ``(width, N)`` view of ``(N, width)`` values, or ``(width, 1)`` from ``(width,)``."""
    v = np.asarray(value, dtype=float)
    return v.T if v.ndim == 2 else v.reshape(width, 1)


# --- component-wise algebra on tuples of arrays (mirrors px4_control's float helpers) --------------
# Branches of the scalar code become masks; a branch no vehicle takes is not computed at all.
def _cross(a, b):  # type: ignore[no-untyped-def]
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _qmul(q, r):  # type: ignore[no-untyped-def]
    w0, x0, y0, z0 = q
    w1, x1, y1, z1 = r
    return (
        w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
        w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
        w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
        w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
    )


def _qconj(q):  # type: ignore[no-untyped-def]
    return (q[0], -q[1], -q[2], -q[3])


def _select(cond: np.ndarray, a, b):  # type: ignore[no-untyped-def]
    """Per vehicle: the tuple ``a`` where ``cond``, else ``b``."""
    if not cond.any():
        return b
    return tuple(np.where(cond, ca, cb) for ca, cb in zip(a, b, strict=True))


def _qcanon(q):  # type: ignore[no-untyped-def]
    """The same rotations with a non-negative scalar part."""
    neg = q[0] < 0.0
    if not neg.any():
        return q
    sign = np.where(neg, -1.0, 1.0)
    return tuple(c * sign for c in q)


def _qz_axis(q):  # type: ignore[no-untyped-def]
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def _qcanon_body(q):  # type: ignore[no-untyped-def]
    """PX4's canonical sign of a body-frame rotation, FLU in and out (``px4_control._qcanon_body``)."""
    w, x, y, z = q
    neg = np.where(
        np.abs(w) > FLT_EPSILON,
        w < 0.0,
        np.where(
            np.abs(x) > FLT_EPSILON,
            x < 0.0,
            np.where(np.abs(y) > FLT_EPSILON, y > 0.0, (np.abs(z) > FLT_EPSILON) & (z > 0.0)),
        ),
    )
    if not neg.any():
        return q
    sign = np.where(neg, -1.0, 1.0)
    return tuple(c * sign for c in q)


def _q_from_two_vectors(a, b):  # type: ignore[no-untyped-def]
    """PX4 ``matrix::Quaternion(src, dst)`` on body z axes, vectorized
    (``px4_control._q_from_two_vectors``)."""
    c = _cross(a, b)
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    w = dot + np.sqrt((a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) * (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]))
    opposite = (np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) < QUAT_TWO_VECTORS_EPS) & (dot < 0.0)
    if opposite.any():
        # half turn about M e x a, e along the smallest |component| of PX4's src
        # (in NED, |src| = |a_y|, |a_x|, |a_z|)
        n_abs, e_abs, d_abs = np.abs(a[1]), np.abs(a[0]), np.abs(a[2])
        north = (n_abs < e_abs) & (n_abs < d_abs)
        east = ~(n_abs < e_abs) & (e_abs < d_abs)
        down = ~north & ~east
        ex = np.where(east, 1.0, 0.0)
        ey = np.where(north, 1.0, 0.0)
        ez = np.where(down, -1.0, 0.0)
        c = _select(opposite, _cross((ex, ey, ez), a), c)
        w = np.where(opposite, 0.0, w)
    n = np.sqrt(w * w + c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    return (w / n, c[0] / n, c[1] / n, c[2] / n)


def _constrain_xy(v0x, v0y, v1x, v1y, max_norm: float):  # type: ignore[no-untyped-def]
    """PX4 ControlMath::constrainXY, vectorized (``px4_control.constrain_xy``): ``v0 + v1`` limited to
    ``max_norm``, ``v0`` (the position P part) first. Branches as PX4's, in its order."""
    sx, sy = v0x + v1x, v0y + v1y
    over = np.hypot(sx, sy) > max_norm
    if not over.any():
        return sx, sy
    n0 = np.hypot(v0x, v0y)
    n1 = np.hypot(v1x, v1y)
    along_v0 = over & ((n0 >= max_norm) | (np.hypot(v1x - v0x, v1y - v0y) < 0.001))
    along_v1 = over & ~along_v0 & (n0 < 0.001)
    solve = over & ~along_v0 & ~along_v1
    n0s = np.where(along_v0, n0, 1.0)
    n1s = np.where(along_v1 | solve, n1, 1.0)
    ox, oy = _select(along_v0, (v0x / n0s * max_norm, v0y / n0s * max_norm), (sx, sy))
    if along_v1.any():
        ox, oy = _select(along_v1, (v1x / n1s * max_norm, v1y / n1s * max_norm), (ox, oy))
    if solve.any():
        ux, uy = v1x / n1s, v1y / n1s
        m = ux * v0x + uy * v0y
        c = v0x * v0x + v0y * v0y - max_norm * max_norm
        s = -m + np.sqrt(np.maximum(m * m - c, 0.0))
        ox, oy = _select(solve, (v0x + ux * s, v0y + uy * s), (ox, oy))
    return ox, oy


def _q_from_rotmat_columns(x, y, z):  # type: ignore[no-untyped-def]
    m00, m10, m20 = x
    m01, m11, m21 = y
    m02, m12, m22 = z
    tr = m00 + m11 + m22
    s = 2.0 * np.sqrt(np.maximum(tr + 1.0, 1e-300))
    q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    b0 = tr > 0.0
    if b0.all():
        return q
    b1 = ~b0 & (m00 > m11) & (m00 > m22)
    b2 = ~b0 & ~b1 & (m11 > m22)
    b3 = ~b0 & ~b1 & ~b2
    if b1.any():
        s = 2.0 * np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300))
        q = _select(b1, ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s), q)
    if b2.any():
        s = 2.0 * np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300))
        q = _select(b2, ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s), q)
    if b3.any():
        s = 2.0 * np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300))
        q = _select(b3, ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s), q)
    return _qcanon(q)


def _body_z_to_quat(body_z, yaw_rad: np.ndarray):  # type: ignore[no-untyped-def]
    """PX4 bodyzToAttitude, vectorized (``px4_control.body_z_to_quat``)."""
    y_c = (-np.sin(yaw_rad), np.cos(yaw_rad), 0.0)
    bx = _cross(y_c, body_z)
    flip = body_z[2] < 0.0
    if flip.any():
        bx = tuple(np.where(flip, -c, c) for c in bx)
    n = np.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    degenerate = n <= 1e-6
    if degenerate.any():
        n = np.where(degenerate, 1.0, n)
        bx = _select(degenerate, (0.0, 0.0, 1.0), (bx[0] / n, bx[1] / n, bx[2] / n))
    else:
        bx = (bx[0] / n, bx[1] / n, bx[2] / n)
    by = _cross(body_z, bx)
    return _q_from_rotmat_columns(bx, by, body_z)


def _attitude_rate_setpoint(q, q_sp, gain, yaw_weight: float):  # type: ignore[no-untyped-def]
    """PX4 AttitudeControl, vectorized (``px4_control.attitude_rate_setpoint``): body rates FLU, rad/s."""
    w_yaw, k_yaw = yaw_weight_and_gain(gain[2], yaw_weight)
    qd_red = _q_from_two_vectors(_qz_axis(q), _qz_axis(q_sp))
    degenerate = (np.abs(qd_red[1]) > 1.0 - 1e-5) | (np.abs(qd_red[2]) > 1.0 - 1e-5)
    qd_red = _select(degenerate, q_sp, _qmul(qd_red, q))
    q_mix = _qcanon_body(_qmul(_qconj(qd_red), q_sp))
    w = np.minimum(np.maximum(q_mix[0], -1.0), 1.0)
    z = np.minimum(np.maximum(q_mix[3], -1.0), 1.0)
    qd = _qmul(qd_red, (np.cos(w_yaw * np.arccos(w)), 0.0, 0.0, np.sin(w_yaw * np.arcsin(z))))
    qe = _qcanon_body(_qmul(_qconj(q), qd))
    return (2.0 * qe[1] * gain[0], 2.0 * qe[2] * gain[1], 2.0 * qe[3] * k_yaw)


def _col(values: tuple[float, ...]) -> np.ndarray:
    """Per-axis constants as a column, to scale component-first blocks."""
    return np.array(values, dtype=float).reshape(-1, 1)


# --- controller ----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class BatchedPx4Output:
    """One controller step for N vehicles (rows are vehicles)."""

    rate_sp_flu_rad_s: np.ndarray  # (N, 3)
    thrust_n: np.ndarray  # (N,)
    acc_sp_enu_m_s2: np.ndarray  # (N, 3)
    vel_sp_enu_m_s: np.ndarray  # (N, 3)
    quat_sp_enu_flu: np.ndarray  # (N, 4)


class BatchedPx4Controller:
    """``Px4Controller`` for N vehicles: ``step(...) -> BatchedPx4Output`` and ``reset(mask)``.

    The state (velocity integrator, low-passed velocity derivative and the previous velocity) is per
    vehicle. The gains, mass and hover thrust are shared: the controller is the same firmware on every
    vehicle, whatever the vehicle's true mass.

    Finite inputs only: training never sends NaN, so the twin has none of the scalar port's NaN
    semantics (a NaN setpoint component as "not controlled", a NaN yaw holding the heading) nor its
    refusal of invalid inputs; a NaN here propagates into the outputs and the integrator.
    """

    def __init__(
        self, n: int, gains: Px4Gains, mass_kg: float, hover_thrust_norm: float, profile: str = "px4"
    ) -> None:
        if not 0.0 < hover_thrust_norm < 1.0:
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {hover_thrust_norm}")
        g = gains
        vel_scale = velocity_gain_scale(profile, mass_kg)
        self.n = n
        self.gains = gains
        self.hover_thrust_n = mass_kg * GRAVITY_M_S2
        self.max_thrust_n = self.hover_thrust_n / hover_thrust_norm
        self.thr_min_n = g.MPC_THR_MIN * self.max_thrust_n
        self.thr_max_n = g.MPC_THR_MAX * self.max_thrust_n
        self.thr_xy_margin_n = g.MPC_THR_XY_MARG * self.max_thrust_n
        self._pos_p = _col((g.MPC_XY_P, g.MPC_XY_P, g.MPC_Z_P))
        self._vel_p = vel_scale * _col((g.MPC_XY_VEL_P_ACC, g.MPC_XY_VEL_P_ACC, g.MPC_Z_VEL_P_ACC))
        self._vel_i = vel_scale * _col((g.MPC_XY_VEL_I_ACC, g.MPC_XY_VEL_I_ACC, g.MPC_Z_VEL_I_ACC))
        self._vel_d = vel_scale * _col((g.MPC_XY_VEL_D_ACC, g.MPC_XY_VEL_D_ACC, g.MPC_Z_VEL_D_ACC))
        self._att_p = (g.MC_ROLL_P, g.MC_PITCH_P, g.MC_YAW_P)
        rate_max = (g.MC_ROLLRATE_MAX, g.MC_PITCHRATE_MAX, g.MC_YAWRATE_MAX)
        self._rate_max = _col(tuple(math.radians(v) for v in rate_max))
        self._tilt_max_rad = math.radians(g.MPC_TILTMAX_AIR)
        self._vel_int = np.zeros((3, n))  # ENU, m/s^2
        self._vel_dot = np.zeros((3, n))  # ENU, m/s^2
        self._vel_prev = np.zeros((3, n))  # ENU, m/s
        self._has_prev = np.zeros(n)  # 1.0 once a previous velocity exists (0.0 after reset)

    @property
    def vel_int_enu_m_s2(self) -> np.ndarray:
        """The velocity integrator (N, 3), a view."""
        return self._vel_int.T

    def reset(self, mask: Mask = None) -> None:
        """Clear the integrator and the derivative filter of all vehicles, or of the masked ones."""
        m = as_mask(mask, self.n)
        self._vel_int[:, m] = 0.0
        self._vel_dot[:, m] = 0.0
        self._vel_prev[:, m] = 0.0
        self._has_prev[m] = 0.0

    def _thrust_vector(self, ax, ay, az):  # type: ignore[no-untyped-def]
        """Acceleration setpoint (ENU) -> tilt-limited thrust vector (N, ENU), before saturation."""
        n = np.sqrt(ax**2 + ay**2 + GRAVITY_M_S2**2)
        bx, by, bz = ax / n, ay / n, GRAVITY_M_S2 / n
        # limit_tilt
        cos_max = math.cos(self._tilt_max_rad)
        tilted = bz < cos_max
        if tilted.any():
            sin_max = math.sin(self._tilt_max_rad)
            h = np.hypot(bx, by)
            has_h = h > 1e-9
            h_safe = np.where(has_h, h, 1.0)
            hx = np.where(has_h, bx / h_safe, 1.0)
            hy = np.where(has_h, by / h_safe, 0.0)
            bx, by, bz = _select(tilted, (sin_max * hx, sin_max * hy, cos_max), (bx, by, bz))
        collective = np.maximum(self.hover_thrust_n * (1.0 + az / GRAVITY_M_S2) / bz, self.thr_min_n)
        return bx * collective, by * collective, bz * collective

    def _saturate(self, tx, ty, tz):  # type: ignore[no-untyped-def]
        """PX4's vertical-priority thrust saturation with the horizontal margin (MPC_THR_XY_MARG)."""
        thr_max = self.thr_max_n
        xy = np.hypot(tx, ty)
        allocated_xy = np.minimum(xy, self.thr_xy_margin_n)
        tz = np.minimum(tz, np.sqrt(np.maximum(thr_max**2 - allocated_xy**2, 0.0)))
        xy_max = np.sqrt(np.maximum(thr_max**2 - tz**2, 0.0))
        over = xy > xy_max
        if over.any():
            xy_safe = np.where(over, xy, 1.0)
            tx, ty = _select(over, (tx * xy_max / xy_safe, ty * xy_max / xy_safe), (tx, ty))
        return tx, ty, tz

    def step(
        self,
        pos_enu_m: np.ndarray,
        vel_enu_m_s: np.ndarray,
        quat_enu_flu: np.ndarray,
        pos_sp_enu_m: np.ndarray,
        yaw_sp_rad: np.ndarray | float,
        dt_s: float,
        vel_ff_enu_m_s: np.ndarray | None = None,
        acc_ff_enu_m_s2: np.ndarray | None = None,
    ) -> BatchedPx4Output:
        """One control tick: states (N, 3) / (N, 4); setpoints and feed-forwards (N, 3) or (3,), yaw (N,)
        or scalar; ``dt_s`` the tick. None feed-forward is zero (``PositionSetpoint``'s defaults)."""
        g = self.gains
        n = self.n
        pos, vel, quat = _rows(pos_enu_m, 3), _rows(vel_enu_m_s, 3), _rows(quat_enu_flu, 4)
        if pos.shape != (3, n) or vel.shape != (3, n) or quat.shape != (4, n):
            raise ValueError(f"states must be (N, 3), (N, 3), (N, 4) with N = {n}")
        # position P -> velocity setpoint, limited (ControlMath::constrainXY: the P part first)
        vel_sp_pos = self._pos_p * (_rows(pos_sp_enu_m, 3) - pos)
        vel_sp = vel_sp_pos if vel_ff_enu_m_s is None else _rows(vel_ff_enu_m_s, 3) + vel_sp_pos
        p0x, p0y = vel_sp_pos[0], vel_sp_pos[1]
        vsx, vsy = _constrain_xy(p0x, p0y, vel_sp[0] - p0x, vel_sp[1] - p0y, g.MPC_XY_VEL_MAX)
        vsz = np.minimum(np.maximum(vel_sp[2], -g.MPC_Z_VEL_MAX_DN), g.MPC_Z_VEL_MAX_UP)
        vel_sp = np.stack((vsx, vsy, vsz))
        # velocity derivative, low-passed (not on the first step after a reset)
        vd = self._vel_dot
        if dt_s > 0.0:
            alpha = dt_s / (dt_s + 1.0 / (2 * math.pi * g.MPC_VELD_LP)) * self._has_prev
            vd += alpha * ((vel - self._vel_prev) / dt_s - vd)
        self._vel_prev[:] = vel
        self._has_prev[:] = 1.0
        # velocity PID -> acceleration setpoint -> thrust vector
        vel_err = vel_sp - vel
        vi = self._vel_int
        np.minimum(np.maximum(vi[2], -GRAVITY_M_S2), GRAVITY_M_S2, out=vi[2])  # PX4: before use
        acc_sp = self._vel_p * vel_err + vi - self._vel_d * vd
        if acc_ff_enu_m_s2 is not None:
            acc_sp = _rows(acc_ff_enu_m_s2, 3) + acc_sp
        ax, ay, az = acc_sp
        tx, ty, tz = self._thrust_vector(ax, ay, az)
        # anti-windup, vertical: on the unsaturated vertical thrust, before the saturation (as PX4)
        ez = vel_err[2]
        stop_z = ((tz >= self.thr_max_n - 1e-9) & (ez >= 0.0)) | ((tz <= self.thr_min_n + 1e-9) & (ez <= 0.0))
        vel_err[2] = np.where(stop_z, 0.0, ez)
        tx, ty, tz = self._saturate(tx, ty, tz)
        # anti-windup, horizontal (tracking): unwind what the saturated thrust cannot produce
        k = GRAVITY_M_S2 / self.hover_thrust_n
        ax_p, ay_p = tx * k, ty * k
        kv_xy = float(self._vel_p[0, 0])
        unwind = ax**2 + ay**2 > ax_p**2 + ay_p**2
        if kv_xy > 0.0 and unwind.any():
            arw = 2.0 / kv_xy
            ex, ey = vel_err[0], vel_err[1]
            unwound = (ex - arw * (ax - ax_p), ey - arw * (ay - ay_p))
            vel_err[0], vel_err[1] = _select(unwind, unwound, (ex, ey))
        vi += vel_err * self._vel_i * dt_s
        # attitude setpoint from the thrust direction and yaw; attitude P -> body rates
        thrust_n = np.sqrt(tx**2 + ty**2 + tz**2)
        no_thrust = thrust_n <= 1e-6
        if no_thrust.any():
            t_safe = np.where(no_thrust, 1.0, thrust_n)
            body_z = _select(no_thrust, (0.0, 0.0, 1.0), (tx / t_safe, ty / t_safe, tz / t_safe))
        else:
            body_z = (tx / thrust_n, ty / thrust_n, tz / thrust_n)
        yaw_sp = np.broadcast_to(np.asarray(yaw_sp_rad, dtype=float), (n,))
        q_sp = _body_z_to_quat(body_z, yaw_sp)
        rate = np.stack(_attitude_rate_setpoint(tuple(quat), q_sp, self._att_p, g.MC_YAW_WEIGHT))
        rate_sp = np.minimum(np.maximum(rate, -self._rate_max), self._rate_max)
        return BatchedPx4Output(
            rate_sp_flu_rad_s=rate_sp.T,
            thrust_n=thrust_n,
            acc_sp_enu_m_s2=acc_sp.T,
            vel_sp_enu_m_s=vel_sp.T,
            quat_sp_enu_flu=np.stack(np.broadcast_arrays(*q_sp)).T,
        )


def _desaturation_gain_rows(u: np.ndarray, d: np.ndarray, u_max: float) -> np.ndarray:
    """``px4_onboard._desaturation_gain`` for (4, M) commands along a (4, 1) vector -> (M,)."""
    k = np.where(u < 0.0, (0.0 - u) / d, np.where(u > u_max, (u_max - u) / d, 0.0))
    return np.minimum(k.min(axis=0), 0.0) + np.maximum(k.max(axis=0), 0.0)


def _desaturate_rows(u: np.ndarray, d: np.ndarray, u_max: float, increase_only: bool) -> np.ndarray:
    """``px4_onboard._desaturate`` (PX4's desaturateActuators) for (4, M) commands."""
    gain = _desaturation_gain_rows(u, d, u_max)
    refused = gain < 0.0 if increase_only else None  # these vehicles keep their commands, both passes
    if refused is not None and refused.any():
        gain = np.where(refused, 0.0, gain)
    else:
        refused = None
    u = u + gain * d
    gain = 0.5 * _desaturation_gain_rows(u, d, u_max)
    if refused is not None:
        gain = np.where(refused, 0.0, gain)
    return u + gain * d


def _rows_out_of_range(u: np.ndarray) -> np.ndarray:
    """Indices of the vehicles with a motor command outside [0, 1] (cheap when there is none)."""
    if u.min() >= 0.0 and u.max() <= 1.0:
        return _NO_ROWS
    return np.flatnonzero(((u < 0.0) | (u > 1.0)).any(axis=0))


_NO_ROWS = np.zeros(0, dtype=np.intp)


def _allocate(
    torque_frd: np.ndarray, thrust: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(motor commands (4, N), the vehicles some limit touched (M,), their unallocated torque (3, M) and
    thrust (M,)); every other vehicle's demand was mixed exactly."""
    roll, pitch, yaw = torque_frd
    r = MIX_ROLL_PITCH * roll
    p = MIX_ROLL_PITCH * pitch
    u = np.empty((4, len(roll)))
    u[0] = thrust - r + p
    u[1] = thrust + r - p
    u[2] = thrust + r + p
    u[3] = thrust - r - p
    rp_rows = _rows_out_of_range(u)
    if rp_rows.size:  # mixAirmodeDisabled
        v = _desaturate_rows(u[:, rp_rows], _THRUST_Z_MIX, 1.0, True)
        v = _desaturate_rows(v, _ROLL_MIX, 1.0, False)
        u[:, rp_rows] = _desaturate_rows(v, _PITCH_MIX, 1.0, False)
    u += _YAW_MIX * yaw  # mixYaw
    yaw_rows = _rows_out_of_range(u)
    if yaw_rows.size:
        v = _desaturate_rows(u[:, yaw_rows], _YAW_MIX, _YAW_MAX, False)
        v = _desaturate_rows(v, _THRUST_Z_MIX, 1.0, True)
        u[:, yaw_rows] = np.minimum(np.maximum(v, 0.0), 1.0)
    if not (rp_rows.size or yaw_rows.size):
        return u, _NO_ROWS, np.zeros((3, 0)), np.zeros(0)
    rows = np.union1d(rp_rows, yaw_rows)
    u1, u2, u3, u4 = u[:, rows]
    s12, d12, s34, d34 = u1 + u2, u1 - u2, u3 + u4, u3 - u4
    unallocated = np.stack(
        (
            roll[rows] - (d34 - d12) * (0.5 * MIX_ROLL_PITCH),
            pitch[rows] - (d12 + d34) * (0.5 * MIX_ROLL_PITCH),
            yaw[rows] - (s12 - s34) * 0.25,
        )
    )
    return u, rows, unallocated, thrust[rows] - (s12 + s34) * 0.25


def allocate_rows(
    torque_frd: np.ndarray, thrust_norm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sim.px4_onboard.allocate`` for N vehicles: normalized torques FRD (3, N) and thrust (N,) in
    [0, 1] -> motor commands (4, N) in [0, 1] (PX4 motor order), unallocated torque (3, N) and
    unallocated thrust (N,).

    PX4's sequential desaturation (MC_AIRMODE = 0) runs only on the vehicles with a motor out of range,
    with the scalar code's arithmetic in the same order: the results agree bit for bit (the unallocated
    torque and thrust are exactly 0 where no limit was touched, as in the scalar code).
    """
    torque = np.asarray(torque_frd, dtype=float)
    thrust = np.broadcast_to(np.asarray(thrust_norm, dtype=float), torque.shape[1:])
    u, rows, unallocated_rows, thrust_rows = _allocate(torque, thrust)
    unallocated = np.zeros(torque.shape)
    unallocated[:, rows] = unallocated_rows
    unallocated_thrust = np.zeros(thrust.shape)
    unallocated_thrust[rows] = thrust_rows
    return u, unallocated, unallocated_thrust


def saturation_flags_rows(unallocated_torque: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sim.px4_onboard.saturation_flags`` for (3, N): (positive, negative) saturation, each (3, N) bool."""
    failed = (unallocated_torque * unallocated_torque).sum(axis=0) >= TORQUE_ACHIEVED_NORM_SQ
    return (unallocated_torque > ALLOC_FLT_EPSILON) & failed, (
        unallocated_torque < -ALLOC_FLT_EPSILON
    ) & failed


def mix_rows(torque_frd: np.ndarray, thrust_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sim.px4_onboard.mix`` for N vehicles: (motor commands (4, N), whether each demand was not
    achieved (N,))."""
    u, unallocated, thrust = allocate_rows(torque_frd, thrust_norm)
    failed = (unallocated * unallocated).sum(axis=0) >= TORQUE_ACHIEVED_NORM_SQ
    return u, failed | (thrust * thrust >= TORQUE_ACHIEVED_NORM_SQ)


_YAW_MIX = _col(tuple(f[2] for f in MIX_FACTORS))  # the normalized mix's columns, (4, 1)
_ROLL_MIX = _col(tuple(f[0] for f in MIX_FACTORS))
_PITCH_MIX = _col(tuple(f[1] for f in MIX_FACTORS))
_THRUST_Z_MIX = _col((-1.0, -1.0, -1.0, -1.0))


# --- simulator -------------------------------------------------------------------------------------
class BatchedQuadSim:
    """N simulated vehicles: ``QuadrotorSim`` + ``Px4Onboard``, vectorized in numpy (float64).

    Per vehicle, two parameters can be randomized: ``mass_scale`` (true mass = nominal * scale; the
    inertia stays nominal) and ``drag_scale`` (multiplies both drag terms). Set them with
    :meth:`set_scales` before :meth:`reset`, which spins the rotors at the vehicle's own hover speed.

    State arrays (N, ...) are views of the internal component-first storage, updated in place by
    :meth:`step` (copy what you keep): ``pos_enu_m``, ``vel_enu_m_s``, ``quat_enu_flu``,
    ``rate_flu_rad_s``, ``omega_rotor_rad_s`` (N, 4, motors in PX4 order) and ``t_s`` (N,), each
    vehicle's own time since its reset.
    """

    def __init__(
        self,
        n: int,
        params: QuadrotorParams,
        rate_gains: RateGains,
        *,
        physics_rate_hz: float = 240.0,
        drag: DragModel | None = None,
        dterm_cutoff_hz: float = 30.0,
    ) -> None:
        self.n = n
        self.params = params
        self.rate_gains = rate_gains
        self.dt_s = 1.0 / physics_rate_hz
        self.drag = drag
        self._motor_alpha = 1.0 - math.exp(-self.dt_s / params.motor_time_constant_s)
        self._dterm_alpha = self.dt_s / (self.dt_s + 1.0 / (2 * math.pi * dterm_cutoff_hz))
        self._rate_p, self._rate_i = _col(rate_gains.p), _col(rate_gains.i)
        self._rate_d, self._rate_int_lim = _col(rate_gains.d), _col(rate_gains.int_lim)
        self._inertia = _col(params.inertia_kg_m2)
        # rotor speeds^2 -> (torque FLU x, y, z in N m, collective thrust in N): rotor thrust k_f w^2 at
        # the rotor positions (FLU), reaction torque k_m w^2 (a CCW prop turns the body clockwise, -z)
        rotor_pos_flu = MOTOR_POSITIONS_FRD_UNIT * params.arm_length_m * np.array([1.0, -1.0, -1.0])
        kf, km = params.thrust_coeff_n_s2, params.torque_coeff_nm_s2
        self._allocation = np.stack(
            (kf * rotor_pos_flu[:, 1], -kf * rotor_pos_flu[:, 0], -km * MOTOR_SPIN_CCW, np.full(4, kf))
        )
        self.mass_scale = np.ones(n)
        self.drag_scale = np.ones(n)
        self._pos = np.zeros((3, n))
        self._vel = np.zeros((3, n))
        self._quat = np.zeros((4, n))
        self._rate = np.zeros((3, n))  # body FLU, rad/s
        self._omega = np.zeros((4, n))  # rotor speeds, rad/s
        self.t_s = np.zeros(n)
        # onboard rate loop (FRD) and the latched offboard command
        self._integral = np.zeros((3, n))
        self._rate_prev_frd = np.zeros((3, n))
        self._rate_dot_frd = np.zeros((3, n))
        self._has_prev = np.zeros(n)
        self._saturation_positive = np.zeros((3, n), dtype=bool)  # the allocator's, per axis (FRD)
        self._saturation_negative = np.zeros((3, n), dtype=bool)
        self._any_saturation = False
        self._cmd_rate_frd = np.zeros((3, n))
        self._cmd_thrust_norm = np.zeros(n)
        self.reset()

    # --- state views ---------------------------------------------------------------------------
    @property
    def pos_enu_m(self) -> np.ndarray:
        return self._pos.T

    @property
    def vel_enu_m_s(self) -> np.ndarray:
        return self._vel.T

    @property
    def quat_enu_flu(self) -> np.ndarray:
        return self._quat.T

    @property
    def rate_flu_rad_s(self) -> np.ndarray:
        return self._rate.T

    @property
    def omega_rotor_rad_s(self) -> np.ndarray:
        return self._omega.T

    @property
    def mass_kg(self) -> np.ndarray:
        return self.params.mass_kg * self.mass_scale

    @property
    def hover_thrust_norm(self) -> np.ndarray:
        """Each vehicle's normalized hover thrust (its own mass over the four rotors' full thrust)."""
        return self.mass_kg * GRAVITY_M_S2 / (4 * self.params.rotor_max_thrust_n)

    @property
    def crashed(self) -> np.ndarray:
        """Vehicles below the ground (z < 0) or with a non-finite state: (N,) bool."""
        finite = np.isfinite(self._pos).all(axis=0) & np.isfinite(self._quat).all(axis=0)
        return ~finite | (self._pos[2] < 0.0)

    # --- lifecycle -----------------------------------------------------------------------------
    def set_scales(
        self,
        mask: Mask = None,
        *,
        mass_scale: np.ndarray | float | None = None,
        drag_scale: np.ndarray | float | None = None,
    ) -> None:
        """Per-vehicle parameter randomization of the masked vehicles (call before :meth:`reset`)."""
        m = as_mask(mask, self.n)
        if mass_scale is not None:
            self.mass_scale[m] = mass_scale
        if drag_scale is not None:
            self.drag_scale[m] = drag_scale

    def reset(
        self,
        mask: Mask = None,
        pos_enu_m: np.ndarray | None = None,
        quat_enu_flu: np.ndarray | None = None,
        vel_enu_m_s: np.ndarray | None = None,
        rate_flu_rad_s: np.ndarray | None = None,
        t_s: float = 0.0,
        rotors_at_hover: bool = True,
    ) -> None:
        """Place the masked vehicles (values (3,) or (M, 3), M the masked count), as ``QuadrotorSim.reset``.

        With ``rotors_at_hover`` the rotors spin at the vehicle's hover speed and the latched command is
        zero rates at hover thrust; the onboard rate loop is reset. The other vehicles are untouched.
        """
        m = as_mask(mask, self.n)
        self._pos[:, m] = _rows([0.0, 0.0, 1.0] if pos_enu_m is None else pos_enu_m, 3)
        self._quat[:, m] = _rows([1.0, 0.0, 0.0, 0.0] if quat_enu_flu is None else quat_enu_flu, 4)
        self._vel[:, m] = _rows([0.0, 0.0, 0.0] if vel_enu_m_s is None else vel_enu_m_s, 3)
        self._rate[:, m] = _rows([0.0, 0.0, 0.0] if rate_flu_rad_s is None else rate_flu_rad_s, 3)
        self.t_s[m] = t_s
        self._integral[:, m] = 0.0
        self._rate_prev_frd[:, m] = 0.0
        self._rate_dot_frd[:, m] = 0.0
        self._has_prev[m] = 0.0
        self._saturation_positive[:, m] = False
        self._saturation_negative[:, m] = False
        self._any_saturation = bool(self._saturation_positive.any() or self._saturation_negative.any())
        hover = self.hover_thrust_norm[m]
        self._omega[:, m] = self.params.max_omega_rad_s * np.sqrt(hover) if rotors_at_hover else 0.0
        self._cmd_rate_frd[:, m] = 0.0
        self._cmd_thrust_norm[m] = hover if rotors_at_hover else 0.0

    def set_command(self, rate_frd_rad_s: np.ndarray, thrust_norm: np.ndarray) -> None:
        """Latch the offboard setpoints: body rates FRD (N, 3), rad/s, and normalized thrust (N,)."""
        rate = np.asarray(rate_frd_rad_s, dtype=float)
        thrust = np.asarray(thrust_norm, dtype=float)
        if not (np.isfinite(rate).all() and np.isfinite(thrust).all()):
            raise ValueError("non-finite onboard command")
        self._cmd_rate_frd[:] = _rows(rate, 3)
        self._cmd_thrust_norm[:] = thrust

    # --- physics -------------------------------------------------------------------------------
    def _rate_loop(self, rate_frd: np.ndarray) -> np.ndarray:
        """PX4 MulticopterRateControl on body rates FRD (3, N) -> normalized torques (``RateController``),
        unclamped; the integrator stops per axis and direction where the previous allocation saturated."""
        dt = self.dt_s
        rd, integ = self._rate_dot_frd, self._integral
        rd += (self._dterm_alpha * self._has_prev) * ((rate_frd - self._rate_prev_frd) / dt - rd)
        self._rate_prev_frd[:] = rate_frd
        self._has_prev[:] = 1.0
        err = self._cmd_rate_frd - rate_frd
        torque = self._rate_p * err + integ - self._rate_d * rd
        if not math.isfinite(torque.sum()):  # MulticopterRateControl publishes 0 for a non-finite torque
            torque = np.where(np.isfinite(torque), torque, 0.0)
        if self._any_saturation:  # rate_control.cpp updateIntegral: not towards a saturated direction
            sat_pos, sat_neg = self._saturation_positive, self._saturation_negative
            err = np.where((sat_pos & (err > 0.0)) | (sat_neg & (err < 0.0)), 0.0, err)
        x = err / _I_FACTOR_SCALE
        i_factor = np.maximum(0.0, 1.0 - x * x)
        lim = self._rate_int_lim
        updated = np.minimum(np.maximum(integ + i_factor * self._rate_i * err * dt, -lim), lim)
        if math.isfinite(updated.sum()):
            integ[:] = updated
        else:  # a NaN never reaches the integrator (rate_control.cpp)
            integ[:] = np.where(np.isfinite(updated), updated, integ)
        return torque

    def _set_saturation(self, rows: np.ndarray, unallocated: np.ndarray) -> None:
        """The allocator's status for the next rate-loop step (MulticopterRateControl::Run)."""
        if self._any_saturation:
            self._saturation_positive.fill(False)
            self._saturation_negative.fill(False)
        self._any_saturation = bool(rows.size)
        if rows.size:
            pos, neg = saturation_flags_rows(unallocated)
            self._saturation_positive[:, rows] = pos
            self._saturation_negative[:, rows] = neg

    def step(self, n_steps: int = 1, wind_fn: WindFn | None = None) -> None:
        """Advance ``n_steps`` physics steps under the latched commands.

        ``wind_fn(t_s)`` gives the wind (N, 3) ENU, m/s, at each vehicle's own time; None is still air.
        """
        pr = self.params
        dt = self.dt_s
        w_max, w_min = pr.max_omega_rad_s, pr.min_omega_rad_s
        inertia = self._inertia
        mass = self.mass_kg
        thrust_cmd = np.minimum(np.maximum(self._cmd_thrust_norm, 0.0), 1.0)
        drag = self.drag
        if drag is not None:
            k_bluff_kg_m = drag.bluff_coeff_kg_m * self.drag_scale
            k_ind_kg_rad = drag.induced_coeff_kg_rad * self.drag_scale
        frd = _col((1.0, -1.0, -1.0))
        pos, vel, quat, rate, omega, t_s = self._pos, self._vel, self._quat, self._rate, self._omega, self.t_s
        rot = np.empty((3, 3, self.n))  # body FLU -> world ENU
        force_b = np.empty((3, self.n))  # body FLU, N
        for _ in range(n_steps):
            _rotmat(quat, out=rot)
            # onboard: rate loop (FRD) and mixer, then motors (first order, idle and max speed)
            u, rows, unallocated, _ = _allocate(self._rate_loop(rate * frd), thrust_cmd)
            self._set_saturation(rows, unallocated)
            omega += self._motor_alpha * (np.minimum(np.maximum(w_max * np.sqrt(u), w_min), w_max) - omega)
            wrench = np.einsum("ij,jn->in", self._allocation, omega * omega)  # torque FLU, N m; thrust, N
            force_b[0] = 0.0
            force_b[1] = 0.0
            force_b[2] = wrench[3]
            if drag is not None:  # Craig et al. on the relative air velocity R^T (wind - v), body frame
                air_w = -vel if wind_fn is None else np.asarray(wind_fn(t_s), dtype=float).T - vel
                air_b = np.einsum("jin,jn->in", rot, air_w)
                k_b = k_bluff_kg_m * np.sqrt((air_b * air_b).sum(axis=0))
                k_h = k_b + k_ind_kg_rad * omega.sum(axis=0)
                force_b[0] = k_h * air_b[0]
                force_b[1] = k_h * air_b[1]
                force_b[2] += k_b * air_b[2]
            # rigid body, Bullet's order: velocities from forces, then positions and orientation
            acc = np.einsum("ijn,jn->in", rot, force_b) / mass
            acc[2] -= GRAVITY_M_S2
            vel += acc * dt
            gyro = _cross_rows(rate, inertia * rate)  # w x I w
            rate += (wrench[:3] - gyro) / inertia * dt
            pos += dt * vel
            quat[:] = _integrate_quat(quat, rate, dt)
            t_s += dt


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def _cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of component-first (3, N) blocks."""
    return np.einsum("ijk,jn,kn->in", _LEVI_CIVITA, a, b)


def _rotmat(quat: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rotation matrices (3, 3, N) of quaternions (4, N), as Bullet's ``btMatrix3x3::setRotation``."""
    qw, qx, qy, qz = quat
    qs = quat[1:] * (2.0 / (quat * quat).sum(axis=0))
    wxs, wys, wzs = qw * qs
    xxs, xys, xzs = qx * qs
    yys, yzs = qy * qs[1:]
    zzs = qz * qs[2]
    out[0, 0], out[0, 1], out[0, 2] = 1.0 - (yys + zzs), xys - wzs, xzs + wys
    out[1, 0], out[1, 1], out[1, 2] = xys + wzs, 1.0 - (xxs + zzs), yzs - wxs
    out[2, 0], out[2, 1], out[2, 2] = xzs - wys, yzs + wxs, 1.0 - (xxs + yys)
    return out


def _integrate_quat(quat: np.ndarray, rate_flu: np.ndarray, dt: float) -> np.ndarray:
    """``q * exp(w_body dt / 2)``, normalized: Bullet's exponential map (its Taylor form below 1e-3 rad/s)."""
    angle = np.sqrt((rate_flu * rate_flu).sum(axis=0))
    small = angle < 0.001
    if small.any():
        taylor = 0.5 * dt - (dt * dt * dt) * 0.020833333333 * angle * angle
        sinc = np.where(small, taylor, np.sin(0.5 * angle * dt) / np.where(small, 1.0, angle))
    else:
        sinc = np.sin(0.5 * angle * dt) / angle
    c = np.cos(angle * dt * 0.5)
    v = rate_flu * sinc
    qw, qv = quat[0], quat[1:]
    out = np.empty_like(quat)
    out[0] = qw * c - (qv * v).sum(axis=0)
    out[1:] = qw * v + qv * c + _cross_rows(qv, v)
    out /= np.sqrt((out * out).sum(axis=0))
    return out


# --- wind ------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class GustRanges:
    """Ranges ``(low, high)`` each vehicle's gust is drawn from (uniform); ``(v, v)`` fixes a value.

    The stages follow ``sim.wind.StepGust``: Low (``base_m_s``) until ``start_s``, Slope at ``slope_m_s2``
    up to ``top_m_s``, High with one dip, back to Low at ``end_s``; toward ``direction_deg`` (from +X,
    CCW). Turbulence: an Ornstein-Uhlenbeck speed component of std ``turbulence_m_s`` (at the top speed,
    scaled by mean speed / top speed) and correlation time ``turbulence_time_s``; 0 turns it off.
    """

    start_s: tuple[float, float] = (12.0, 12.0)
    base_m_s: tuple[float, float] = (0.0, 0.0)
    top_m_s: tuple[float, float] = (5.0, 5.0)
    slope_m_s2: tuple[float, float] = (5.0, 10.0)
    direction_deg: tuple[float, float] = (0.0, 0.0)
    dip_depth_m_s: tuple[float, float] = (0.0, 0.0)
    dip_duration_s: tuple[float, float] = (0.0, 0.0)
    dip_start_after_high_s: tuple[float, float] = (math.inf, math.inf)
    end_s: tuple[float, float] = (math.inf, math.inf)
    turbulence_m_s: float = 0.0
    turbulence_time_s: float = 0.5

    @classmethod
    def from_mission(cls, mission: MissionConfig) -> GustRanges:
        """The mission's gust (``sim.build.mission_gust``): fixed start, top speed and direction."""
        g = mission.gust
        return cls(
            start_s=(mission.calm_time_s, mission.calm_time_s),
            base_m_s=(g.base_speed_m_s[0], g.base_speed_m_s[1]),
            top_m_s=(mission.peak_speed_m_s, mission.peak_speed_m_s),
            slope_m_s2=(g.slope_m_s2[0], g.slope_m_s2[1]),
            direction_deg=(mission.direction_deg, mission.direction_deg),
            dip_depth_m_s=(g.dip_depth_m_s[0], g.dip_depth_m_s[1]),
            dip_duration_s=(g.dip_duration_s[0], g.dip_duration_s[1]),
            dip_start_after_high_s=(g.dip_start_after_high_s[0], g.dip_start_after_high_s[1]),
            turbulence_m_s=g.turbulence_m_s,
            turbulence_time_s=g.turbulence_time_s,
        )


def _draw(rng: np.random.Generator, bounds: tuple[float, float], m: int) -> np.ndarray:
    lo, hi = bounds
    if lo > hi:
        raise ValueError(f"range ({lo}, {hi}) has low > high")
    return np.full(m, float(lo)) if lo == hi else rng.uniform(lo, hi, size=m)


class BatchedGusts:
    """Per-vehicle step-like gusts (``StepGust`` semantics), optionally turbulent.

    ``velocities_enu_m_s(t_s)`` is a pure function of each vehicle's time and of the turbulence state;
    the turbulence (one Ornstein-Uhlenbeck speed per vehicle) moves only in :meth:`advance_turbulence`,
    which the caller runs once per physics step or once per control tick (the turbulence is then held
    over the tick). Starts calm (no gust) until :meth:`resample` or :meth:`set_from_step_gust`, the only
    ways to change the parameters: the per-vehicle parameter arrays are read-only.
    """

    _PARAMS = (
        "start_s",
        "base_m_s",
        "top_m_s",
        "slope_m_s2",
        "direction_deg",
        "dip_depth_m_s",
        "dip_duration_s",
        "dip_start_after_high_s",
        "end_s",
        "turbulence_std_m_s",
        "turbulence_time_s",
    )

    def __init__(self, n: int) -> None:
        self.n = n
        calm = {
            "start_s": math.inf,
            "slope_m_s2": 1.0,
            "dip_start_after_high_s": math.inf,
            "end_s": math.inf,
            "turbulence_time_s": 0.5,
        }
        self._set(np.ones(n, dtype=bool), {name: calm.get(name, 0.0) for name in self._PARAMS})
        self.turbulence_m_s = np.zeros(n)  # the current Ornstein-Uhlenbeck value (at the top speed), m/s

    def _set(self, m: np.ndarray, values: dict[str, np.ndarray | float]) -> None:
        for name, v in values.items():
            arr = np.array(getattr(self, name, np.zeros(self.n)), dtype=float)
            arr[m] = v
            arr.flags.writeable = False
            setattr(self, name, arr)
        # derived per-vehicle constants, for velocities_enu_m_s
        self.high_start_s = self.start_s + np.maximum(self.top_m_s - self.base_m_s, 0.0) / self.slope_m_s2
        self.high_start_s.flags.writeable = False
        self._dip_start_s = self.high_start_s + self.dip_start_after_high_s
        self._has_dip = self.dip_duration_s > 0.0
        self._turbulent = (self.turbulence_std_m_s > 0.0) & (self.top_m_s > 0.0)
        a = np.radians(self.direction_deg)
        self._unit_x, self._unit_y = np.cos(a), np.sin(a)

    @classmethod
    def from_step_gust(cls, gust: StepGust, n: int) -> BatchedGusts:
        """N copies of one ``StepGust`` (its mean profile: a sampled ``Turbulence`` is not carried over)."""
        out = cls(n)
        out.set_from_step_gust(None, gust)
        return out

    def set_from_step_gust(self, mask: Mask, gust: StepGust) -> None:
        m = as_mask(mask, self.n)
        values: dict[str, np.ndarray | float] = {name: getattr(gust, name) for name in self._PARAMS[:9]}
        self._set(m, {**values, "turbulence_std_m_s": 0.0})
        self.turbulence_m_s[m] = 0.0

    def resample(self, mask: Mask, rng: np.random.Generator, ranges: GustRanges) -> None:
        """Draw new gusts for the masked vehicles (for envs that reset)."""
        m = as_mask(mask, self.n)
        k = int(m.sum())
        values: dict[str, np.ndarray | float] = {
            name: _draw(rng, getattr(ranges, name), k) for name in self._PARAMS[:9]
        }
        if (values["slope_m_s2"] <= 0.0).any():  # type: ignore[operator]
            raise ValueError(f"slope_m_s2 must be positive, got range {ranges.slope_m_s2}")
        self._set(
            m,
            {
                **values,
                "turbulence_std_m_s": ranges.turbulence_m_s,
                "turbulence_time_s": ranges.turbulence_time_s,
            },
        )
        self.turbulence_m_s[m] = rng.standard_normal(k) * ranges.turbulence_m_s  # stationary start

    def advance_turbulence(self, dt_s: float, rng: np.random.Generator) -> None:
        """One exact Ornstein-Uhlenbeck step of ``dt_s`` for every vehicle."""
        a = np.exp(-dt_s / self.turbulence_time_s)
        noise = rng.standard_normal(self.n) * self.turbulence_std_m_s * np.sqrt(1.0 - a * a)
        self.turbulence_m_s = a * self.turbulence_m_s + noise

    def speeds_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """Mean speed (N,) of each vehicle's gust at its time ``t_s`` (N,), as ``StepGust.speed_m_s``."""
        t = np.asarray(t_s, dtype=float)
        high_t = self.high_start_s
        speed = np.where(t < high_t, self.base_m_s + self.slope_m_s2 * (t - self.start_s), self.top_m_s)
        dip_t = t - self._dip_start_s
        in_dip = self._has_dip & (dip_t >= 0.0) & (dip_t < self.dip_duration_s) & (t >= high_t)
        if in_dip.any():
            phase = np.where(in_dip, dip_t, 0.0) / np.where(in_dip, self.dip_duration_s, 1.0)
            dip = self.dip_depth_m_s * 0.5 * (1 - np.cos(2 * math.pi * phase))
            speed = np.where(in_dip, speed - dip, speed)
        speed = np.where((t < self.start_s) | (t >= self.end_s), self.base_m_s, speed)
        return np.maximum(speed, 0.0)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """Wind (N, 3) ENU, m/s, of each vehicle at its own time ``t_s`` (N,): a ``WindFn``."""
        speed = self.speeds_m_s(t_s)
        turbulent = self._turbulent
        if turbulent.any():
            gain = np.where(turbulent, speed / np.where(turbulent, self.top_m_s, 1.0), 0.0)
            speed = np.where(turbulent, np.maximum(speed + self.turbulence_m_s * gain, 0.0), speed)
        out = np.zeros((self.n, 3))
        out[:, 0] = self._unit_x * speed
        out[:, 1] = self._unit_y * speed
        return out


# --- builders (as sim.build.build_quadrotor and flowdrone_app.config.builders.build_px4) ------
def build_batched_quadrotor(cfg: FlowdroneConfig, n: int) -> BatchedQuadSim:
    from sim.build import drag_model, quadrotor_params

    return BatchedQuadSim(
        n,
        quadrotor_params(cfg.vehicle),
        RateGains.from_params(cfg.sim.rate_loop.model_dump()),
        physics_rate_hz=cfg.sim.physics_rate_hz,
        drag=drag_model(cfg.vehicle) if cfg.sim.drag else None,
    )


def build_batched_px4(cfg: FlowdroneConfig, n: int) -> BatchedPx4Controller:
    return BatchedPx4Controller(
        n,
        Px4Gains.from_params(cfg.controller.model_dump()),
        cfg.vehicle.mass_kg,
        cfg.vehicle.hover_thrust,
        cfg.controller.profile,
    )
