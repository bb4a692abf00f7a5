"""Conformance of the PX4 controller port (``core/px4_control.py``) and its batched twin with PX4 v1.15.

PX4's sources, v1.15 (cited per test):
* src/modules/mc_pos_control/PositionControl/PositionControl.cpp: ``update``, ``_inputValid``,
  ``_positionControl``, ``_velocityControl``, ``_accelerationControl``;
* src/modules/mc_pos_control/PositionControl/ControlMath.cpp: ``constrainXY``, ``limitTilt``,
  ``bodyzToAttitude``, ``addIfNotNan``, ``setZeroIfNanVector3f``;
* src/modules/mc_att_control/AttitudeControl/AttitudeControl.cpp: ``setProportionalGain``, ``update``;
* src/lib/matrix/matrix/Quaternion.hpp: ``Quaternion(src, dst, eps)``, ``Quaternion(Dcm)``,
  ``canonical``.

Two kinds of test:
* golden cases, one or more per item of issue 12 (1: vertical anti-windup, 2: velocity limit with
  feed-forward, 6: NaN setpoints, 7: attitude error near 180 deg): the input that exposes the difference
  and PX4's answer worked out by hand from the code above;
* agreement with ``px4_reference`` below, an independent, straightforward float64 re-implementation of
  PX4's equations in PX4's own frames (NED world, FRD body) and units (normalized thrust), step for
  step as the C++ reads: a few hundred random single steps (states, setpoints, gains) to 1e-5 relative,
  and every NaN pattern of the setpoint and state fields.

The port's D-term input (PX4's acceleration estimate ``_vel_dot``) is its own low-passed velocity
difference, kept in ``Px4Controller._vel_dot``: the tests set it or read it there.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from flowdrone_app.core.px4_control import (
    Px4Controller,
    Px4Gains,
    attitude_rate_setpoint,
    constrain_xy,
)
from flowdrone_app.core.types import PositionSetpoint, VehicleState
from flowdrone_app.core.px4_control_batched import BatchedPx4Controller, _attitude_rate_setpoint

G = 9.80665  # CONSTANTS_ONE_G
FLT_EPSILON = 1.1920929e-07
NAN = math.nan

BASE = {
    "MPC_XY_P": 0.95,
    "MPC_Z_P": 1.0,
    "MPC_XY_VEL_P_ACC": 1.8,
    "MPC_XY_VEL_I_ACC": 0.4,
    "MPC_XY_VEL_D_ACC": 0.01,
    "MPC_Z_VEL_P_ACC": 4.0,
    "MPC_Z_VEL_I_ACC": 2.0,
    "MPC_Z_VEL_D_ACC": 0.0,
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_TILTMAX_AIR": 50.0,
    "MPC_THR_MIN": 0.12,
    "MPC_THR_MAX": 1.0,
    "MPC_THR_XY_MARG": 0.3,
    "MPC_VELD_LP": 5.0,
    "MC_ROLL_P": 6.5,
    "MC_PITCH_P": 6.5,
    "MC_YAW_P": 2.8,
    "MC_YAW_WEIGHT": 0.4,
    "MC_ROLLRATE_MAX": 220.0,
    "MC_PITCHRATE_MAX": 220.0,
    "MC_YAWRATE_MAX": 200.0,
}
MASS_KG, HOVER_NORM = 2.0, 0.5  # hover thrust 19.6133 N, maximum thrust 39.2266 N
DT = 0.025


def _gains(**overrides: float) -> Px4Gains:
    return Px4Gains(**{**BASE, **overrides})


def _ctl(**overrides: float) -> Px4Controller:
    return Px4Controller(_gains(**overrides), MASS_KG, HOVER_NORM)


def _quat_axis_angle(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([math.cos(angle / 2), *(math.sin(angle / 2) * a)])


def _state(pos=(0.0, 0.0, 1.0), vel=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0), rate=(0.0, 0.0, 0.0), t_s=0.0):
    return VehicleState(
        t_s, np.array(pos, float), np.array(vel, float), np.array(q, float), np.array(rate, float)
    )


def _sp(pos=(0.0, 0.0, 1.0), yaw=0.0, vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0)):
    return PositionSetpoint(np.array(pos, float), yaw, np.array(vel, float), np.array(acc, float))


# ================================================================================================
# Independent reference: PX4 v1.15's equations, NED / FRD, normalized thrust, float64
# ================================================================================================
def q_mul(a, b):
    w0, x0, y0, z0 = a
    w1, x1, y1, z1 = b
    return np.array(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ]
    )


def q_inv(q):
    return np.array([q[0], -q[1], -q[2], -q[3]]) / float(q @ q)


def q_dcm(q):
    """Dcm(Quaternion): body -> world."""
    a, b, c, d = q
    return np.array(
        [
            [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (a * c + b * d)],
            [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
            [2 * (b * d - a * c), 2 * (a * b + c * d), a * a - b * b - c * c + d * d],
        ]
    )


def q_from_dcm(r):
    """Quaternion(const Dcm &R), Quaternion.hpp."""
    t = np.trace(r)
    q = np.zeros(4)
    if t > 0:
        t = math.sqrt(1 + t)
        q[0] = 0.5 * t
        t = 0.5 / t
        q[1], q[2], q[3] = (r[2, 1] - r[1, 2]) * t, (r[0, 2] - r[2, 0]) * t, (r[1, 0] - r[0, 1]) * t
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        t = math.sqrt(1 + r[0, 0] - r[1, 1] - r[2, 2])
        q[1] = 0.5 * t
        t = 0.5 / t
        q[0], q[2], q[3] = (r[2, 1] - r[1, 2]) * t, (r[1, 0] + r[0, 1]) * t, (r[0, 2] + r[2, 0]) * t
    elif r[1, 1] > r[2, 2]:
        t = math.sqrt(1 - r[0, 0] + r[1, 1] - r[2, 2])
        q[2] = 0.5 * t
        t = 0.5 / t
        q[0], q[1], q[3] = (r[0, 2] - r[2, 0]) * t, (r[1, 0] + r[0, 1]) * t, (r[2, 1] + r[1, 2]) * t
    else:
        t = math.sqrt(1 - r[0, 0] - r[1, 1] + r[2, 2])
        q[3] = 0.5 * t
        t = 0.5 / t
        q[0], q[1], q[2] = (r[1, 0] - r[0, 1]) * t, (r[0, 2] + r[2, 0]) * t, (r[2, 1] + r[1, 2]) * t
    return q


def q_from_two_vectors(src, dst, eps=1e-5):
    """Quaternion(const Vector3 &src, const Vector3 &dst, eps), Quaternion.hpp."""
    cr = np.cross(src, dst)
    dt = float(src @ dst)
    q = np.zeros(4)
    if np.linalg.norm(cr) < eps and dt < 0:
        cr = np.abs(src)
        if cr[0] < cr[1]:
            cr = np.array([1.0, 0, 0]) if cr[0] < cr[2] else np.array([0, 0, 1.0])
        else:
            cr = np.array([0, 1.0, 0]) if cr[1] < cr[2] else np.array([0, 0, 1.0])
        q[0] = 0.0
        cr = np.cross(src, cr)
    else:
        q[0] = dt + math.sqrt(float(src @ src) * float(dst @ dst))
    q[1:] = cr
    return q / np.linalg.norm(q)


def q_canonical(q):
    """Quaternion::canonical, Quaternion.hpp."""
    for i in range(4):
        if abs(q[i]) > FLT_EPSILON:
            return q * math.copysign(1.0, q[i])
    return q


def add_if_not_nan(sp: float, add: float) -> float:
    """ControlMath::addIfNotNan."""
    if math.isfinite(sp) and math.isfinite(add):
        return sp + add
    if not math.isfinite(sp):
        return add
    return sp


def constrain_xy_ref(v0, v1, mx):
    """ControlMath::constrainXY."""
    v0, v1 = np.asarray(v0, float), np.asarray(v1, float)
    if np.linalg.norm(v0 + v1) <= mx:
        return v0 + v1, 1
    if np.linalg.norm(v0) >= mx:
        return v0 / np.linalg.norm(v0) * mx, 2
    if abs(np.linalg.norm(v1 - v0)) < 0.001:
        return v0 / np.linalg.norm(v0) * mx, 3
    if np.linalg.norm(v0) < 0.001:
        return v1 / np.linalg.norm(v1) * mx, 4
    u1 = v1 / np.linalg.norm(v1)
    m = float(u1 @ v0)
    c = float(v0 @ v0) - mx * mx
    s = -m + math.sqrt(m * m - c)
    return v0 + u1 * s, 5


def limit_tilt_ref(body_unit, world_unit, max_angle):
    """ControlMath::limitTilt."""
    d = float(body_unit @ world_unit)
    angle = min(math.acos(max(-1.0, min(1.0, d))), max_angle)
    rej = body_unit - d * world_unit
    if float(rej @ rej) < FLT_EPSILON:
        rej[0] = 1.0
    return math.cos(angle) * world_unit + math.sin(angle) * rej / np.linalg.norm(rej)


def bodyz_to_attitude(body_z, yaw_sp):
    """ControlMath::bodyzToAttitude -> q_d."""
    body_z = np.array(body_z, float)
    if float(body_z @ body_z) < FLT_EPSILON:
        body_z[2] = 1.0
    body_z /= np.linalg.norm(body_z)
    y_c = np.array([-math.sin(yaw_sp), math.cos(yaw_sp), 0.0])
    body_x = np.cross(y_c, body_z)
    if body_z[2] < 0:
        body_x = -body_x
    if abs(body_z[2]) < 0.000001:
        body_x = np.array([0.0, 0.0, 1.0])
    body_x /= np.linalg.norm(body_x)
    body_y = np.cross(body_z, body_x)
    return q_from_dcm(np.column_stack((body_x, body_y, body_z)))


def attitude_control_ref(q, qd, gain, yaw_weight, rate_limit=None):
    """AttitudeControl::setProportionalGain + AttitudeControl::update (no yaw-speed feed-forward)."""
    gain = np.array(gain, float)
    yaw_w = min(max(yaw_weight, 0.0), 1.0)
    if yaw_w > 1e-4:
        gain[2] /= yaw_w
    e_z, e_z_d = q_dcm(q)[:, 2], q_dcm(qd)[:, 2]
    qd_red = q_from_two_vectors(e_z, e_z_d)
    if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
        qd_red = qd
    else:
        qd_red = q_mul(qd_red, q)
    q_mix = q_canonical(q_mul(q_inv(qd_red), qd))
    w = min(max(q_mix[0], -1.0), 1.0)
    z = min(max(q_mix[3], -1.0), 1.0)
    qd = q_mul(qd_red, np.array([math.cos(yaw_w * math.acos(w)), 0, 0, math.sin(yaw_w * math.asin(z))]))
    qe = q_mul(q_inv(q), qd)
    rate = 2.0 * q_canonical(qe)[1:] * gain
    if rate_limit is not None:
        rate = np.clip(rate, -np.asarray(rate_limit), np.asarray(rate_limit))
    return rate


@dataclass
class RefOut:
    valid: bool
    vel_sp: np.ndarray = None  # type: ignore[assignment]
    acc_sp: np.ndarray = None  # type: ignore[assignment]
    thr_sp: np.ndarray = None  # type: ignore[assignment]  # normalized, NED (after saturation)
    vel_int: np.ndarray = None  # type: ignore[assignment]  # after the update
    q_d: np.ndarray = None  # type: ignore[assignment]
    rate_sp: np.ndarray = None  # type: ignore[assignment]  # FRD, limited
    vel_limit_branch: int = 0
    z_stopped: bool = False
    xy_saturated: bool = False
    tilt_limited: bool = False
    unsat_z_up: float = 0.0


def px4_reference(gp: dict, hover: float, pos, vel, vel_dot, q, vel_int, pos_sp, vel_sp, acc_sp, yaw_sp, dt):
    """PositionControl::update (+ ControlMath::thrustToAttitude + AttitudeControl::update), NED/FRD.

    ``gp`` holds PX4 parameter values; thrust is normalized (``hover`` = MPC_THR_HOVER).
    """
    pos, vel, vel_dot = (np.array(v, float) for v in (pos, vel, vel_dot))
    pos_sp, vel_sp, acc_sp = (np.array(v, float) for v in (pos_sp, vel_sp, acc_sp))
    vel_int = np.array(vel_int, float)
    fin = np.isfinite
    # _inputValid
    valid = all(fin(pos_sp[i]) or fin(vel_sp[i]) or fin(acc_sp[i]) for i in range(3))
    for v in (pos_sp, vel_sp, acc_sp):
        valid = valid and fin(v[0]) == fin(v[1])
    for i in range(3):
        if fin(pos_sp[i]):
            valid = valid and fin(pos[i])
        if fin(vel_sp[i]):
            valid = valid and fin(vel[i]) and fin(vel_dot[i])
    if not valid:
        return RefOut(False)
    out = RefOut(True)
    gain_pos_p = np.array([gp["MPC_XY_P"], gp["MPC_XY_P"], gp["MPC_Z_P"]])
    gain_vel_p = np.array([gp["MPC_XY_VEL_P_ACC"], gp["MPC_XY_VEL_P_ACC"], gp["MPC_Z_VEL_P_ACC"]])
    gain_vel_i = np.array([gp["MPC_XY_VEL_I_ACC"], gp["MPC_XY_VEL_I_ACC"], gp["MPC_Z_VEL_I_ACC"]])
    gain_vel_d = np.array([gp["MPC_XY_VEL_D_ACC"], gp["MPC_XY_VEL_D_ACC"], gp["MPC_Z_VEL_D_ACC"]])
    lim_thr_min, lim_thr_max = max(gp["MPC_THR_MIN"], 10e-4), gp["MPC_THR_MAX"]
    lim_thr_xy_margin = gp["MPC_THR_XY_MARG"]
    lim_tilt = math.radians(gp["MPC_TILTMAX_AIR"])
    # _positionControl
    vel_sp_position = (pos_sp - pos) * gain_pos_p
    for i in range(3):
        vel_sp[i] = add_if_not_nan(vel_sp[i], vel_sp_position[i])
    vel_sp_position = np.where(fin(vel_sp_position), vel_sp_position, 0.0)
    vxy, out.vel_limit_branch = constrain_xy_ref(
        vel_sp_position[:2], (vel_sp - vel_sp_position)[:2], gp["MPC_XY_VEL_MAX"]
    )
    vel_sp[:2] = vxy
    up, dn = gp["MPC_Z_VEL_MAX_UP"], gp["MPC_Z_VEL_MAX_DN"]
    vel_sp[2] = -up if vel_sp[2] < -up else (dn if vel_sp[2] > dn else vel_sp[2])  # math::constrain
    out.vel_sp = vel_sp.copy()
    # _velocityControl
    vel_int[2] = min(max(vel_int[2], -G), G)
    vel_error = vel_sp - vel
    acc_sp_velocity = vel_error * gain_vel_p + vel_int - vel_dot * gain_vel_d
    for i in range(3):
        acc_sp[i] = add_if_not_nan(acc_sp[i], acc_sp_velocity[i])
    # _accelerationControl (decoupled: z specific force -g)
    body_z = np.array([-acc_sp[0], -acc_sp[1], G])
    body_z /= np.linalg.norm(body_z)
    out.tilt_limited = math.acos(min(1.0, body_z[2])) > lim_tilt
    body_z = limit_tilt_ref(body_z, np.array([0.0, 0.0, 1.0]), lim_tilt)
    thrust_ned_z = acc_sp[2] * (hover / G) - hover
    collective = min(thrust_ned_z / body_z[2], -lim_thr_min)
    thr_sp = body_z * collective
    out.unsat_z_up = -thr_sp[2]
    # back in _velocityControl: vertical anti-windup on the unsaturated thrust
    if (thr_sp[2] >= -lim_thr_min and vel_error[2] >= 0) or (thr_sp[2] <= -lim_thr_max and vel_error[2] <= 0):
        vel_error[2] = 0.0
        out.z_stopped = True
    thrust_sp_xy = thr_sp[:2].copy()
    thrust_sp_xy_norm = float(np.linalg.norm(thrust_sp_xy))
    thrust_max_squared = lim_thr_max**2
    allocated_horizontal_thrust = min(thrust_sp_xy_norm, lim_thr_xy_margin)
    thrust_z_max_squared = thrust_max_squared - allocated_horizontal_thrust**2
    thr_sp[2] = max(thr_sp[2], -math.sqrt(thrust_z_max_squared))
    thrust_max_xy_squared = thrust_max_squared - thr_sp[2] ** 2
    thrust_max_xy = math.sqrt(thrust_max_xy_squared) if thrust_max_xy_squared > 0 else 0.0
    if thrust_sp_xy_norm > thrust_max_xy:
        thr_sp[:2] = thrust_sp_xy / thrust_sp_xy_norm * thrust_max_xy
        out.xy_saturated = True
    acc_sp_xy_produced = thr_sp[:2] * (G / hover)
    arw_gain = 2.0 / gain_vel_p[0]
    acc_sp_xy = acc_sp[:2]
    acc_limited_xy = (
        acc_sp_xy_produced if acc_sp_xy @ acc_sp_xy > acc_sp_xy_produced @ acc_sp_xy_produced else acc_sp_xy
    )
    vel_error[:2] = vel_error[:2] - arw_gain * (acc_sp_xy - acc_limited_xy)
    vel_error = np.where(fin(vel_error), vel_error, 0.0)
    out.vel_int = vel_int + vel_error * gain_vel_i * dt
    out.acc_sp, out.thr_sp = acc_sp, thr_sp
    # update(): yaw; getAttitudeSetpoint -> thrustToAttitude -> bodyzToAttitude(-thr_sp, yaw_sp)
    r = q_dcm(q)
    yaw = math.atan2(r[1, 0], r[0, 0])  # the heading (Euler psi)
    yaw_sp = yaw_sp if math.isfinite(yaw_sp) else yaw
    out.q_d = bodyz_to_attitude(-thr_sp, yaw_sp)
    gain = (gp["MC_ROLL_P"], gp["MC_PITCH_P"], gp["MC_YAW_P"])
    limit = [math.radians(gp[k]) for k in ("MC_ROLLRATE_MAX", "MC_PITCHRATE_MAX", "MC_YAWRATE_MAX")]
    out.rate_sp = attitude_control_ref(q, out.q_d, gain, gp["MC_YAW_WEIGHT"], limit)
    return out


# --- frames for the comparison, written out here (ENU <-> NED is a rotation, its own inverse) ---
T_WORLD = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
T_BODY = np.diag([1.0, -1.0, -1.0])


def swap(v):
    """ENU <-> NED of a vector that may hold NaN (a matrix product would spread it)."""
    return np.array([v[1], v[0], -v[2]], float)


def q_enu_flu_to_ned_frd(q):
    return q_from_dcm(T_WORLD @ q_dcm(np.asarray(q, float)) @ T_BODY)


def run_reference(gp, hover, state: VehicleState, sp: PositionSetpoint, vel_int_enu, vel_dot_enu, dt):
    return px4_reference(
        gp,
        hover,
        swap(state.pos_enu_m),
        swap(state.vel_enu_m_s),
        swap(vel_dot_enu),
        q_enu_flu_to_ned_frd(state.quat_enu_flu),
        swap(vel_int_enu),
        swap(sp.pos_enu_m),
        swap(sp.vel_ff_enu_m_s),
        swap(sp.acc_ff_enu_m_s2),
        math.pi / 2 - sp.yaw_rad,  # ENU yaw from East CCW -> NED yaw from North CW (NaN stays NaN)
        dt,
    )


def assert_matches_reference(ctl: Px4Controller, out, ref: RefOut, vel_int_after, rtol=1e-5, atol=1e-9):
    """The port's step against the reference, in the port's frames and units."""
    assert out.valid and ref.valid
    max_thrust_n = ctl.max_thrust_n
    np.testing.assert_allclose(out.rate_sp_flu_rad_s, T_BODY @ ref.rate_sp, rtol=rtol, atol=atol)
    np.testing.assert_allclose(out.thrust_n, np.linalg.norm(ref.thr_sp) * max_thrust_n, rtol=rtol, atol=atol)
    np.testing.assert_allclose(out.acc_sp_enu_m_s2, swap(ref.acc_sp), rtol=rtol, atol=atol)
    np.testing.assert_allclose(out.vel_sp_enu_m_s, swap(ref.vel_sp), rtol=rtol, atol=atol)  # NaN == NaN
    r_sp = T_WORLD @ q_dcm(ref.q_d) @ T_BODY
    np.testing.assert_allclose(q_dcm(out.quat_sp_enu_flu), r_sp, rtol=rtol, atol=atol)
    np.testing.assert_allclose(vel_int_after, swap(ref.vel_int), rtol=rtol, atol=atol)


# ================================================================================================
# Item 1: vertical anti-windup on the unsaturated thrust
# ================================================================================================
def test_item1_saturated_climb_with_horizontal_thrust_stops_the_z_integrator():
    """PositionControl.cpp, PositionControl::_velocityControl, v1.15: ``vel_error(2) = 0`` when
    ``_thr_sp(2) <= -_lim_thr_max && vel_error(2) <= 0``, tested right after ``_accelerationControl()``,
    before the vertical-priority saturation. The old port tested the saturated thrust, whose z is below
    the maximum whenever there is horizontal thrust, and kept integrating a saturated climb.

    By hand (hover 19.6133 N, max 39.2266 N, margin 0.3 max): 2 m West of and 21 m below the setpoint,
    at rest: vel_sp = (0.95 * 2, 0, min(21, 3)) = (1.9, 0, 3); acc_sp = (1.8 * 1.9, 0, 4 * 3) = (3.42, 0, 12);
    unsaturated vertical thrust hover * (1 + 12 / g) = 43.61 N > 39.23 N: z stops. Horizontal demand
    43.61 * 3.42 / g = 15.2 N > margin 11.77 N: saturated to thrust_z = sqrt(max^2 - margin^2), thrust_xy
    = margin, |thrust| = max. Produced a_x = margin * g / hover = 5.88 >= 3.42: no ARW, so
    vel_int = (1.9 * 0.4 * 0.025, 0, 0) = (0.019, 0, 0) each step (the old port: +0.15 on z per step).
    """
    ctl = _ctl()
    hover, thr_max = MASS_KG * G, MASS_KG * G / HOVER_NORM
    margin = 0.3 * thr_max
    st, sp = _state(pos=(-2.0, 0.0, -20.0)), _sp()
    out = ctl.step(st, sp, DT)
    assert hover * (1 + 12 / G) > thr_max  # the premise: saturated climb
    assert hover * (1 + 12 / G) * 3.42 / G > margin  # ... with horizontal thrust past the margin
    np.testing.assert_allclose(out.acc_sp_enu_m_s2, [3.42, 0.0, 12.0], rtol=1e-12)
    assert out.thrust_n == pytest.approx(thr_max, rel=1e-12)
    np.testing.assert_allclose(ctl.vel_int, [0.019, 0.0, 0.0], rtol=1e-12, atol=1e-15)
    for _ in range(200):  # 5 s of a saturated climb: the z integrator never moves
        out = ctl.step(st, sp, DT)
    assert ctl.vel_int[2] == 0.0 and out.thrust_n == pytest.approx(thr_max, rel=1e-12)


def test_item1_min_thrust_with_horizontal_thrust_stops_the_z_integrator():
    """PositionControl::_velocityControl, v1.15: ``_thr_sp(2) >= -_lim_thr_min && vel_error(2) >= 0``
    (NED: thrust at its minimum and the setpoint asks to go further down) -> vel_error(2) = 0.

    By hand: 30 m above the setpoint, 1 m East of it, at rest: vel_sp z = max(-30, -1.5) = -1.5,
    acc z = 4 * -1.5 = -6, vertical thrust hover * (1 - 6 / g) = 7.61 N above the minimum
    0.12 * 39.2266 = 4.71 N: integrates, -1.5 * 2 * 0.025 = -0.075. With the integrator at -g: acc z =
    -6 - g, the collective is clamped to the minimum and tilted (its z below the minimum): z stops.
    """
    ctl = _ctl()
    out = ctl.step(_state(pos=(1.0, 0.0, 31.0)), _sp(), DT)
    assert out.thrust_n > ctl.thr_min_n
    assert ctl.vel_int[2] == pytest.approx(-0.075)
    ctl = _ctl()
    ctl.vel_int = [0.0, 0.0, -G]
    out = ctl.step(_state(pos=(1.0, 0.0, 31.0)), _sp(), DT)
    assert out.thrust_n == pytest.approx(ctl.thr_min_n)  # collective at the minimum (tilted)
    assert ctl.vel_int[2] == -G  # stopped


def test_item1_vertical_integral_constrained_before_use():
    """PositionControl::_velocityControl, v1.15, first line: ``_vel_int(2) = constrain(_vel_int(2), -g, g)``
    before the PID uses it. By hand: integrator z 20 at the setpoint, at rest: acc_sp z = g (not 20)."""
    ctl = _ctl()
    ctl.vel_int = [0.0, 0.0, 20.0]
    out = ctl.step(_state(), _sp(), DT)
    assert out.acc_sp_enu_m_s2[2] == pytest.approx(G)


# ================================================================================================
# Item 2: horizontal velocity limit, the position P part first
# ================================================================================================
@pytest.mark.parametrize(
    ("v0", "v1", "want"),
    [
        ((3.0, 4.0), (1.0, 1.0), (4.0, 5.0)),  # |v0 + v1| = 6.4 <= 12: the sum
        ((20.0, 0.0), (0.0, 5.0), (12.0, 0.0)),  # |v0| >= max: v0 alone, scaled; the feed-forward dropped
        ((8.0, 0.0), (8.0005, 0.0), (12.0, 0.0)),  # v1 ~ v0: along v0
        ((0.0005, 0.0), (0.0, 15.0), (0.0, 12.0)),  # v0 ~ 0: along v1
        ((3.8, 0.0), (0.0, 15.0), (3.8, math.sqrt(144 - 3.8**2))),  # v0 kept, v1 shortened to the circle
        ((5.0, 0.0), (-20.0, 0.0), (-12.0, 0.0)),  # s = -m + sqrt(m^2 - c) = 5 + sqrt(25 + 119) = 17
    ],
)
def test_item2_constrain_xy_branches(v0, v1, want):
    """ControlMath.cpp, ControlMath::constrainXY, v1.15, each branch, worked by hand (max 12)."""
    assert constrain_xy(v0, v1, 12.0) == pytest.approx(want, rel=1e-12)


def test_item2_feed_forward_is_shortened_before_the_position_part():
    """PositionControl.cpp, PositionControl::_positionControl, v1.15: ``_vel_sp.xy() =
    constrainXY(vel_sp_position.xy(), (_vel_sp - vel_sp_position).xy(), _lim_vel_horizontal)``.

    By hand: 4 m West of the setpoint (P part 0.95 * 4 = 3.8 m/s East), 15 m/s North feed-forward, limit
    12: PX4 keeps 3.8 East and 11.3825 North (on the circle); the old port scaled both to (2.947, 11.632).
    At rest with no integrator: acc_sp = 1.8 * vel_sp.
    """
    out = _ctl().step(_state(pos=(-4.0, 0.0, 1.0)), _sp(vel=(0.0, 15.0, 0.0)), DT)
    want = np.array([3.8, math.sqrt(144.0 - 3.8**2), 0.0])
    np.testing.assert_allclose(out.vel_sp_enu_m_s, want, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(out.acc_sp_enu_m_s2[:2], 1.8 * want[:2], rtol=1e-12)
    # P part past the limit: the feed-forward has no say at all
    out = _ctl().step(_state(pos=(-20.0, 0.0, 1.0)), _sp(vel=(0.0, 5.0, 0.0)), DT)
    np.testing.assert_allclose(out.vel_sp_enu_m_s, [12.0, 0.0, 0.0], rtol=1e-12, atol=1e-12)


# ================================================================================================
# Item 6: NaN setpoints, PX4's meaning or a refusal
# ================================================================================================
def test_item6_nan_horizontal_position_holds_the_velocity_setpoint():
    """PositionControl::_positionControl, v1.15: ``addIfNotNanVector3f(_vel_sp, vel_sp_position)`` with
    a NaN position leaves the velocity setpoint alone: x and y are velocity-controlled.

    By hand: NaN x, y position, zero velocity feed-forward, moving at (1, -0.5, 0): vel_sp = (0, 0, 0),
    acc_sp = 1.8 * (0 - v) = (-1.8, 0.9, 0) (tilt 11.6 deg, no limit, no saturation), thrust =
    m * sqrt(g^2 + 1.8^2 + 0.9^2), vel_int = 0.4 * 0.025 * (-1, 0.5, 0). (The old port: a finite full tilt
    toward +East and a NaN integrator.)
    """
    ctl = _ctl()
    out = ctl.step(_state(vel=(1.0, -0.5, 0.0)), _sp(pos=(NAN, NAN, 1.0)), DT)
    assert out.valid
    np.testing.assert_allclose(out.vel_sp_enu_m_s, [0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(out.acc_sp_enu_m_s2, [-1.8, 0.9, 0.0], rtol=1e-12, atol=1e-15)
    assert out.thrust_n == pytest.approx(MASS_KG * math.sqrt(G**2 + 1.8**2 + 0.9**2), rel=1e-12)
    np.testing.assert_allclose(ctl.vel_int, [-0.01, 0.005, 0.0], rtol=1e-12, atol=1e-15)


def test_item6_nan_position_and_velocity_is_acceleration_only():
    """PositionControl::_positionControl / _velocityControl, v1.15: with position and velocity NaN the
    velocity setpoint stays NaN (constrainXY of a NaN, constrain of a NaN), ``addIfNotNanVector3f(_acc_sp,
    acc_sp_velocity)`` keeps the acceleration feed-forward, ``setZeroIfNanVector3f(vel_error)`` keeps the
    integrator. By hand: x, y acceleration-only at (0.5, -0.2); z acceleration-only at 0: thrust z =
    hover, body z along (0.5, -0.2, g); vel_int unchanged on those axes."""
    ctl = _ctl()
    ctl.vel_int = [0.3, -0.1, 0.2]
    sp = _sp(pos=(NAN, NAN, NAN), vel=(NAN, NAN, NAN), acc=(0.5, -0.2, 0.0))
    out = ctl.step(_state(vel=(2.0, 1.0, -1.0)), sp, DT)
    assert out.valid and np.isnan(out.vel_sp_enu_m_s).all()
    np.testing.assert_allclose(out.acc_sp_enu_m_s2, [0.5, -0.2, 0.0], rtol=1e-15)
    assert out.thrust_n == pytest.approx(MASS_KG * math.sqrt(G**2 + 0.5**2 + 0.2**2), rel=1e-12)
    assert ctl.vel_int == [0.3, -0.1, 0.2]
    # the z axis alone acceleration-only; x, y position-controlled
    ctl = _ctl()
    out = ctl.step(_state(vel=(0.0, 0.0, -1.0)), _sp(pos=(0.0, 0.0, NAN), vel=(0.0, 0.0, NAN)), DT)
    assert out.acc_sp_enu_m_s2[2] == 0.0 and math.isnan(out.vel_sp_enu_m_s[2]) and ctl.vel_int[2] == 0.0


def test_item6_nan_acceleration_feed_forward_is_no_feed_forward():
    """ControlMath::addIfNotNan: a NaN setpoint takes the addition: NaN feed-forward = none."""
    st = _state(pos=(0.3, -0.2, 0.8), vel=(0.1, 0.2, -0.1))
    a = _ctl().step(st, _sp(acc=(NAN, NAN, NAN)), DT)
    b = _ctl().step(st, _sp(), DT)
    np.testing.assert_array_equal(a.rate_sp_flu_rad_s, b.rate_sp_flu_rad_s)
    assert a.thrust_n == b.thrust_n


def test_item6_nan_yaw_holds_the_heading():
    """PositionControl.cpp, PositionControl::update, v1.15: ``_yaw_sp = PX4_ISFINITE(_yaw_sp) ? _yaw_sp
    : _yaw``, the current heading: no yaw command. By hand: level at heading 0.7 rad, at the setpoint:
    rates (0, 0, 0) and the attitude setpoint's heading 0.7 (the old port: a ~40 deg tilt)."""
    q = _quat_axis_angle((0, 0, 1), 0.7)
    out = _ctl().step(_state(q=q), _sp(yaw=NAN), DT)
    assert out.valid
    np.testing.assert_allclose(out.rate_sp_flu_rad_s, 0.0, atol=1e-12)
    np.testing.assert_allclose(out.quat_sp_enu_flu, q, atol=1e-12)
    # tilted and off the setpoint: the same as asking for the current heading explicitly
    q = _quat_axis_angle((0.3, -0.2, 1.0), 0.9)
    yaw = math.atan2(q_dcm(q)[1, 0], q_dcm(q)[0, 0])
    st = _state(pos=(0.5, 1.0, 0.7), vel=(0.3, 0.0, 0.1), q=q)
    a, b = _ctl().step(st, _sp(yaw=NAN), DT), _ctl().step(st, _sp(yaw=yaw), DT)
    np.testing.assert_allclose(a.rate_sp_flu_rad_s, b.rate_sp_flu_rad_s, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(
    ("sp", "field"),
    [
        (_sp(pos=(0.0, 0.0, NAN), vel=(0.0, 0.0, NAN), acc=(0.0, 0.0, NAN)), "z axis"),
        (_sp(pos=(NAN, 0.0, 1.0)), "PositionSetpoint.pos_enu_m"),
        (_sp(pos=(NAN, NAN, 1.0), vel=(0.0, NAN, 0.0)), "PositionSetpoint.vel_ff_enu_m_s"),
        (_sp(acc=(0.0, math.inf, 0.0)), "PositionSetpoint.acc_ff_enu_m_s2"),
    ],
)
def test_item6_refuses_what_input_valid_rejects(sp, field):
    """PositionControl.cpp, PositionControl::_inputValid, v1.15: every axis needs a position, velocity
    or acceleration setpoint; x and y setpoints come in pairs (isfinite: inf is NaN's kin). Refused:
    ``valid`` False, the field named, a NaN command (no finite command from it), the state untouched."""
    ctl = _ctl()
    ctl.step(_state(pos=(0.2, 0.0, 0.9)), _sp(), DT)
    before = list(ctl.vel_int)
    out = ctl.step(_state(), sp, DT)
    assert not out.valid and field in out.reason
    assert np.isnan(out.rate_sp_flu_rad_s).all() and math.isnan(out.thrust_n)
    assert ctl.vel_int == before


# ================================================================================================
# Item 7: attitude error near 180 deg, PX4's half-turn axis and canonical sign
# ================================================================================================
def test_item7_half_yaw_turn_turns_clockwise_as_px4():
    """AttitudeControl.cpp, AttitudeControl::update, and Quaternion.hpp, Quaternion::canonical, v1.15.

    By hand: level, heading East (NED yaw pi/2), setpoint heading West (NED yaw -pi/2), thrust vertical.
    qd_red = q (no tilt error); q_mix = q^-1 qd = (0, 0, 0, -1) in FRD (a yaw of -pi; its w is 0, below
    FLT_EPSILON also in float32, so canonical takes the sign of z) -> (0, 0, 0, 1);
    qd = q * (cos(0.4 acos 0), 0, 0, sin(0.4 asin 1)) = q * yaw(+0.4 pi); qe = yaw(+0.4 pi) =
    (cos 0.2 pi, 0, 0, sin 0.2 pi); rate FRD z = 2 sin(0.2 pi) * 2.8 / 0.4 = 8.229 rad/s: clockwise from
    above, FLU z -8.229 (limited: -200 deg/s).
    The old port canonicalized on w alone (w = +6e-17 here) and turned counter-clockwise.
    """
    q = np.array([1.0, 0.0, 0.0, 0.0])
    q_sp = _quat_axis_angle((0, 0, 1), math.pi)  # (6e-17, 0, 0, 1)
    rate = attitude_rate_setpoint(tuple(q), tuple(q_sp), (6.5, 6.5, 2.8), 0.4)
    want = -2.0 * math.sin(0.2 * math.pi) * 2.8 / 0.4
    assert rate == pytest.approx((0.0, 0.0, want), abs=1e-9)
    out = _ctl().step(_state(q=q), _sp(yaw=math.pi), DT)
    assert out.rate_sp_flu_rad_s[2] == pytest.approx(-math.radians(200.0))
    # the same from other headings: always clockwise (FRD +z) for an exact half turn
    for yaw in (math.pi / 2, -math.pi / 2, math.pi):
        qy = _quat_axis_angle((0, 0, 1), yaw)
        q_sp = _quat_axis_angle((0, 0, 1), yaw + math.pi)
        assert attitude_rate_setpoint(tuple(qy), tuple(q_sp), (6.5, 6.5, 2.8), 0.4)[2] == pytest.approx(want)


def test_item7_upside_down_rolls_the_way_px4_does():
    """AttitudeControl::update, Quaternion(src, dst) and Quaternion::canonical, v1.15.

    By hand: rolled by pi (upside down), setpoint level, heading unchanged. NED: src = body z = (0, 0, -1),
    dst = (0, 0, 1), anti-parallel; |src| = (0, 0, 1): PX4's comparisons (0 < 0 false; 0 < 1) pick y
    -> the axis src x (0, 1, 0) = (1, 0, 0): qd_red = (0, 1, 0, 0), |qd_red(1)| = 1 > 1 - 1e-5 -> full
    attitude: qd_red = qd, q_mix = identity, qe = q^-1 = (cos(pi/2), -1, 0, 0); its w (6e-17 here,
    -4e-8 in float32) is below FLT_EPSILON, so canonical takes x's sign: (.., 1, 0, 0) -> roll rate
    +2 * 6.5 = +13 rad/s (FRD x = FLU x). The old port kept qe as it was (w > 0) and rolled at -13.
    """
    q = _quat_axis_angle((1, 0, 0), math.pi)
    assert attitude_rate_setpoint(tuple(q), (1.0, 0.0, 0.0, 0.0), (6.5, 6.5, 2.8), 0.4) == pytest.approx(
        (13.0, 0.0, 0.0), abs=1e-9
    )


def test_item7_anti_parallel_thrust_uses_px4s_half_turn_axis():
    """Quaternion.hpp, Quaternion(src, dst, eps = 1e-5), v1.15: for anti-parallel vectors a half turn
    about src x e, e the basis vector of src's smallest |component|; then AttitudeControl::update.

    By hand: the vehicle pitched by -150 deg about North (ENU y): body up a = (-0.5, 0, -0.866) ENU, so
    src (body down, NED) = (0, 0.5, -0.866); smallest |component|: x (North) -> src x (1, 0, 0) =
    (0, -0.866, -0.5) NED = n = (-0.866, 0, 0.5) ENU. |qd_red(1)|, |qd_red(2)| < 1 - 1e-5: reduced
    attitude q_r = (0, n) q. Setpoint q_sp = q_r * yaw_body(60 deg) (tilt exactly opposite, yaw off by
    60 deg): q_mix = yaw 60 deg (FRD: (cos 30, 0, 0, -sin 30)); qd = q_r * yaw_body(0.4 * 60 deg);
    q^-1 q_r = R^T n = a half turn about body x (pitch 150 deg maps n to (1, 0, 0)), so
    qe = (0, 1, 0, 0) * (cos 12, 0, 0, sin 12) = (0, cos 12, -sin 12, 0) FLU = (0, cos 12, sin 12, 0) FRD
    -> rates FRD 2 * 6.5 * (cos 12, sin 12, 0), FLU (12.716, -2.703, 0). The old port found the axis
    a x (1, 0, 0) = (0, -1, 0), took it as degenerate and flew the full attitude, (11.26, -6.5, 0).
    """
    q = _quat_axis_angle((0, 1, 0), -math.radians(150))
    n = np.array([-math.sqrt(3) / 2, 0.0, 0.5])
    q_r = q_mul(np.array([0.0, *n]), q)
    q_sp = q_mul(q_r, _quat_axis_angle((0, 0, 1), math.radians(60)))
    rate = attitude_rate_setpoint(tuple(q), tuple(q_sp), (6.5, 6.5, 2.8), 0.4)
    c, s = math.cos(math.radians(12)), math.sin(math.radians(12))
    assert rate == pytest.approx((13.0 * c, -13.0 * s, 0.0), abs=1e-9)
    # and the reference agrees (NED/FRD)
    ref = attitude_control_ref(q_enu_flu_to_ned_frd(q), q_enu_flu_to_ned_frd(q_sp), (6.5, 6.5, 2.8), 0.4)
    np.testing.assert_allclose(rate, T_BODY @ ref, atol=1e-9)


def test_item7_the_twin_turns_the_same_way():
    """The batched twin on the three cases above (and their sign-flipped quaternions)."""
    q_yaw = np.array([1.0, 0.0, 0.0, 0.0])
    q_up = _quat_axis_angle((1, 0, 0), math.pi)
    q_pitch = _quat_axis_angle((0, 1, 0), -math.radians(150))
    q_r = q_mul(np.array([0.0, -math.sqrt(3) / 2, 0.0, 0.5]), q_pitch)
    cases = [
        (q_yaw, _quat_axis_angle((0, 0, 1), math.pi)),
        (q_up, np.array([1.0, 0.0, 0.0, 0.0])),
        (q_pitch, q_mul(q_r, _quat_axis_angle((0, 0, 1), math.radians(60)))),
    ]
    cases += [(-a, -b) for a, b in cases]
    qs = np.array([c[0] for c in cases]).T
    qsps = np.array([c[1] for c in cases]).T
    twin = np.array(_attitude_rate_setpoint(tuple(qs), tuple(qsps), (6.5, 6.5, 2.8), 0.4)).T
    for (q, q_sp), r in zip(cases, twin, strict=True):
        np.testing.assert_allclose(
            r, attitude_rate_setpoint(tuple(q), tuple(q_sp), (6.5, 6.5, 2.8), 0.4), atol=1e-12
        )


# ================================================================================================
# Agreement with the reference: random single steps
# ================================================================================================
def _random_case(rng: np.random.Generator):
    gp = {
        "MPC_XY_P": rng.uniform(0.2, 2.0),
        "MPC_Z_P": rng.uniform(0.2, 1.5),
        "MPC_XY_VEL_P_ACC": rng.uniform(1.2, 5.0),
        "MPC_XY_VEL_I_ACC": rng.uniform(0.0, 3.0),
        "MPC_XY_VEL_D_ACC": rng.uniform(0.0, 2.0),
        "MPC_Z_VEL_P_ACC": rng.uniform(2.0, 15.0),
        "MPC_Z_VEL_I_ACC": rng.uniform(0.2, 3.0),
        "MPC_Z_VEL_D_ACC": rng.uniform(0.0, 2.0),
        "MPC_XY_VEL_MAX": rng.uniform(1.0, 20.0),
        "MPC_Z_VEL_MAX_UP": rng.uniform(0.5, 8.0),
        "MPC_Z_VEL_MAX_DN": rng.uniform(0.5, 4.0),
        "MPC_TILTMAX_AIR": rng.uniform(20.0, 89.0),
        "MPC_THR_MIN": rng.uniform(0.05, 0.3),
        "MPC_THR_MAX": rng.uniform(0.6, 1.0),
        "MPC_THR_XY_MARG": rng.uniform(0.0, 0.5),
        "MPC_VELD_LP": rng.uniform(1.0, 10.0),
        "MC_ROLL_P": rng.uniform(1.0, 12.0),
        "MC_PITCH_P": rng.uniform(1.0, 12.0),
        "MC_YAW_P": rng.uniform(0.5, 5.0),
        "MC_YAW_WEIGHT": rng.choice([rng.uniform(0.0, 1.0), 0.0, 1.0]),
        "MC_ROLLRATE_MAX": rng.uniform(30.0, 1800.0),
        "MC_PITCHRATE_MAX": rng.uniform(30.0, 1800.0),
        "MC_YAWRATE_MAX": rng.uniform(30.0, 1800.0),
    }
    mass, hover = rng.uniform(0.5, 3.0), rng.uniform(0.2, 0.8)
    sp_pos = rng.normal(size=3) * 2.0
    pos = sp_pos + rng.normal(size=3) * rng.choice([0.05, 1.0, 5.0, 40.0])
    vel = rng.normal(size=3) * rng.choice([0.1, 2.0, 8.0])
    kind = rng.integers(4)
    if kind == 0:  # near level
        q = np.array([1.0, 0, 0, 0]) + 0.3 * rng.normal(size=4)
    elif kind == 1:  # any attitude
        q = rng.normal(size=4)
    elif kind == 2:  # near upside down
        q = np.array([0.0, *rng.normal(size=2), 0.0]) + 0.1 * rng.normal(size=4)
    else:  # level, any heading
        q = _quat_axis_angle((0, 0, 1), rng.uniform(-math.pi, math.pi))
    q /= np.linalg.norm(q)
    vff = rng.normal(size=3) * rng.choice([0.0, 1.0, 10.0])
    aff = rng.normal(size=3) * rng.choice([0.0, 1.0, 5.0])
    yaw = rng.uniform(-math.pi, math.pi)
    vel_int = rng.normal(size=3) * rng.choice([0.0, 1.0, 6.0])  # z beyond g: constrained before use
    vel_dot = rng.normal(size=3) * rng.choice([0.0, 1.0, 5.0])
    dt = rng.uniform(0.004, 0.05)
    st = VehicleState(0.0, pos, vel, q, rng.normal(size=3))
    return gp, mass, hover, st, PositionSetpoint(sp_pos, yaw, vff, aff), vel_int, vel_dot, dt


def _port(gp, mass, hover, vel_int, vel_dot) -> Px4Controller:
    ctl = Px4Controller(Px4Gains(**gp), mass, hover)
    ctl.vel_int = [float(v) for v in vel_int]
    ctl._vel_dot = [float(v) for v in vel_dot]  # the D-term input; no previous velocity: used as is
    return ctl


def test_single_steps_agree_with_the_reference_over_random_cases():
    """400 random single steps (gains in PX4's ranges, states from hover to inverted and 40 m off,
    feed-forwards, integrators past their z limit): every output and the integrator after the step
    within 1e-5 relative of ``px4_reference``; saturated (max and min) and unsaturated thrust, the tilt
    limit, the horizontal saturation and every constrainXY branch that random inputs reach are
    exercised."""
    rng = np.random.default_rng(12)
    seen: dict[str, int] = {}
    worst = 0.0
    for _ in range(400):
        gp, mass, hover, st, sp, vel_int, vel_dot, dt = _random_case(rng)
        ctl = _port(gp, mass, hover, vel_int, vel_dot)
        out = ctl.step(st, sp, dt)
        ref = run_reference(gp, hover, st, sp, vel_int, vel_dot, dt)
        assert_matches_reference(ctl, out, ref, ctl.vel_int)
        worst = max(worst, float(np.abs(out.rate_sp_flu_rad_s - T_BODY @ ref.rate_sp).max()))
        for name, hit in (
            (f"vel limit {ref.vel_limit_branch}", True),
            ("thrust at max", ref.unsat_z_up >= gp["MPC_THR_MAX"]),
            ("thrust at min", ref.unsat_z_up <= max(gp["MPC_THR_MIN"], 1e-3) + 1e-12),
            ("thrust unsaturated", not ref.xy_saturated and ref.unsat_z_up < gp["MPC_THR_MAX"]),
            ("xy saturated", ref.xy_saturated),
            ("tilt limited", ref.tilt_limited),
            ("z integrator stopped", ref.z_stopped),
            ("vel_int z past g", abs(vel_int[2]) > G),
        ):
            seen[name] = seen.get(name, 0) + int(hit)
    for name in (
        "vel limit 1",
        "vel limit 2",
        "vel limit 5",
        "thrust at max",
        "thrust at min",
        "thrust unsaturated",
        "xy saturated",
        "tilt limited",
        "z integrator stopped",
        "vel_int z past g",
    ):
        assert seen.get(name, 0) >= 10, (name, seen)
    assert worst < 1e-9, worst


def test_batched_twin_agrees_with_the_reference_over_random_cases():
    """The batched twin (finite inputs) on the same kind of random single steps, per gain set."""
    rng = np.random.default_rng(13)
    for _ in range(20):
        gp, mass, hover, *_ = _random_case(rng)
        n = 20
        cases = [_random_case(rng)[3:] for _ in range(n)]
        dt = 0.025
        bc = BatchedPx4Controller(n, Px4Gains(**gp), mass, hover)
        bc._vel_int[:] = np.array([c[2] for c in cases]).T
        bc._vel_dot[:] = np.array([c[3] for c in cases]).T  # no previous velocity: used as is
        out = bc.step(
            np.array([c[0].pos_enu_m for c in cases]),
            np.array([c[0].vel_enu_m_s for c in cases]),
            np.array([c[0].quat_enu_flu for c in cases]),
            np.array([c[1].pos_enu_m for c in cases]),
            np.array([c[1].yaw_rad for c in cases]),
            dt,
            vel_ff_enu_m_s=np.array([c[1].vel_ff_enu_m_s for c in cases]),
            acc_ff_enu_m_s2=np.array([c[1].acc_ff_enu_m_s2 for c in cases]),
        )
        for i, (st, sp, vel_int, vel_dot, _dt) in enumerate(cases):
            ref = run_reference(gp, hover, st, sp, vel_int, vel_dot, dt)
            np.testing.assert_allclose(out.rate_sp_flu_rad_s[i], T_BODY @ ref.rate_sp, rtol=1e-5, atol=1e-9)
            np.testing.assert_allclose(
                out.thrust_n[i], np.linalg.norm(ref.thr_sp) * bc.max_thrust_n, rtol=1e-5
            )
            np.testing.assert_allclose(out.vel_sp_enu_m_s[i], swap(ref.vel_sp), rtol=1e-5, atol=1e-9)
            np.testing.assert_allclose(bc.vel_int_enu_m_s2[i], swap(ref.vel_int), rtol=1e-5, atol=1e-9)


# ================================================================================================
# Item 6, exhaustively: every NaN pattern of the setpoint and state fields
# ================================================================================================
SP_COMPONENTS = [("pos_enu_m", i) for i in range(3)] + [("yaw_rad", None)]
SP_COMPONENTS += [("vel_ff_enu_m_s", i) for i in range(3)] + [("acc_ff_enu_m_s2", i) for i in range(3)]
STATE_COMPONENTS = (
    [("t_s", None)] + [("pos_enu_m", i) for i in range(3)] + [("vel_enu_m_s", i) for i in range(3)]
)
STATE_COMPONENTS += [("quat_enu_flu", i) for i in range(4)] + [("rate_flu_rad_s", i) for i in range(3)]


def _with_nan(obj, components, bad=NAN):
    changes = {}
    for name, i in components:
        if i is None:
            changes[name] = bad
        else:
            v = np.array(changes.get(name, getattr(obj, name)), float)
            v[i] = bad
            changes[name] = v
    return replace(obj, **changes)


BASE_STATE = _state(pos=(0.4, -0.3, 1.2), vel=(0.5, -0.2, 0.3), q=_quat_axis_angle((0.2, -0.1, 1.0), 0.5))
BASE_SP = _sp(pos=(0.0, 0.5, 1.0), yaw=0.3, vel=(0.2, 0.1, -0.1), acc=(0.1, -0.3, 0.2))


def _warm_controller() -> Px4Controller:
    ctl = _ctl(MPC_XY_VEL_D_ACC=0.3, MPC_Z_VEL_D_ACC=0.2)
    for k in range(4):  # integrators and the derivative filter away from zero
        ctl.step(_state(pos=(0.5 - 0.05 * k, -0.4, 1.3), vel=(0.4 - 0.1 * k, -0.1, 0.2)), BASE_SP, DT)
    return ctl


def _check_nan_step(ctl: Px4Controller, st: VehicleState, sp: PositionSetpoint, bad_state: bool):
    gp = {**BASE, "MPC_XY_VEL_D_ACC": 0.3, "MPC_Z_VEL_D_ACC": 0.2}
    vel_int_before = list(ctl.vel_int)
    out = ctl.step(st, sp, DT)
    if bad_state:
        assert not out.valid and "VehicleState." in out.reason, out.reason
    else:
        ref = run_reference(gp, HOVER_NORM, st, sp, vel_int_before, ctl._vel_dot, DT)
        assert out.valid == ref.valid, (out.reason, sp)
        if out.valid:  # PX4's meaning flown, to the last bits
            assert_matches_reference(ctl, out, ref, ctl.vel_int, rtol=1e-9, atol=1e-9)
    if out.valid:
        assert np.isfinite(out.rate_sp_flu_rad_s).all() and math.isfinite(out.thrust_n)
        assert np.isfinite(out.acc_sp_enu_m_s2).all() and np.isfinite(out.quat_sp_enu_flu).all()
    else:  # refused: no finite command, the integrators as they were
        assert out.reason
        assert np.isnan(out.rate_sp_flu_rad_s).all() and math.isnan(out.thrust_n)
        assert ctl.vel_int == vel_int_before
    assert all(math.isfinite(v) for v in (*ctl.vel_int, *ctl._vel_dot))
    # the next valid step is sane: finite, and PX4's answer from the state the controller is left in
    vel_int_before = list(ctl.vel_int)
    nxt = ctl.step(BASE_STATE, BASE_SP, DT)
    ref = run_reference(gp, HOVER_NORM, BASE_STATE, BASE_SP, vel_int_before, ctl._vel_dot, DT)
    assert_matches_reference(ctl, nxt, ref, ctl.vel_int, rtol=1e-9, atol=1e-9)
    return out.valid


def test_every_nan_pattern_of_the_setpoint_is_px4s_meaning_or_refused():
    """All 1024 subsets of the 10 setpoint components (position x, y, z, yaw, velocity and acceleration
    feed-forward x, y, z) set to NaN, from a controller with history: either the step equals PX4's
    (PositionControl::update with its NaN handling, ``px4_reference``) and is finite with finite
    integrators, or it is refused exactly when PositionControl::_inputValid says invalid; and the next
    valid step is PX4's."""
    n_valid = n_refused = 0
    for k in range(len(SP_COMPONENTS) + 1):
        for comps in itertools.combinations(SP_COMPONENTS, k):
            ok = _check_nan_step(_warm_controller(), BASE_STATE, _with_nan(BASE_SP, comps), False)
            n_valid += ok
            n_refused += not ok
    # valid: x/y pairs both set or both NaN in each of position, velocity, acceleration, at least one
    # set (7 of 64 patterns); z at least one set (7 of 8); yaw either way (2): 98
    assert n_valid == 7 * 7 * 2 and n_refused == 1024 - 98


def test_every_nan_in_the_state_is_refused():
    """Each state component NaN (and inf), alone, in pairs and mixed with setpoint NaNs: refused (the
    whole state estimate must be finite: stricter than PositionControl::_inputValid, which checks only
    the states of the controlled axes), never a finite command, integrators untouched, the next valid
    step PX4's."""
    for comps in itertools.combinations(STATE_COMPONENTS, 1):
        for bad in (NAN, math.inf, -math.inf):
            _check_nan_step(_warm_controller(), _with_nan(BASE_STATE, comps, bad), BASE_SP, True)
    for comps in itertools.combinations(STATE_COMPONENTS, 2):
        _check_nan_step(_warm_controller(), _with_nan(BASE_STATE, comps), BASE_SP, True)
    rng = np.random.default_rng(6)
    for _ in range(200):
        st_comps = [c for c in STATE_COMPONENTS if rng.random() < 0.2]
        sp_comps = [c for c in SP_COMPONENTS if rng.random() < 0.3]
        st = _with_nan(BASE_STATE, st_comps) if st_comps else BASE_STATE
        _check_nan_step(_warm_controller(), st, _with_nan(BASE_SP, sp_comps), bool(st_comps))


def test_refused_dt_and_overflow():
    """A non-finite or negative dt, and a finite input whose arithmetic overflows (PositionControl::update
    returns false when the acceleration or thrust setpoint is not finite): refused, state untouched."""
    for dt in (NAN, math.inf, -0.01):
        ctl = _warm_controller()
        before = list(ctl.vel_int)
        out = ctl.step(BASE_STATE, BASE_SP, dt)
        assert not out.valid and "dt_s" in out.reason and ctl.vel_int == before
    ctl = _warm_controller()
    before = list(ctl.vel_int)
    out = ctl.step(BASE_STATE, _sp(acc=(0.1, -0.3, 1e308)), DT)  # 1e308 / g * hover: inf thrust
    assert not out.valid and "non-finite" in out.reason and ctl.vel_int == before
    # huge but finite demands keep their direction (no overflow in the norm): full tilt West, not East
    out = _ctl().step(_state(), _sp(acc=(-1e300, 0.0, 0.0)), DT)
    assert out.valid and out.rate_sp_flu_rad_s[1] < 0.0  # FLU pitch rate < 0: thrust tilts toward -x
    assert out.thrust_n == pytest.approx(MASS_KG * G / math.cos(math.radians(50.0)))  # at the tilt limit
