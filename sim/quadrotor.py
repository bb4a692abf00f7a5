"""The simulated quadrotor: one pybullet rigid body (DIRECT), rotors, drag, wind, and PX4's onboard loop.

Frames: pybullet's world is ENU, its base frame is the body FLU. The onboard PX4 part works in FRD,
converted here. Per physics step (240 Hz): read the state, run the rate loop and mixer, first-order
motor response with saturation, rotor thrusts and drag torques, Craig et al. drag from the relative
air velocity, apply all as one world-frame force and torque, step.

Synchronous and deterministic; the async backend (``sim.backend``) and the Gymnasium env drive it.
Where the simulator's C kernel is built (``sim.sim_kernel``) it runs the steps, bit for bit the Python
loop's (which stays the reference, and runs where it is not built); pybullet's calls are the same either
way, made from C.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from flowdrone_app.core.types import VehicleState
from sim.aero import DragModel
from sim.airframe import QuadrotorParams
from sim import sim_kernel
from sim.px4_onboard import (
    _I_FACTOR_SCALE,
    _NO_SATURATION,
    MOTOR_POSITIONS_FRD_UNIT,
    MOTOR_SPIN_CCW,
    OnboardCommand,
    Px4Onboard,
    RateGains,
)
from sim.wind import NoWind, StepGust, WindProfile

GRAVITY_M_S2 = 9.80665


def _import_pybullet_quietly():  # type: ignore[no-untyped-def]
    """Import pybullet without the 'pybullet build time' banner its C code writes to stderr."""
    import os
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet


p = _import_pybullet_quietly()


class QuadrotorSim:
    """One simulated vehicle in its own pybullet DIRECT client. Use as a context manager or ``close()``."""

    def __init__(
        self,
        params: QuadrotorParams,
        rate_gains: RateGains,
        *,
        physics_rate_hz: float = 240.0,
        drag: DragModel | None = None,
        wind: WindProfile | None = None,
        kernel: bool = True,
    ) -> None:
        """``kernel`` False: the Python step even where the C kernel is built (the reference)."""
        self.params = params
        self.dt_s = 1.0 / physics_rate_hz
        self.drag = drag
        self.wind: WindProfile = wind if wind is not None else NoWind()
        self.onboard = Px4Onboard(rate_gains)
        self._motor_alpha = 1.0 - math.exp(-self.dt_s / params.motor_time_constant_s)
        # rotor positions in FLU (m) and the yaw-torque sign about FLU z (up)
        self._rotor_pos_flu = MOTOR_POSITIONS_FRD_UNIT * params.arm_length_m * np.array([1.0, -1.0, -1.0])
        self._rotor_yaw_sign_flu = -MOTOR_SPIN_CCW  # CCW prop: reaction torque clockwise (-z up)
        self._client = p.connect(p.DIRECT)
        cid = self._client
        p.setGravity(0, 0, -GRAVITY_M_S2, physicsClientId=cid)
        p.setTimeStep(self.dt_s, physicsClientId=cid)
        p.setPhysicsEngineParameter(numSubSteps=0, physicsClientId=cid)
        ground = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        p.createMultiBody(0.0, ground, physicsClientId=cid)
        box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.2, 0.2, 0.06], physicsClientId=cid)
        self._body = p.createMultiBody(params.mass_kg, box, basePosition=[0, 0, 1], physicsClientId=cid)
        # No hidden damping (pybullet's default 0.04 would slow free fall), true inertia.
        p.changeDynamics(
            self._body,
            -1,
            linearDamping=0.0,
            angularDamping=0.0,
            localInertiaDiagonal=list(params.inertia_kg_m2),
            physicsClientId=cid,
        )
        self.t_s = 0.0
        self.omega_rad_s = np.zeros(4)
        self.command = OnboardCommand((0.0, 0.0, 0.0), 0.0)
        # set by :meth:`set_motor_outputs`: the motors driven directly (an external autopilot's mixer,
        # PX4 SITL through sim.px4_sitl.bridge), the onboard rate loop and mixer bypassed
        self.motor_outputs: tuple[float, float, float, float] | None = None
        self._closed = False
        self.collisions = True
        self.pool_key: tuple[object, ...] | None = None  # set by sim.build.lease_quadrotor
        self._kernel_module = sim_kernel.module() if kernel else None
        self._kernel: object | None = None
        self._kernel_key: tuple[object, ...] = ()
        self._kernel_wind: object = None
        self._kernel_wind_at: Callable[[float], tuple[float, float, float]] | None = None
        self.reset()

    @property
    def kernel(self) -> str:
        """Which step runs: "c" (the compiled kernel) or "python"."""
        return "c" if self._kernel_module is not None else "python"

    # --- lifecycle ---------------------------------------------------------------------------
    def disable_collisions(self) -> None:
        """Take the body out of pybullet's collision detection (a vehicle with a kinematic ground of its
        own, such as ``sim.mavlink_vehicle``'s, must not be kicked up by pybullet's plane)."""
        p.setCollisionFilterGroupMask(self._body, -1, 0, 0, physicsClientId=self._client)
        self.collisions = False

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        if not self._closed:
            p.disconnect(physicsClientId=self._client)
            self._closed = True

    def __enter__(self) -> QuadrotorSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def reset(
        self,
        pos_enu_m: np.ndarray | None = None,
        quat_enu_flu: np.ndarray | None = None,
        vel_enu_m_s: np.ndarray | None = None,
        rate_flu_rad_s: np.ndarray | None = None,
        t_s: float = 0.0,
        rotors_at_hover: bool = True,
    ) -> None:
        """Place the vehicle; with ``rotors_at_hover`` the rotors spin at the hover speed (in flight)."""
        pos = np.array([0.0, 0.0, 1.0]) if pos_enu_m is None else np.asarray(pos_enu_m, float)
        q = np.array([1.0, 0.0, 0.0, 0.0]) if quat_enu_flu is None else np.asarray(quat_enu_flu, float)
        vel = np.zeros(3) if vel_enu_m_s is None else np.asarray(vel_enu_m_s, float)
        rate_flu = np.zeros(3) if rate_flu_rad_s is None else np.asarray(rate_flu_rad_s, float)
        cid = self._client
        p.resetBasePositionAndOrientation(
            self._body, pos.tolist(), [q[1], q[2], q[3], q[0]], physicsClientId=cid
        )
        rate_world = _rotmat_xyzw(q[1], q[2], q[3], q[0]) @ rate_flu
        p.resetBaseVelocity(self._body, vel.tolist(), rate_world.tolist(), physicsClientId=cid)
        self.t_s = t_s
        self.onboard.reset()
        hover_norm = self.hover_thrust_norm
        self.omega_rad_s = np.full(
            4, self.params.max_omega_rad_s * math.sqrt(hover_norm) if rotors_at_hover else 0.0
        )
        self.command = OnboardCommand((0.0, 0.0, 0.0), hover_norm if rotors_at_hover else 0.0)
        self.motor_outputs = None  # the onboard loop flies again until set_motor_outputs

    # --- physics -----------------------------------------------------------------------------
    @property
    def hover_thrust_norm(self) -> float:
        return self.params.mass_kg * GRAVITY_M_S2 / (4 * self.params.rotor_max_thrust_n)

    def set_command(self, cmd: OnboardCommand) -> None:
        """Latch the offboard setpoint (held until the next one, as PX4 does)."""
        if not cmd.is_finite():
            raise ValueError(f"non-finite onboard command {cmd!r}")
        self.command = cmd

    def set_motor_outputs(self, outputs: tuple[float, float, float, float]) -> None:
        """Drive the four motors directly, each 0 .. 1 (PX4's quad-X order and range, as its mixer and
        ``pwm_out_sim`` give them: thrust proportional to the output, THR_MDL_FAC 0), held until the
        next call; the onboard rate loop and mixer no longer run. Out-of-range values are clipped."""
        if len(outputs) != 4 or not all(math.isfinite(u) for u in outputs):
            raise ValueError(f"motor outputs {outputs!r}: expected four finite numbers")
        u1, u2, u3, u4 = (min(max(float(u), 0.0), 1.0) for u in outputs)
        self.motor_outputs = (u1, u2, u3, u4)

    def step(self, n_steps: int = 1) -> None:
        """Advance ``n_steps`` physics steps under the latched command (or motor outputs)."""
        if self._kernel_module is not None and self.motor_outputs is None:
            self._step_kernel(n_steps)
        else:
            self._step_python(n_steps)

    def _onboard_kernel(self) -> object:
        """The C kernel's onboard object for the current gains, drag and wind (the Gymnasium env changes
        the drag between episodes, a leased world gets a new flight's wind: a new one is made then)."""
        rc = self.onboard.rate_controller
        key = (rc.gains, rc.dterm_cutoff_hz, self.drag)
        if self._kernel is None or key != self._kernel_key or self.wind is not self._kernel_wind:
            pr, g = self.params, rc.gains
            pos = self._rotor_pos_flu.tolist()
            drag = None if self.drag is None else (self.drag.bluff_coeff_kg_m, self.drag.induced_coeff_kg_rad)
            self._kernel = self._kernel_module.Onboard(  # type: ignore[union-attr]
                g.p,
                g.i,
                g.d,
                g.int_lim,
                rc.dterm_cutoff_hz,
                _I_FACTOR_SCALE,
                pr.thrust_coeff_n_s2,
                pr.torque_coeff_nm_s2,
                pr.max_omega_rad_s,
                pr.min_omega_rad_s,
                self._motor_alpha,
                [r[0] for r in pos],
                [r[1] for r in pos],
                self._rotor_yaw_sign_flu.tolist(),
                drag,
            )
            # a StepGust is evaluated in the kernel too (the same arithmetic); other winds come per step
            gust = self.wind if isinstance(self.wind, StepGust) else None
            self._kernel.set_gust(None if gust is None else gust.kernel_spec())  # type: ignore[attr-defined]
            self._kernel_wind_at = self.wind.velocity_xyz if gust is None and self.drag is not None else None
            self._kernel_key = key
            self._kernel_wind = self.wind  # held: compared by identity, never by value
        return self._kernel

    def _step_kernel(self, n_steps: int) -> None:
        """:meth:`_step_python`'s loop in C (its arithmetic, and its pybullet calls made from C): the
        onboard objects' state goes in before the steps and comes back after, so both paths leave the
        same state behind."""
        k = self._onboard_kernel()
        rc, onboard, cmd = self.onboard.rate_controller, self.onboard, self.command
        k.load(  # type: ignore[attr-defined]
            rc.integral,
            rc._rate_prev,
            rc._rate_dot,
            rc.saturation_positive,
            rc.saturation_negative,
            onboard.unallocated_torque,
            self.omega_rad_s.tolist(),
            cmd.rate_frd_rad_s,
            cmd.thrust_norm,
            self.dt_s,
        )
        # the loop itself runs in C too, calling pybullet as the Python loop does (same calls, same order)
        self.t_s = k.run(  # type: ignore[attr-defined]
            n_steps,
            self.t_s,
            self._body,
            self._client,
            p.getBasePositionAndOrientation,
            p.getBaseVelocity,
            p.applyExternalForce,
            p.applyExternalTorque,
            p.stepSimulation,
            p.WORLD_FRAME,
            self._kernel_wind_at,
        )
        integral, prev, rate_dot, sat_pos, sat_neg, unallocated, omega = k.save()  # type: ignore[attr-defined]
        rc.integral = list(integral)
        rc._rate_prev = prev
        rc._rate_dot = list(rate_dot)
        none = not (any(sat_pos) or any(sat_neg))
        rc.saturation_positive = _NO_SATURATION if none else sat_pos
        rc.saturation_negative = _NO_SATURATION if none else sat_neg
        onboard.unallocated_torque = unallocated
        self.omega_rad_s = np.array(omega)

    def _step_python(self, n_steps: int) -> None:
        """The reference step, on plain floats: this runs at 240 Hz and numpy's per-call cost on
        3-vectors would dominate (see docs/BENCHMARKS.md)."""
        cid = self._client
        body = self._body
        pr = self.params
        kf, km = pr.thrust_coeff_n_s2, pr.torque_coeff_nm_s2
        w_max, w_min = pr.max_omega_rad_s, pr.min_omega_rad_s
        alpha = self._motor_alpha
        (x1, y1, _), (x2, y2, _), (x3, y3, _), (x4, y4, _) = self._rotor_pos_flu.tolist()
        s1, s2, s3, s4 = self._rotor_yaw_sign_flu.tolist()
        omega = tuple(self.omega_rad_s.tolist())
        drag = self.drag
        for _ in range(n_steps):
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            vel, ang = p.getBaseVelocity(body, physicsClientId=cid)
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = p.getMatrixFromQuaternion(orn, physicsClientId=cid)
            # body rates FLU = R^T w_world, then FRD for the autopilot
            wx = r00 * ang[0] + r10 * ang[1] + r20 * ang[2]
            wy = r01 * ang[0] + r11 * ang[1] + r21 * ang[2]
            wz = r02 * ang[0] + r12 * ang[1] + r22 * ang[2]
            direct = self.motor_outputs
            if direct is None:
                u1, u2, u3, u4 = self.onboard.step(self.command, (wx, -wy, -wz), self.dt_s)
            else:
                u1, u2, u3, u4 = direct
            # motor: speed target from the command (THR_MDL_FAC = 1), idle and max speed, first order
            o1, o2, o3, o4 = omega
            o1 += alpha * (min(max(w_max * math.sqrt(u1), w_min), w_max) - o1)
            o2 += alpha * (min(max(w_max * math.sqrt(u2), w_min), w_max) - o2)
            o3 += alpha * (min(max(w_max * math.sqrt(u3), w_min), w_max) - o3)
            o4 += alpha * (min(max(w_max * math.sqrt(u4), w_min), w_max) - o4)
            omega = (o1, o2, o3, o4)
            t1, t2, t3, t4 = kf * o1 * o1, kf * o2 * o2, kf * o3 * o3, kf * o4 * o4
            tx = y1 * t1 + y2 * t2 + y3 * t3 + y4 * t4
            ty = -(x1 * t1 + x2 * t2 + x3 * t3 + x4 * t4)
            tz = (s1 * t1 + s2 * t2 + s3 * t3 + s4 * t4) * (km / kf)
            fx, fy, fz = 0.0, 0.0, t1 + t2 + t3 + t4
            if drag is not None:
                wx_, wy_, wz_ = self.wind.velocity_xyz(self.t_s)
                ax, ay, az = wx_ - vel[0], wy_ - vel[1], wz_ - vel[2]
                bx = r00 * ax + r10 * ay + r20 * az
                by = r01 * ax + r11 * ay + r21 * az
                bz = r02 * ax + r12 * ay + r22 * az
                dx, dy, dz = drag.force_body_n((bx, by, bz), o1 + o2 + o3 + o4)
                fx, fy, fz = fx + dx, fy + dy, fz + dz
            force_w = (
                r00 * fx + r01 * fy + r02 * fz,
                r10 * fx + r11 * fy + r12 * fz,
                r20 * fx + r21 * fy + r22 * fz,
            )
            torque_w = (
                r00 * tx + r01 * ty + r02 * tz,
                r10 * tx + r11 * ty + r12 * tz,
                r20 * tx + r21 * ty + r22 * tz,
            )
            p.applyExternalForce(body, -1, force_w, pos, p.WORLD_FRAME, physicsClientId=cid)
            p.applyExternalTorque(body, -1, torque_w, p.WORLD_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            self.t_s += self.dt_s
        self.omega_rad_s = np.array(omega)

    def state(self) -> VehicleState:
        """The true state (what a perfect estimator would report)."""
        cid = self._client
        pos, orn = p.getBasePositionAndOrientation(self._body, physicsClientId=cid)
        vel, ang = p.getBaseVelocity(self._body, physicsClientId=cid)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = p.getMatrixFromQuaternion(orn, physicsClientId=cid)
        return VehicleState(
            t_s=self.t_s,
            pos_enu_m=np.array(pos),
            vel_enu_m_s=np.array(vel),
            quat_enu_flu=np.array((orn[3], orn[0], orn[1], orn[2])),
            rate_flu_rad_s=np.array(
                (
                    r00 * ang[0] + r10 * ang[1] + r20 * ang[2],
                    r01 * ang[0] + r11 * ang[1] + r21 * ang[2],
                    r02 * ang[0] + r12 * ang[1] + r22 * ang[2],
                )
            ),
        )

    def wind_enu_m_s(self) -> np.ndarray:
        return self.wind.velocity_enu_m_s(self.t_s)

    def wind_xyz(self, t_s: float) -> tuple[float, float, float]:
        """The wind at ``t_s`` as three floats: from the C kernel where it evaluates the gust (the same
        arithmetic, the same bits: tests/test_sim_kernel.py), else from the wind itself."""
        if self._kernel_module is not None and isinstance(self.wind, StepGust):
            return self._onboard_kernel().wind(t_s)  # type: ignore[attr-defined,no-any-return]
        return self.wind.velocity_xyz(t_s)


def _rotmat_xyzw(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
