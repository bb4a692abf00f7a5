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
  (PX4 takes it from its estimator);
* an input PX4's ``PositionControl::_inputValid`` rejects, or any non-finite value in the vehicle state
  (stricter than PX4, which only needs the states of the controlled axes), is refused: the output is
  flagged ``valid=False`` with the reason and carries NaN setpoints (a non-finite command, which every
  consumer replaces: ``core.safety.limit_command``), and the controller's state is left untouched.
  PX4's module-level failsafe setpoint (MulticopterPositionControl::generateFailsafeSetpoint) is not
  part of PositionControl and is not ported.

NaN (any non-finite value) in a setpoint component means "not controlled", as in PX4
(PositionControl.cpp, v1.15): a NaN position axis is velocity-controlled (velocity feed-forward as the
velocity setpoint), a NaN velocity too gives an acceleration-only axis (acceleration feed-forward), a NaN
acceleration feed-forward is no feed-forward; x and y come in pairs; a NaN yaw holds the current heading
(PositionControl::update: ``_yaw_sp = isfinite(_yaw_sp) ? _yaw_sp : _yaw``).

Pure: values in, values out, state only in the explicit integrator and filter (``reset()``).
The arithmetic is on plain floats (3-tuples): it runs every control tick and numpy's per-call
overhead on 3-vectors is larger than the work (docs/BENCHMARKS.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.hover_thrust_estimator import HoverThrustEstimator, HteParams
from flowdrone_app.core.types import PositionSetpoint, VehicleState
from flowdrone_app.core.slot_init import slot_init

GRAVITY_M_S2 = 9.80665
FLT_EPSILON = 1.1920929e-07  # float32 epsilon: PX4's matrix::Quaternion::canonical threshold
QUAT_TWO_VECTORS_EPS = 1e-5  # matrix::Quaternion(src, dst)'s default eps for the anti-parallel case
HOVER_THRUST_BOUNDS = (0.05, 0.9)  # PositionControl::HOVER_THRUST_MIN, _MAX (setHoverThrust's constrain)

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


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class Px4Output:
    """One step of the controller: the rate+thrust setpoint and the intermediate setpoints."""

    rate_sp_flu_rad_s: np.ndarray
    thrust_n: float
    acc_sp_enu_m_s2: np.ndarray
    vel_sp_enu_m_s: np.ndarray  # NaN on an acceleration-only axis (PX4's velocity setpoint there)
    quat_sp_enu_flu: np.ndarray
    hover_thrust_norm: float  # the hover thrust this step flew by (MPC_THR_HOVER or the HTE's); NaN: refused
    valid: bool = True  # False: the input was refused, every setpoint above is NaN
    reason: str = ""  # why the input was refused ("" when valid)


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


def _qcanon_body(q: Q4) -> Q4:
    """PX4's ``Quaternion::canonical`` of a body-frame rotation, given and returned in FLU.

    PX4 takes the sign of the first component of (w, x, y, z) whose magnitude exceeds FLT_EPSILON, in
    FRD, which is (w, x, -y, -z) of the FLU quaternion: a half turn (w ~ 0) then turns the way PX4 turns.
    """
    w, x, y, z = q
    if abs(w) > FLT_EPSILON:
        neg = w < 0.0
    elif abs(x) > FLT_EPSILON:
        neg = x < 0.0
    elif abs(y) > FLT_EPSILON:
        neg = y > 0.0  # FRD y = -y
    elif abs(z) > FLT_EPSILON:
        neg = z > 0.0  # FRD z = -z
    else:
        return q
    return (-w, -x, -y, -z) if neg else q


def _qz_axis(q: Q4) -> V3:
    """Third column of the rotation matrix: the body z axis in the world frame."""
    w, x, y, z = q
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def _q_from_two_vectors(a: V3, b: V3) -> Q4:
    """PX4's ``matrix::Quaternion(src, dst)`` (the world-frame rotation taking ``a`` to ``b``) for body z
    axes: ``a`` and ``b`` are body up (FLU z) in ENU, PX4's ``src``/``dst`` body down (FRD z) in NED.

    Anti-parallel (|a x b| < 1e-5 and a . b < 0): a half turn about ``src x e``, ``e`` the NED basis
    vector along the smallest |component| of ``src`` (PX4's comparisons, ties included). With ``M`` the
    NED -> ENU rotation, ``M(src x e) = (-a) x M e = M e x a``; ``M e`` is North (0, 1, 0), East (1, 0, 0)
    or Down (0, 0, -1) in ENU, and |src| is (|a_y|, |a_x|, |a_z|).
    """
    c = _cross(a, b)
    dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    if math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) < QUAT_TWO_VECTORS_EPS and dot < 0.0:
        n_abs, e_abs, d_abs = abs(a[1]), abs(a[0]), abs(a[2])
        if n_abs < e_abs:
            e = (0.0, 1.0, 0.0) if n_abs < d_abs else (0.0, 0.0, -1.0)
        else:
            e = (1.0, 0.0, 0.0) if e_abs < d_abs else (0.0, 0.0, -1.0)
        c = _cross(e, a)
        w = 0.0
    else:
        w = dot + math.sqrt(
            (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]) * (b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        )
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


def yaw_weight_and_gain(gain_yaw: float, yaw_weight: float) -> tuple[float, float]:
    """PX4 AttitudeControl::setProportionalGain: the yaw weight constrained to [0, 1] and the yaw gain
    divided by it (when above 1e-4), so that the small-error yaw gain is still ``gain_yaw``."""
    w = min(max(yaw_weight, 0.0), 1.0)
    return w, (gain_yaw / w if w > 1e-4 else gain_yaw)


def attitude_rate_setpoint(q: Q4, q_sp: Q4, gain: V3, yaw_weight: float) -> V3:
    """PX4 AttitudeControl::update: body-rate setpoint (FLU, rad/s) from the current and desired attitude.

    The tilt error is corrected first (the reduced attitude); yaw is weighted by ``yaw_weight``
    (MC_YAW_WEIGHT) and its gain rescaled so that the small-error yaw gain is still ``gain[2]``. The
    quaternions are ENU/FLU; the two quaternions PX4 canonicalizes (``q_mix``, ``qe``) are body-frame
    rotations and get PX4's canonical sign as taken in FRD (``_qcanon_body``). No rate limit here.
    """
    w_yaw, k_yaw = yaw_weight_and_gain(gain[2], yaw_weight)
    qd_red = _q_from_two_vectors(_qz_axis(q), _qz_axis(q_sp))
    # |x| or |y| near 1 (PX4's components 1 and 2 are y and x here: the same test)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = q_sp  # exactly opposite thrust directions: full attitude control, as PX4
    else:
        qd_red = _qmul(qd_red, q)
    q_mix = _qcanon_body(_qmul(_qconj(qd_red), q_sp))
    w = max(-1.0, min(1.0, q_mix[0]))
    z = max(-1.0, min(1.0, q_mix[3]))  # FRD z is -z: asin and sin are odd, the yaw quaternion maps back
    qd = _qmul(qd_red, (math.cos(w_yaw * math.acos(w)), 0.0, 0.0, math.sin(w_yaw * math.asin(z))))
    qe = _qcanon_body(_qmul(_qconj(q), qd))
    return (2.0 * qe[1] * gain[0], 2.0 * qe[2] * gain[1], 2.0 * qe[3] * k_yaw)


def constrain_xy(v0: tuple[float, float], v1: tuple[float, float], max_norm: float) -> tuple[float, float]:
    """PX4 ControlMath::constrainXY: ``v0 + v1`` limited to ``max_norm``, ``v0`` (the position P part)
    having priority over ``v1`` (the feed-forward): v1 is shortened first, along its own direction."""
    sx, sy = v0[0] + v1[0], v0[1] + v1[1]
    if math.hypot(sx, sy) <= max_norm:
        return (sx, sy)
    n0 = math.hypot(v0[0], v0[1])
    if n0 >= max_norm:
        return (v0[0] / n0 * max_norm, v0[1] / n0 * max_norm)
    if math.hypot(v1[0] - v0[0], v1[1] - v0[1]) < 0.001:
        return (v0[0] / n0 * max_norm, v0[1] / n0 * max_norm)
    n1 = math.hypot(v1[0], v1[1])
    if n0 < 0.001:
        return (v1[0] / n1 * max_norm, v1[1] / n1 * max_norm)
    ux, uy = v1[0] / n1, v1[1] / n1
    m = ux * v0[0] + uy * v0[1]
    c = v0[0] * v0[0] + v0[1] * v0[1] - max_norm * max_norm
    s = -m + math.sqrt(m * m - c)
    return (v0[0] + ux * s, v0[1] + uy * s)


def _add_if_not_nan(setpoint: float, addition: float) -> float:
    """PX4 ControlMath::addIfNotNan: the sum; the addition where the setpoint is NaN; else unchanged."""
    if math.isfinite(setpoint):
        return setpoint + addition if math.isfinite(addition) else setpoint
    return addition


def _yaw_of(q: Q4) -> float:
    """Heading (ENU, from East, CCW) of an attitude: the Z-Y-X Euler yaw (PX4's ``heading`` in NED is
    pi/2 minus it)."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


_SETPOINT_FIELDS = ("pos_enu_m", "vel_ff_enu_m_s", "acc_ff_enu_m_s2")
_STATE_FIELDS = ("pos_enu_m", "vel_enu_m_s", "quat_enu_flu", "rate_flu_rad_s")


def input_refusal(state: VehicleState, sp: PositionSetpoint, dt_s: float) -> str:
    """Why the controller refuses this input ("" when it takes it): PX4's PositionControl::_inputValid
    (every axis needs a position, velocity or acceleration setpoint; x and y come in pairs), any
    non-finite value in the vehicle state (stricter than PX4: the whole state estimate must be finite) or
    a non-finite or negative ``dt_s``."""
    for name in _STATE_FIELDS:
        v = getattr(state, name).tolist()
        if not all(math.isfinite(c) for c in v):
            return f"VehicleState.{name} not finite: {v}"
    if not math.isfinite(state.t_s):
        return f"VehicleState.t_s not finite: {state.t_s}"
    if not (math.isfinite(dt_s) and dt_s >= 0.0):
        return f"dt_s must be finite and >= 0, got {dt_s}"
    fin = [[math.isfinite(c) for c in getattr(sp, name).tolist()] for name in _SETPOINT_FIELDS]
    for i, axis in enumerate("xyz"):
        if not (fin[0][i] or fin[1][i] or fin[2][i]):
            return (
                f"PositionSetpoint: no setpoint on the {axis} axis (pos_enu_m[{i}], vel_ff_enu_m_s[{i}] "
                f"and acc_ff_enu_m_s2[{i}] all NaN)"
            )
    for name, f in zip(_SETPOINT_FIELDS, fin, strict=True):
        if f[0] != f[1]:
            return f"PositionSetpoint.{name}: x and y must both be set or both NaN, got {getattr(sp, name)}"
    return ""


PROFILES = ("px4", "paper")


def velocity_gain_scale(profile: str, mass_kg: float) -> float:
    """What the velocity loop's gains are multiplied by: 1 for PX4 v1.15 (MPC_*_VEL_*_ACC are
    accelerations per m/s), 1/mass for the authors' port, whose same values give newtons
    (bobzwik's Quadcopter_SimCon ``xy_vel_control``: thrust = P e - D v' + m a_ff + integral, in N)."""
    if profile == "px4":
        return 1.0
    if profile == "paper":
        return 1.0 / mass_kg
    raise ValueError(f"controller profile {profile!r}: one of {', '.join(PROFILES)}")


class Px4Controller:
    """PX4 position + attitude control: ``step(state, setpoint, dt_s) -> Px4Output``."""

    def __init__(
        self,
        gains: Px4Gains,
        mass_kg: float,
        hover_thrust_norm: float,
        profile: str = "px4",
        hte: HteParams | None = None,
    ) -> None:
        if not 0.0 < hover_thrust_norm < 1.0:
            raise ValueError(f"hover_thrust_norm must be in (0, 1), got {hover_thrust_norm}")
        g = gains
        self.gains = gains
        self.profile = profile
        # PX4's hover-thrust estimator (MPC_USE_HTE = 1, PX4's default); None: MPC_THR_HOVER throughout
        self.hte = HoverThrustEstimator(hte, hover_thrust_norm) if hte is not None else None
        vel_scale = velocity_gain_scale(profile, mass_kg)
        self.hover_thrust_n = mass_kg * GRAVITY_M_S2
        self.max_thrust_n = self.hover_thrust_n / hover_thrust_norm
        self.nominal_hover_thrust_norm = hover_thrust_norm
        self._nominal_hover_thrust_n = self.hover_thrust_n
        self.thr_min_n = g.MPC_THR_MIN * self.max_thrust_n
        self.thr_max_n = g.MPC_THR_MAX * self.max_thrust_n
        self.thr_xy_margin_n = g.MPC_THR_XY_MARG * self.max_thrust_n
        self._pos_p = (g.MPC_XY_P, g.MPC_XY_P, g.MPC_Z_P)
        self._vel_p = tuple(
            vel_scale * k for k in (g.MPC_XY_VEL_P_ACC, g.MPC_XY_VEL_P_ACC, g.MPC_Z_VEL_P_ACC)
        )
        self._vel_i = tuple(
            vel_scale * k for k in (g.MPC_XY_VEL_I_ACC, g.MPC_XY_VEL_I_ACC, g.MPC_Z_VEL_I_ACC)
        )
        self._vel_d = tuple(
            vel_scale * k for k in (g.MPC_XY_VEL_D_ACC, g.MPC_XY_VEL_D_ACC, g.MPC_Z_VEL_D_ACC)
        )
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
        self._acc_sp_z = 0.0
        lo, hi = HOVER_THRUST_BOUNDS  # PX4's setHoverThrust(MPC_THR_HOVER)
        self.hover_thrust_n = self.max_thrust_n * min(max(self.nominal_hover_thrust_norm, lo), hi)
        self._hte_prev: tuple[float, float] | None = None  # (v_z, body z_up) of the last tick
        self._thrust_out_n = math.nan  # the collective thrust of the last step
        if self.hte is not None:
            self.hte.reset()

    @property
    def hover_thrust_norm(self) -> float:
        return self.hover_thrust_n / self.max_thrust_n

    @property
    def kappa(self) -> float:
        """The thrust effectiveness PX4's hover thrust implies (MPC_THR_HOVER / the hover thrust flown):
        1 while the estimate is the nominal one, below 1 for a heavier vehicle or weaker propulsion."""
        return self.nominal_hover_thrust_norm / self.hover_thrust_norm

    def update_hover_thrust(self, hover_thrust_norm: float) -> None:
        """A new hover thrust (normalized) from an estimator, without a bump in the thrust: PX4's
        PositionControl::updateHoverThrust (v1.15), what mc_pos_control does with a valid hover-thrust
        estimate (MPC_USE_HTE): setHoverThrust bounds it to [0.05, 0.9], and the vertical integrator
        absorbs the change so that the last acceleration setpoint gives the same thrust under the new
        hover thrust. Not finite: ignored."""
        if not math.isfinite(hover_thrust_norm):
            return
        lo, hi = HOVER_THRUST_BOUNDS
        previous = self.hover_thrust_n
        self.hover_thrust_n = self.max_thrust_n * min(max(hover_thrust_norm, lo), hi)
        # ENU: T = Th (1 + a_z / g), so a_z' = (a_z + g) Th / Th' - g keeps T
        a = self._acc_sp_z
        self.vel_int[2] += (a + GRAVITY_M_S2) * previous / self.hover_thrust_n - GRAVITY_M_S2 - a

    def absorb_vertical_feedforward(self, acc_z_m_s2: float) -> None:
        """Move a vertical acceleration feedforward that is about to stop into the vertical integrator
        (bounded to +-g, as PX4 bounds it before use), so that the next setpoint without it asks for the
        same thrust: a handover from a controller whose feedforward carried part of the weight (the
        observer's, before or beside PX4's hover-thrust estimate) to PX4 alone. FlowDrone's, not PX4's:
        PX4 has no feedforward that stops."""
        if math.isfinite(acc_z_m_s2):
            self.vel_int[2] = max(-GRAVITY_M_S2, min(GRAVITY_M_S2, self.vel_int[2] + acc_z_m_s2))

    def thrust_vector(self, acc_sp: V3) -> V3:
        """Acceleration setpoint (ENU) -> tilt-limited thrust vector (N, ENU), before saturation
        (PositionControl::_accelerationControl, horizontal and vertical acceleration decoupled)."""
        n = math.hypot(acc_sp[0], acc_sp[1], GRAVITY_M_S2)  # no overflow: a huge demand keeps its direction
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

    def _estimate_hover_thrust(
        self, vel: list[float], qv: list[float], dt_s: float, sent: float | None
    ) -> None:
        """PX4's hover-thrust estimator on the last tick (the vertical velocity's change and the vertical
        thrust sent: ``sent``, else this controller's own output), then, while its estimate is valid,
        updateHoverThrust (MulticopterPositionControl: before the position control of the cycle)."""
        if self.hte is None:
            return
        z_up = 1.0 - 2.0 * (qv[1] * qv[1] + qv[2] * qv[2])  # the body's up axis, its world z
        prev = self._hte_prev
        self._hte_prev = (vel[2], z_up)
        if prev is None:
            return
        thrust = self._thrust_out_n if sent is None else sent
        acc = (vel[2] - prev[0]) / dt_s if dt_s > 0.0 else math.nan
        hover = self.hte.update(dt_s, acc, thrust * prev[1] / self.max_thrust_n, (vel[0], vel[1], vel[2]))
        if hover is not None:
            self.update_hover_thrust(hover)

    def _refuse(self, reason: str) -> Px4Output:
        # the state is untouched; the derivative filter restarts (holding its value) at the next valid step
        self._vel_prev = None
        self._hte_prev = None  # and the hover-thrust estimator skips the tick after
        nan3 = np.full(3, math.nan)
        nan4 = np.full(4, math.nan)
        return Px4Output(nan3, math.nan, nan3.copy(), nan3.copy(), nan4, math.nan, False, reason)

    def step(
        self, state: VehicleState, sp: PositionSetpoint, dt_s: float, thrust_sent_n: float | None = None
    ) -> Px4Output:
        """One tick of PositionControl::update and AttitudeControl::update (v1.15), or a refusal
        (``valid=False``, NaN setpoints, state untouched) of an input PX4 would not fly. Before them,
        with MPC_USE_HTE, the hover-thrust estimator's step: ``thrust_sent_n`` is the collective thrust
        sent on the previous tick where it was not this controller's output (a residual added to it)."""
        g = self.gains
        pos = state.pos_enu_m.tolist()
        vel = state.vel_enu_m_s.tolist()
        qv = state.quat_enu_flu.tolist()
        pos_sp = sp.pos_enu_m.tolist()
        vff = sp.vel_ff_enu_m_s.tolist()
        aff = sp.acc_ff_enu_m_s2.tolist()
        # fast path: a finite sum means every value is finite; else (a NaN, an inf, an overflow) look closer
        checked = (*pos, *vel, *qv, *state.rate_flu_rad_s.tolist(), *pos_sp, *vff, *aff, state.t_s, dt_s)
        if not (math.isfinite(sum(checked)) and dt_s >= 0.0):
            refusal = input_refusal(state, sp, dt_s)
            if refusal:
                return self._refuse(refusal)
        self._estimate_hover_thrust(vel, qv, dt_s, thrust_sent_n)
        # _positionControl: position P; a NaN position or feed-forward has no influence
        # (3-vectors written out component by component here and below: cheaper than comprehensions)
        kpos = self._pos_p
        vel_sp_pos = (
            kpos[0] * (pos_sp[0] - pos[0]),
            kpos[1] * (pos_sp[1] - pos[1]),
            kpos[2] * (pos_sp[2] - pos[2]),
        )
        vel_sp = [  # NaN: acceleration only
            _add_if_not_nan(vff[0], vel_sp_pos[0]),
            _add_if_not_nan(vff[1], vel_sp_pos[1]),
            _add_if_not_nan(vff[2], vel_sp_pos[2]),
        ]
        p0 = [c if math.isfinite(c) else 0.0 for c in vel_sp_pos]
        if math.isfinite(vel_sp[0]):  # x and y come in pairs
            vel_sp[0], vel_sp[1] = constrain_xy(
                (p0[0], p0[1]), (vel_sp[0] - p0[0], vel_sp[1] - p0[1]), g.MPC_XY_VEL_MAX
            )
        if math.isfinite(vel_sp[2]):
            vel_sp[2] = min(max(vel_sp[2], -g.MPC_Z_VEL_MAX_DN), g.MPC_Z_VEL_MAX_UP)
        # velocity derivative, low-passed (this port's stand-in for PX4's acceleration estimate)
        vel_dot = list(self._vel_dot)
        if self._vel_prev is not None and dt_s > 0.0:
            alpha = dt_s / (dt_s + 1.0 / (2 * math.pi * g.MPC_VELD_LP))
            for i in range(3):
                vel_dot[i] += alpha * ((vel[i] - self._vel_prev[i]) / dt_s - vel_dot[i])
        # _velocityControl: vertical integral constrained before use; PID -> acceleration setpoint
        vel_int = list(self.vel_int)
        vel_int[2] = max(-GRAVITY_M_S2, min(GRAVITY_M_S2, vel_int[2]))
        vel_err = [vel_sp[0] - vel[0], vel_sp[1] - vel[1], vel_sp[2] - vel[2]]
        kp, kd = self._vel_p, self._vel_d
        acc_sp = (
            _add_if_not_nan(aff[0], kp[0] * vel_err[0] + vel_int[0] - kd[0] * vel_dot[0]),
            _add_if_not_nan(aff[1], kp[1] * vel_err[1] + vel_int[1] - kd[1] * vel_dot[1]),
            _add_if_not_nan(aff[2], kp[2] * vel_err[2] + vel_int[2] - kd[2] * vel_dot[2]),
        )
        thr_unsat = self.thrust_vector(acc_sp)
        # anti-windup, vertical: on the unsaturated vertical thrust (before the saturation below); the
        # 1e-9 N is rounding (at the minimum, collective * cos(tilt) is the minimum for a vertical thrust)
        if (thr_unsat[2] >= self.thr_max_n - 1e-9 and vel_err[2] >= 0.0) or (
            thr_unsat[2] <= self.thr_min_n + 1e-9 and vel_err[2] <= 0.0
        ):
            vel_err[2] = 0.0
        thr = self.saturate(thr_unsat)
        # anti-windup, horizontal (tracking): unwind what the saturated thrust cannot produce
        k = GRAVITY_M_S2 / self.hover_thrust_n
        ax_p, ay_p = thr[0] * k, thr[1] * k
        if acc_sp[0] * acc_sp[0] + acc_sp[1] * acc_sp[1] > ax_p * ax_p + ay_p * ay_p and self._vel_p[0] > 0.0:
            arw = 2.0 / self._vel_p[0]
            vel_err[0] -= arw * (acc_sp[0] - ax_p)
            vel_err[1] -= arw * (acc_sp[1] - ay_p)
        for i in range(3):
            if math.isfinite(vel_err[i]):  # PX4: setZeroIfNanVector3f(vel_error)
                vel_int[i] += vel_err[i] * self._vel_i[i] * dt_s
        # attitude setpoint from the thrust direction and yaw (NaN yaw: hold the heading); attitude P
        thrust_n = math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])  # x * x: no OverflowError
        body_z = (
            (thr[0] / thrust_n, thr[1] / thrust_n, thr[2] / thrust_n) if thrust_n > 1e-6 else (0.0, 0.0, 1.0)
        )
        q = (qv[0], qv[1], qv[2], qv[3])
        yaw_sp = sp.yaw_rad if math.isfinite(sp.yaw_rad) else _yaw_of(q)
        q_sp = body_z_to_quat(body_z, yaw_sp)
        rate = attitude_rate_setpoint(q, q_sp, self._att_p, g.MC_YAW_WEIGHT)
        # checked before the limit: min/max would turn a NaN rate into a finite limit
        if not math.isfinite(sum((*rate, *q_sp, thrust_n, *acc_sp, *vel_int, *vel_dot))):
            return self._refuse("non-finite result (overflow) from a finite input")  # as PX4 update()
        (mx, my, mz), (rx, ry, rz) = self._rate_max, rate
        rate_sp = (max(-mx, min(mx, rx)), max(-my, min(my, ry)), max(-mz, min(mz, rz)))
        self.vel_int = vel_int
        self._vel_dot = vel_dot
        self._vel_prev = (vel[0], vel[1], vel[2])
        self._acc_sp_z = acc_sp[2]
        self._thrust_out_n = thrust_n
        return Px4Output(
            rate_sp_flu_rad_s=np.array(rate_sp),
            thrust_n=thrust_n,
            acc_sp_enu_m_s2=np.array(acc_sp),
            vel_sp_enu_m_s=np.array(vel_sp),
            quat_sp_enu_flu=np.array(q_sp),
            hover_thrust_norm=self.hover_thrust_n / self.max_thrust_n,
        )
