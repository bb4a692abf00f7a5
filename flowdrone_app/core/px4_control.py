"""The PX4 multicopter position and attitude controllers, ported to Python (the ``baseline``).

What the companion computer runs in the paper: PX4's PositionControl (position P -> velocity PID
with anti-windup -> acceleration setpoint -> tilt-limited thrust vector) and AttitudeControl
(quaternion P control with reduced tilt-first error and yaw weight), ending in a body-rate setpoint
and a collective thrust. The body-rate loop and mixer that follow run on the Pixhawk (``sim/``).

Differences from PX4, all deliberate:
* it works in ENU / FLU (the paper's frames) instead of NED / FRD; the algebra is the same;
* thrust is in newtons (hover thrust = weight) instead of normalized units; the backend maps it to
  PX4's 0..1 with the hover-thrust calibration, which is linear, so the control law is unchanged;
* the velocity derivative (D term) is a low-passed finite difference of the velocity estimate
  (PX4 takes it from its estimator).

Pure: values in, values out, state only in the explicit integrator and filter (``reset()``).
The arithmetic is on plain floats (3-tuples): it runs every control tick and numpy's per-call
overhead on 3-vectors is larger than the work (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.types import PositionSetpoint, VehicleState

GRAVITY_M_S2 = 9.80665

V3 = tuple[float, float, float]
Q4 = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class Px4Gains:
    """PX4 parameters of the position and attitude controllers (PX4 names, PX4 units)."""

    MPC_XY_P: float
    MPC_Z_P: float
    MPC_XY_VEL_P_ACC: float
    MPC_XY_VEL_I_ACC: float
    MPC_XY_VEL_D_ACC: float
    MPC_Z_VEL_P_ACC: float
    MPC_Z_VEL_I_ACC: float
    MPC_Z_VEL_D_ACC: float
    MPC_XY_VEL_MAX: float
    MPC_Z_VEL_MAX_UP: float
    MPC_Z_VEL_MAX_DN: float
    MPC_TILTMAX_AIR: float  # deg
    MPC_THR_MIN: float
    MPC_THR_MAX: float
    MPC_THR_XY_MARG: float
    MPC_VELD_LP: float  # Hz
    MC_ROLL_P: float
    MC_PITCH_P: float
    MC_YAW_P: float
    MC_YAW_WEIGHT: float
    MC_ROLLRATE_MAX: float  # deg/s
    MC_PITCHRATE_MAX: float  # deg/s
    MC_YAWRATE_MAX: float  # deg/s

    @classmethod
    def from_params(cls, params: Mapping[str, float]) -> Px4Gains:
        return cls(**{name: float(params[name]) for name in cls.__dataclass_fields__})


@dataclass(frozen=True, slots=True)
class Px4Output:
    """One step of the controller: the rate+thrust setpoint and the intermediate setpoints."""

    rate_sp_flu_rad_s: np.ndarray
    thrust_n: float
    acc_sp_enu_m_s2: np.ndarray
    vel_sp_enu_m_s: np.ndarray
    quat_sp_enu_flu: np.ndarray


# --- small float vector / quaternion algebra (w, x, y, z) -----------------------------------------
def _cross(a: V3, b: V3) -> V3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _qmul(q: Q4, r: Q4) -> Q4:
    w0, x0, y0, z0 = q
    w1, x1, y1, z1 = r
    return (
        w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
        w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
        w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
        w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
    )


def _qconj(q: Q4) -> Q4:
    return (q[0], -q[1], -q[2], -q[3])


def _qcanon(q: Q4) -> Q4:
    return (-q[0], -q[1], -q[2], -q[3]) if q[0] < 0.0 else q


def _qz_axis(q: Q4) -> V3:
    """Third column of the rotation matrix: the body z axis in the world frame."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def _q_from_two_unit_vectors(a: V3, b: V3) -> Q4:
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if dot < -1.0 + 1e-9:  # opposite: half turn about an axis perpendicular to a
        axis = _cross(a, (1.0, 0.0, 0.0))
        if math.hypot(*axis) < 1e-6:
            axis = _cross(a, (0.0, 1.0, 0.0))
        n = math.hypot(*axis)
        return (0.0, axis[0] / n, axis[1] / n, axis[2] / n)
    c = _cross(a, b)
    w = 1.0 + dot
    n = math.sqrt(w * w + c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
    return (w / n, c[0] / n, c[1] / n, c[2] / n)


def _q_from_rotmat_columns(x: V3, y: V3, z: V3) -> Q4:
    m00, m10, m20 = x
    m01, m11, m21 = y
    m02, m12, m22 = z
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return _qcanon(q)


def limit_tilt(body_z: V3, max_tilt_rad: float) -> V3:
    """Rotate the unit vector ``body_z`` toward vertical so that it tilts at most ``max_tilt_rad``."""
    if body_z[2] >= math.cos(max_tilt_rad):
        return body_z
    h = math.hypot(body_z[0], body_z[1])
    hx, hy = (body_z[0] / h, body_z[1] / h) if h > 1e-9 else (1.0, 0.0)
    s = math.sin(max_tilt_rad)
    return (s * hx, s * hy, math.cos(max_tilt_rad))


def body_z_to_quat(body_z: V3, yaw_rad: float) -> Q4:
    """Attitude whose body z (up) is ``body_z`` and whose heading is ``yaw_rad`` (PX4 bodyzToAttitude)."""
    y_c = (-math.sin(yaw_rad), math.cos(yaw_rad), 0.0)
    bx = _cross(y_c, body_z)
    if body_z[2] < 0.0:
        bx = (-bx[0], -bx[1], -bx[2])
    n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    bx = (bx[0] / n, bx[1] / n, bx[2] / n) if n > 1e-6 else (0.0, 0.0, 1.0)
    by = _cross(body_z, bx)
    return _q_from_rotmat_columns(bx, by, body_z)


def attitude_rate_setpoint(q: Q4, q_sp: Q4, gain: V3, yaw_weight: float) -> V3:
    """PX4 AttitudeControl: body-rate setpoint (FLU, rad/s) from the current and desired attitude.

    The tilt error is corrected first; yaw is weighted by ``yaw_weight`` (MC_YAW_WEIGHT) and its gain
    rescaled so that the small-error yaw gain is still ``gain[2]``.
    """
    qd_red = _q_from_two_unit_vectors(_qz_axis(q), _qz_axis(q_sp))
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = q_sp  # upside down: the reduced rotation is ill-defined, use the full setpoint
    else:
        qd_red = _qmul(qd_red, q)
    q_mix = _qcanon(_qmul(_qconj(qd_red), q_sp))
    w = max(-1.0, min(1.0, q_mix[0]))
    z = max(-1.0, min(1.0, q_mix[3]))
    qd = _qmul(qd_red, (math.cos(yaw_weight * math.acos(w)), 0.0, 0.0, math.sin(yaw_weight * math.asin(z))))
    qe = _qcanon(_qmul(_qconj(q), qd))
    k_yaw = gain[2] / yaw_weight if yaw_weight > 1e-4 else gain[2]
    return (2.0 * qe[1] * gain[0], 2.0 * qe[2] * gain[1], 2.0 * qe[3] * k_yaw)


class Px4Controller:
    """PX4 position + attitude control: ``step(state, setpoint, dt_s) -> Px4Output``."""

    def __init__(self, gains: Px4Gains, mass_kg: float, hover_thrust_norm: float) -> None:
        if not 0.0 < hover_thrust_norm < 1.0:
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {hover_thrust_norm}")
        g = gains
        self.gains = gains
        self.hover_thrust_n = mass_kg * GRAVITY_M_S2
        self.max_thrust_n = self.hover_thrust_n / hover_thrust_norm
        self.thr_min_n = g.MPC_THR_MIN * self.max_thrust_n
        self.thr_max_n = g.MPC_THR_MAX * self.max_thrust_n
        self.thr_xy_margin_n = g.MPC_THR_XY_MARG * self.max_thrust_n
        self._pos_p = (g.MPC_XY_P, g.MPC_XY_P, g.MPC_Z_P)
        self._vel_p = (g.MPC_XY_VEL_P_ACC, g.MPC_XY_VEL_P_ACC, g.MPC_Z_VEL_P_ACC)
        self._vel_i = (g.MPC_XY_VEL_I_ACC, g.MPC_XY_VEL_I_ACC, g.MPC_Z_VEL_I_ACC)
        self._vel_d = (g.MPC_XY_VEL_D_ACC, g.MPC_XY_VEL_D_ACC, g.MPC_Z_VEL_D_ACC)
        self._att_p = (g.MC_ROLL_P, g.MC_PITCH_P, g.MC_YAW_P)
        self._rate_max = tuple(
            math.radians(v) for v in (g.MC_ROLLRATE_MAX, g.MC_PITCHRATE_MAX, g.MC_YAWRATE_MAX)
        )
        self._tilt_max_rad = math.radians(g.MPC_TILTMAX_AIR)
        self.reset()

    def reset(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]
        self._vel_prev: V3 | None = None
        self._vel_dot = [0.0, 0.0, 0.0]

    def thrust_vector(self, acc_sp: V3) -> V3:
        """Acceleration setpoint (ENU) -> tilt-limited thrust vector (N, ENU), before saturation."""
        n = math.sqrt(acc_sp[0] ** 2 + acc_sp[1] ** 2 + GRAVITY_M_S2**2)
        bz = limit_tilt((acc_sp[0] / n, acc_sp[1] / n, GRAVITY_M_S2 / n), self._tilt_max_rad)
        collective = max(self.hover_thrust_n * (1.0 + acc_sp[2] / GRAVITY_M_S2) / bz[2], self.thr_min_n)
        return (bz[0] * collective, bz[1] * collective, bz[2] * collective)

    def saturate(self, thr: V3) -> V3:
        """PX4's vertical-priority thrust saturation, keeping a horizontal margin (MPC_THR_XY_MARG)."""
        thr_max = self.thr_max_n
        xy = math.hypot(thr[0], thr[1])
        allocated_xy = min(xy, self.thr_xy_margin_n)
        tz = min(thr[2], math.sqrt(max(thr_max**2 - allocated_xy**2, 0.0)))
        xy_max = math.sqrt(max(thr_max**2 - tz**2, 0.0))
        if xy > xy_max:
            return (thr[0] * xy_max / xy, thr[1] * xy_max / xy, tz)
        return (thr[0], thr[1], tz)

    def step(self, state: VehicleState, sp: PositionSetpoint, dt_s: float) -> Px4Output:
        g = self.gains
        pos = state.pos_enu_m.tolist()
        vel = state.vel_enu_m_s.tolist()
        pos_sp = sp.pos_enu_m.tolist()
        vff = sp.vel_ff_enu_m_s.tolist()
        aff = sp.acc_ff_enu_m_s2.tolist()
        # position P -> velocity setpoint, limited
        vel_sp = [self._pos_p[i] * (pos_sp[i] - pos[i]) + vff[i] for i in range(3)]
        xy = math.hypot(vel_sp[0], vel_sp[1])
        if xy > g.MPC_XY_VEL_MAX:
            vel_sp[0] *= g.MPC_XY_VEL_MAX / xy
            vel_sp[1] *= g.MPC_XY_VEL_MAX / xy
        vel_sp[2] = min(max(vel_sp[2], -g.MPC_Z_VEL_MAX_DN), g.MPC_Z_VEL_MAX_UP)
        # velocity derivative, low-passed
        if self._vel_prev is not None and dt_s > 0.0:
            alpha = dt_s / (dt_s + 1.0 / (2 * math.pi * g.MPC_VELD_LP))
            for i in range(3):
                self._vel_dot[i] += alpha * ((vel[i] - self._vel_prev[i]) / dt_s - self._vel_dot[i])
        self._vel_prev = (vel[0], vel[1], vel[2])
        # velocity PID -> acceleration setpoint -> thrust vector
        vel_err = [vel_sp[i] - vel[i] for i in range(3)]
        acc_sp = tuple(
            aff[i] + self._vel_p[i] * vel_err[i] + self.vel_int[i] - self._vel_d[i] * self._vel_dot[i]
            for i in range(3)
        )
        thr = self.saturate(self.thrust_vector(acc_sp))  # type: ignore[arg-type]
        # anti-windup, vertical: stop integrating into a saturated thrust
        if (thr[2] >= self.thr_max_n - 1e-9 and vel_err[2] >= 0.0) or (
            thr[2] <= self.thr_min_n + 1e-9 and vel_err[2] <= 0.0
        ):
            vel_err[2] = 0.0
        # anti-windup, horizontal (tracking): unwind what the saturated thrust cannot produce
        k = GRAVITY_M_S2 / self.hover_thrust_n
        ax_p, ay_p = thr[0] * k, thr[1] * k
        if acc_sp[0] ** 2 + acc_sp[1] ** 2 > ax_p**2 + ay_p**2 and self._vel_p[0] > 0.0:
            arw = 2.0 / self._vel_p[0]
            vel_err[0] -= arw * (acc_sp[0] - ax_p)
            vel_err[1] -= arw * (acc_sp[1] - ay_p)
        for i in range(3):
            self.vel_int[i] += vel_err[i] * self._vel_i[i] * dt_s
        self.vel_int[2] = max(-GRAVITY_M_S2, min(GRAVITY_M_S2, self.vel_int[2]))
        # attitude setpoint from the thrust direction and yaw; attitude P -> body rates
        thrust_n = math.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
        body_z = (
            (thr[0] / thrust_n, thr[1] / thrust_n, thr[2] / thrust_n) if thrust_n > 1e-6 else (0.0, 0.0, 1.0)
        )
        q_sp = body_z_to_quat(body_z, sp.yaw_rad)
        q = state.quat_enu_flu.tolist()
        rate = attitude_rate_setpoint((q[0], q[1], q[2], q[3]), q_sp, self._att_p, g.MC_YAW_WEIGHT)
        rate_sp = [max(-m, min(m, r)) for r, m in zip(rate, self._rate_max, strict=True)]
        return Px4Output(
            rate_sp_flu_rad_s=np.array(rate_sp),
            thrust_n=thrust_n,
            acc_sp_enu_m_s2=np.array(acc_sp),
            vel_sp_enu_m_s=np.array(vel_sp),
            quat_sp_enu_flu=np.array(q_sp),
        )
