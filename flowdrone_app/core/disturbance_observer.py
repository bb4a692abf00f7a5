"""The external force on the vehicle, estimated from its measured acceleration and its commanded thrust.

INDI-style (Smeur, de Croon and Chu, "Cascaded incremental nonlinear dynamic inversion for MAV
disturbance rejection", Control Engineering Practice 2018): Newton's law with the nominal mass,

    m a = T z_b + m g + F_ext   ->   d = F_ext / m = a - (T z_b / m + g)

where ``a`` is the measured acceleration (here the velocity estimate differenced over one control tick,
what every autopilot's telemetry gives: MAVSDK's velocity and attitude on a real vehicle), ``T`` the
collective thrust the controller commanded (passed through a first-order model of the motors' lag),
``z_b`` the body's up axis in the world (averaged over the tick) and ``g = (0, 0, -g0)``. The raw ``d``
is as noisy as a differentiated velocity, so it is low-passed (``cutoff_hz``), and bounded
(``max_accel_m_s2``: an estimate larger than any wind the vehicle can hover in is a fault, not a wind).

What the vehicle's own model gets wrong (a heavier or lighter vehicle, weaker propellers or a sagging
battery, a thrust calibration off) scales the thrust's effect: ``a = kappa T z_b / m + g + F_ext / m_true``
with ``kappa`` the thrust effectiveness (1 when the model is right). The observer does not estimate it:
PX4's hover-thrust estimator does (``core.hover_thrust_estimator``, MPC_USE_HTE), and the hover thrust it
sets implies ``kappa = MPC_THR_HOVER / hover thrust`` (``Px4Controller.kappa``), which each update takes.
Horizontally ``d = a - kappa T z_b / m``: the external force per true kilogram, what PX4's tilt must
cancel. Vertically the observer keeps the nominal model, ``d_z = a_z - T z_bz / m + g``: the weight's error
is then part of ``d_z`` (cancelled within a tick or two by the feedforward, where PX4's own estimate
needs about 2.5 s to become valid), and when PX4's hover thrust then changes, PX4's updateHoverThrust
keeps the thrust of the same setpoint, feedforward included, while ``d_z`` does not move: nothing jumps.
Told the new kappa vertically, ``d_z`` would fall to zero right after PX4's integrator had already taken
the change: the weight's error removed twice (a 30 % heavier vehicle dropped 0.43 m when PX4's estimate
became valid). :meth:`feedforward` gives the acceleration setpoint that cancels ``d``: ``-d``.

Pure: values in, values out; one instance per flight (it keeps the last tick's values).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.types import VehicleState

GRAVITY_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class ObserverGains:
    """The observer's tuning (docs/RESULTS.md: how it was chosen)."""

    cutoff_hz: float = 8.0  # low-pass on the raw estimate: higher reacts faster and passes more noise
    max_accel_m_s2: float = 8.0  # |d| is bounded to this (a 25 m/s wind on an X500 is ~6 m/s^2)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cutoff_hz) and 0.1 <= self.cutoff_hz <= 20.0):
            raise ValueError(f"cutoff_hz = {self.cutoff_hz}: must be in [0.1, 20] Hz")
        if not (math.isfinite(self.max_accel_m_s2) and 0.0 < self.max_accel_m_s2 <= 30.0):
            raise ValueError(f"max_accel_m_s2 = {self.max_accel_m_s2}: must be in (0, 30] m/s^2")

    def step_coefficients(self, dt_s: float, motor_time_constant_s: float) -> tuple[float, float]:
        """The first-order steps per tick of ``dt_s``: (the motors' lag, the estimate's low-pass), for
        the observer and its batched twin alike."""
        return (
            1.0 - math.exp(-dt_s / motor_time_constant_s),
            1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt_s),
        )


class DisturbanceObserver:
    """``update(state, thrust_n)`` once per tick -> the external acceleration ``d`` (m/s^2, ENU).

    ``thrust_n`` is the collective thrust commanded on the previous tick (what flew the vehicle from the
    last state to this one). ``modelled_m_s2``: the external acceleration a model already predicted for
    that tick (a wind sensor's drag, fed forward): the observer then estimates only what the model missed.
    ``kappa``: the thrust effectiveness PX4's hover thrust implies (``Px4Controller.kappa``).
    Returns zeros until two states were seen; a non-finite input restarts it.
    """

    def __init__(
        self, mass_kg: float, dt_s: float, motor_time_constant_s: float, gains: ObserverGains | None = None
    ) -> None:
        if not (mass_kg > 0.0 and dt_s > 0.0 and motor_time_constant_s > 0.0):
            raise ValueError("mass_kg, dt_s and motor_time_constant_s must be positive")
        self.mass_kg = mass_kg
        self.dt_s = dt_s
        self.gains = gains or ObserverGains()
        self._motor_alpha, self._lpf_alpha = self.gains.step_coefficients(dt_s, motor_time_constant_s)
        self.reset()

    def reset(self) -> None:
        self._v_prev: tuple[float, float, float] | None = None
        self._z_prev: tuple[float, float, float] = (0.0, 0.0, 1.0)
        self._thrust_act_n: float | None = None  # the motors' thrust, lagging the commands
        self.estimate = np.zeros(3)  # d, m/s^2 ENU
        self.raw = np.zeros(3)  # the unfiltered d of the last tick

    def feedforward(self) -> np.ndarray:
        """The acceleration to add to PX4's setpoint: ``-d``."""
        return -self.estimate

    def update(
        self,
        state: VehicleState,
        thrust_n: float,
        modelled_m_s2: tuple[float, float, float] | None = None,
        kappa: float = 1.0,
    ) -> np.ndarray:
        v = state.vel_enu_m_s.tolist()
        rows = state.kinematics.rot_rows
        z = (rows[0][2], rows[1][2], rows[2][2])  # body up axis in the world
        if not (math.isfinite(v[0] + v[1] + v[2] + z[0] + z[1] + z[2]) and math.isfinite(thrust_n + kappa)):
            self.reset()
            return self.estimate
        prev = self._v_prev
        act0 = self._thrust_act_n if self._thrust_act_n is not None else thrust_n
        act1 = act0 + self._motor_alpha * (thrust_n - act0)
        self._thrust_act_n = act1
        z0 = self._z_prev
        self._v_prev, self._z_prev = (v[0], v[1], v[2]), z
        if prev is None:
            return self.estimate
        t_per_m = 0.5 * (act0 + act1) / self.mass_kg  # the tick's mean thrust, per nominal kg
        zx, zy, zz = 0.5 * (z0[0] + z[0]), 0.5 * (z0[1] + z[1]), 0.5 * (z0[2] + z[2])
        ax, ay, az = (v[0] - prev[0]) / self.dt_s, (v[1] - prev[1]) / self.dt_s, (v[2] - prev[2]) / self.dt_s
        mx, my, mz = modelled_m_s2 if modelled_m_s2 is not None else (0.0, 0.0, 0.0)
        k = kappa * t_per_m  # horizontally per true kilogram; vertically the nominal model (see above)
        raw = (ax - k * zx - mx, ay - k * zy - my, az - t_per_m * zz + GRAVITY_M_S2 - mz)
        self.raw = np.array(raw)
        d = self.estimate + self._lpf_alpha * (self.raw - self.estimate)
        norm = math.sqrt(float(d @ d))
        limit = self.gains.max_accel_m_s2
        self.estimate = d if norm <= limit else d * (limit / norm)
        return self.estimate
