"""The batched twin of ``core.px4_control.Px4Controller``: N vehicles at once, for training.

Whoever changes ``px4_control.py`` changes this file with it: the same PX4 v1.15 position P ->
velocity PID -> tilt-limited, saturated thrust vector -> attitude P -> body-rate setpoint, vectorized
over vehicles (float64, no Python loop over them), term for term and mostly in the same order, so both
round alike to the last bits or so (``tests/test_batched.py`` and ``tests/test_px4_conformance.py`` hold
them to each other). Branches of the scalar code become per-vehicle masks; a branch that no vehicle takes
is skipped, which is most of the speed at small N.

Arrays are ``(N, 3)`` / ``(N, 4)`` / ``(N,)`` at the interface; inside, component-first (``core.batch``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.batch import Mask, as_mask, column, component_rows
from flowdrone_app.core.hover_thrust_estimator import HteParams
from flowdrone_app.core.hover_thrust_estimator_batched import BatchedHoverThrustEstimator
from flowdrone_app.core.px4_control import (
    FLT_EPSILON,
    GRAVITY_M_S2,
    HOVER_THRUST_BOUNDS,
    QUAT_TWO_VECTORS_EPS,
    Px4Gains,
    velocity_gain_scale,
    yaw_weight_and_gain,
)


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
        self,
        n: int,
        gains: Px4Gains,
        mass_kg: float,
        hover_thrust_norm: float,
        profile: str = "px4",
        hte: HteParams | None = None,
    ) -> None:
        if not 0.0 < hover_thrust_norm < 1.0:
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {hover_thrust_norm}")
        g = gains
        vel_scale = velocity_gain_scale(profile, mass_kg)
        self.n = n
        self.gains = gains
        nominal_n = mass_kg * GRAVITY_M_S2
        self.max_thrust_n = nominal_n / hover_thrust_norm
        self.nominal_hover_thrust_norm = hover_thrust_norm
        lo, hi = HOVER_THRUST_BOUNDS
        self._nominal_hover_thrust_n = nominal_n
        self._initial_hover_thrust_n = self.max_thrust_n * min(max(hover_thrust_norm, lo), hi)
        self.hover_thrust_n = np.full(n, self._initial_hover_thrust_n)  # per vehicle: update_hover_thrust
        self.hte = BatchedHoverThrustEstimator(n, hte, hover_thrust_norm) if hte is not None else None
        self._hte_prev = np.zeros((3, n))  # (v_z, body z_up, thrust sent) of the last tick
        self._hte_has_prev = np.zeros(n, dtype=bool)
        self._acc_sp_z = np.zeros(n)
        self.thr_min_n = g.MPC_THR_MIN * self.max_thrust_n
        self.thr_max_n = g.MPC_THR_MAX * self.max_thrust_n
        self.thr_xy_margin_n = g.MPC_THR_XY_MARG * self.max_thrust_n
        self._pos_p = column((g.MPC_XY_P, g.MPC_XY_P, g.MPC_Z_P))
        self._vel_p = vel_scale * column((g.MPC_XY_VEL_P_ACC, g.MPC_XY_VEL_P_ACC, g.MPC_Z_VEL_P_ACC))
        self._vel_i = vel_scale * column((g.MPC_XY_VEL_I_ACC, g.MPC_XY_VEL_I_ACC, g.MPC_Z_VEL_I_ACC))
        self._vel_d = vel_scale * column((g.MPC_XY_VEL_D_ACC, g.MPC_XY_VEL_D_ACC, g.MPC_Z_VEL_D_ACC))
        self._att_p = (g.MC_ROLL_P, g.MC_PITCH_P, g.MC_YAW_P)
        rate_max = (g.MC_ROLLRATE_MAX, g.MC_PITCHRATE_MAX, g.MC_YAWRATE_MAX)
        self._rate_max = column(tuple(math.radians(v) for v in rate_max))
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
        self.hover_thrust_n[m] = self._initial_hover_thrust_n
        self._acc_sp_z[m] = 0.0
        self._hte_prev[:, m] = 0.0
        self._hte_has_prev[m] = False
        if self.hte is not None:
            self.hte.reset(m)

    @property
    def kappa(self) -> np.ndarray:
        """``Px4Controller.kappa`` per vehicle (N,)."""
        return self.nominal_hover_thrust_norm / (self.hover_thrust_n / self.max_thrust_n)

    def update_hover_thrust(self, hover_thrust_norm: np.ndarray) -> None:
        """``Px4Controller.update_hover_thrust`` per vehicle (N,): bumpless, bounded to [0.05, 0.9]; a
        non-finite value (a vehicle whose estimate is not valid) is ignored."""
        h = np.asarray(hover_thrust_norm, dtype=float)
        ok = np.isfinite(h)
        lo, hi = HOVER_THRUST_BOUNDS
        previous = self.hover_thrust_n
        new = np.where(ok, self.max_thrust_n * np.clip(np.where(ok, h, 0.5), lo, hi), previous)
        a = self._acc_sp_z
        self._vel_int[2] += np.where(ok, (a + GRAVITY_M_S2) * previous / new - GRAVITY_M_S2 - a, 0.0)
        self.hover_thrust_n = new

    def _estimate_hover_thrust(
        self, vel: np.ndarray, quat: np.ndarray, dt_s: float, sent: np.ndarray | None
    ) -> None:
        """``Px4Controller._estimate_hover_thrust`` per vehicle."""
        assert self.hte is not None
        z_up = 1.0 - 2.0 * (quat[1] * quat[1] + quat[2] * quat[2])
        prev, has = self._hte_prev.copy(), self._hte_has_prev.copy()
        self._hte_prev[0], self._hte_prev[1] = vel[2], z_up
        self._hte_has_prev[:] = True
        if not has.any():
            return
        thrust = prev[2] if sent is None else np.asarray(sent, dtype=float)
        acc = (vel[2] - prev[0]) / dt_s if dt_s > 0.0 else np.full(self.n, np.nan)
        hover = self.hte.update(dt_s, acc, thrust * prev[1] / self.max_thrust_n, vel.T, active=has)
        if np.isfinite(hover).any():
            self.update_hover_thrust(hover)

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
        thrust_sent_n: np.ndarray | None = None,
    ) -> BatchedPx4Output:
        """One control tick: states (N, 3) / (N, 4); setpoints and feed-forwards (N, 3) or (3,), yaw (N,)
        or scalar; ``dt_s`` the tick. None feed-forward is zero (``PositionSetpoint``'s defaults).
        ``thrust_sent_n`` (N,): the thrust sent on the previous tick (None: this controller's output)."""
        g = self.gains
        n = self.n
        pos, vel, quat = (
            component_rows(pos_enu_m, 3),
            component_rows(vel_enu_m_s, 3),
            component_rows(quat_enu_flu, 4),
        )
        if pos.shape != (3, n) or vel.shape != (3, n) or quat.shape != (4, n):
            raise ValueError(f"states must be (N, 3), (N, 3), (N, 4) with N = {n}")
        if self.hte is not None:
            self._estimate_hover_thrust(vel, quat, dt_s, thrust_sent_n)
        # position P -> velocity setpoint, limited (ControlMath::constrainXY: the P part first)
        vel_sp_pos = self._pos_p * (component_rows(pos_sp_enu_m, 3) - pos)
        vel_sp = vel_sp_pos if vel_ff_enu_m_s is None else component_rows(vel_ff_enu_m_s, 3) + vel_sp_pos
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
            acc_sp = component_rows(acc_ff_enu_m_s2, 3) + acc_sp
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
        self._acc_sp_z = az.copy()
        self._hte_prev[2] = thrust_n
        return BatchedPx4Output(
            rate_sp_flu_rad_s=rate_sp.T,
            thrust_n=thrust_n,
            acc_sp_enu_m_s2=acc_sp.T,
            vel_sp_enu_m_s=vel_sp.T,
            quat_sp_enu_flu=np.stack(np.broadcast_arrays(*q_sp)).T,
        )
