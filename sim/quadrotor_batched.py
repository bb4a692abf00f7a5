"""The batched twin of ``sim.quadrotor.QuadrotorSim``: N vehicles stepped at once in numpy, for training.

Whoever changes ``quadrotor.py`` changes this file with it (``tests/test_batched.py`` holds them equal):
the onboard loop (``sim.px4_onboard_batched.BatchedPx4Onboard``, PX4's rate PID and quad-X mixer),
first-order motors, rotor thrust and drag torque, Craig et al. drag on the relative air velocity, and the
rigid body integrated the way Bullet integrates a free multibody base.

Frames and units as everywhere in FlowDrone: world ENU, body FLU, quaternions scalar first ``(w, x, y, z)``
rotating body vectors into the world; the onboard loop takes body rates in FRD (x, -y, -z of FLU) and a
normalized thrust 0..1. Arrays are ``(N, 3)`` / ``(N, 4)`` / ``(N,)`` at the interface; inside, state is
kept component-first (``(3, N)``, ``core.batch``).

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

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.batch import Mask, as_mask, column, component_rows
from flowdrone_app.core.px4_control import GRAVITY_M_S2
from sim.aero import DragModel
from sim.px4_onboard import MOTOR_POSITIONS_FRD_UNIT, MOTOR_SPIN_CCW, RateGains
from sim.px4_onboard_batched import BatchedPx4Onboard
from sim.airframe import QuadrotorParams, drag_model, quadrotor_params

WindFn = Callable[[np.ndarray], np.ndarray]  # times t_s (N,) -> wind ENU (N, 3), m/s


class BatchedQuadSim:
    """N simulated vehicles: ``QuadrotorSim`` + ``Px4Onboard``, vectorized in numpy (float64).

    Per vehicle, three parameters can be randomized: ``mass_scale`` (true mass = nominal * scale; the
    inertia stays nominal), ``thrust_scale`` (the rotors' thrust coefficient, as ``sim.thrust_scale``)
    and ``drag_scale`` (multiplies both drag terms). Set them with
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
        self.onboard = BatchedPx4Onboard(n, rate_gains, self.dt_s, dterm_cutoff_hz)
        self._inertia = column(params.inertia_kg_m2)
        # rotor speeds^2 -> (torque FLU x, y, z in N m, collective thrust in N): rotor thrust k_f w^2 at
        # the rotor positions (FLU), reaction torque k_m w^2 (a CCW prop turns the body clockwise, -z)
        rotor_pos_flu = MOTOR_POSITIONS_FRD_UNIT * params.arm_length_m * np.array([1.0, -1.0, -1.0])
        kf, km = params.thrust_coeff_n_s2, params.torque_coeff_nm_s2
        self._allocation = np.stack(
            (kf * rotor_pos_flu[:, 1], -kf * rotor_pos_flu[:, 0], -km * MOTOR_SPIN_CCW, np.full(4, kf))
        )
        self.mass_scale = np.ones(n)
        self.thrust_scale = np.ones(n)
        self.drag_scale = np.ones(n)
        self._pos = np.zeros((3, n))
        self._vel = np.zeros((3, n))
        self._quat = np.zeros((4, n))
        self._rate = np.zeros((3, n))  # body FLU, rad/s
        self._omega = np.zeros((4, n))  # rotor speeds, rad/s
        self.t_s = np.zeros(n)
        # the latched offboard command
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
        """Each vehicle's normalized hover thrust (its own mass over its four rotors' full thrust)."""
        return self.mass_kg * GRAVITY_M_S2 / (4 * self.params.rotor_max_thrust_n * self.thrust_scale)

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
        thrust_scale: np.ndarray | float | None = None,
    ) -> None:
        """Per-vehicle parameter randomization of the masked vehicles (call before :meth:`reset`)."""
        m = as_mask(mask, self.n)
        if mass_scale is not None:
            self.mass_scale[m] = mass_scale
        if drag_scale is not None:
            self.drag_scale[m] = drag_scale
        if thrust_scale is not None:
            self.thrust_scale[m] = thrust_scale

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
        self._pos[:, m] = component_rows([0.0, 0.0, 1.0] if pos_enu_m is None else pos_enu_m, 3)
        self._quat[:, m] = component_rows([1.0, 0.0, 0.0, 0.0] if quat_enu_flu is None else quat_enu_flu, 4)
        self._vel[:, m] = component_rows([0.0, 0.0, 0.0] if vel_enu_m_s is None else vel_enu_m_s, 3)
        self._rate[:, m] = component_rows([0.0, 0.0, 0.0] if rate_flu_rad_s is None else rate_flu_rad_s, 3)
        self.t_s[m] = t_s
        self.onboard.reset(m)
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
        self._cmd_rate_frd[:] = component_rows(rate, 3)
        self._cmd_thrust_norm[:] = thrust

    # --- physics -------------------------------------------------------------------------------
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
        frd = column((1.0, -1.0, -1.0))
        weak_rotors = bool((self.thrust_scale != 1.0).any())
        pos, vel, quat, rate, omega, t_s = self._pos, self._vel, self._quat, self._rate, self._omega, self.t_s
        rot = np.empty((3, 3, self.n))  # body FLU -> world ENU
        force_b = np.empty((3, self.n))  # body FLU, N
        for _ in range(n_steps):
            _rotmat(quat, out=rot)
            # onboard: rate loop (FRD) and mixer, then motors (first order, idle and max speed)
            u = self.onboard.step(self._cmd_rate_frd, rate * frd, thrust_cmd)
            omega += self._motor_alpha * (np.minimum(np.maximum(w_max * np.sqrt(u), w_min), w_max) - omega)
            wrench = np.einsum("ij,jn->in", self._allocation, omega * omega)  # torque FLU, N m; thrust, N
            if weak_rotors:  # the thrust coefficient's rows (roll, pitch torque and thrust); yaw is k_m's
                wrench[[0, 1, 3]] *= self.thrust_scale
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


def build_batched_quadrotor(cfg: FlowdroneConfig, n: int) -> BatchedQuadSim:
    """``sim.build.build_quadrotor``'s vehicle, N times."""
    return BatchedQuadSim(
        n,
        quadrotor_params(cfg.vehicle),
        RateGains.from_params(cfg.sim.rate_loop.model_dump()),
        physics_rate_hz=cfg.sim.physics_rate_hz,
        drag=drag_model(cfg.vehicle) if cfg.sim.drag else None,
    )
