"""The batched twins of ``core.disturbance_observer.DisturbanceObserver`` and
``core.wind_prior.WindModelPrior``: N vehicles at once, for training a residual over the prior
(``sim.batched_env``).

Whoever changes ``disturbance_observer.py`` or ``wind_prior.py`` changes this file with it: the same
operations in the same order, per vehicle (``tests/test_wind_prior.py`` holds them to 1e-9). Arrays are
``(N, 3)`` / ``(N, 4)`` / ``(N,)`` at the interface, component-first inside (``core.batch``).
"""

from __future__ import annotations

import numpy as np

from flowdrone_app.core.aero import DragModel
from flowdrone_app.core.batch import Mask, as_mask, component_rows
from flowdrone_app.core.disturbance_observer import GRAVITY_M_S2, ObserverGains


def _rotations(quat: np.ndarray) -> np.ndarray:
    """(N, 3, 3) body FLU -> world ENU of quaternions (N, 4), as ``core.kinematics`` writes them."""
    w, x, y, z = component_rows(quat, 4)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), axis=-1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), axis=-1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=1,
    )


class BatchedDisturbanceObserver:
    def __init__(
        self,
        n: int,
        mass_kg: float,
        dt_s: float,
        motor_time_constant_s: float,
        gains: ObserverGains | None = None,
    ) -> None:
        self.n = n
        self.mass_kg = mass_kg
        self.dt_s = dt_s
        self.gains = gains or ObserverGains()
        self._motor_alpha, self._lpf_alpha = self.gains.step_coefficients(dt_s, motor_time_constant_s)
        self._v_prev = np.zeros((3, n))
        self._z_prev = np.zeros((3, n))
        self._act = np.zeros(n)
        self._has_prev = np.zeros(n, dtype=bool)
        self._has_act = np.zeros(n, dtype=bool)
        self.estimate_rows = np.zeros((3, n))
        self.reset()

    @property
    def estimate(self) -> np.ndarray:
        """d (N, 3), m/s^2 ENU, a view."""
        return self.estimate_rows.T

    def reset(self, mask: Mask = None) -> None:
        m = as_mask(mask, self.n)
        self._v_prev[:, m] = 0.0
        self._z_prev[:, m] = np.array([[0.0], [0.0], [1.0]])
        self._act[m] = 0.0
        self._has_prev[m] = False
        self._has_act[m] = False
        self.estimate_rows[:, m] = 0.0

    def update(
        self,
        quat: np.ndarray,
        vel: np.ndarray,
        thrust_n: np.ndarray,
        modelled_m_s2: np.ndarray | None = None,
        kappa: np.ndarray | float = 1.0,
    ) -> np.ndarray:
        """``DisturbanceObserver.update`` for every vehicle (finite inputs only, as training gives)."""
        w, x, y, zq = component_rows(quat, 4)
        z = np.stack((2 * (x * zq + w * y), 2 * (y * zq - w * x), 1 - 2 * (x * x + y * y)))
        v = component_rows(vel, 3)
        thrust = np.asarray(thrust_n, dtype=float)
        act0 = np.where(self._has_act, self._act, thrust)
        act1 = act0 + self._motor_alpha * (thrust - act0)
        self._act = act1
        self._has_act[:] = True
        z0, prev, has_prev = self._z_prev.copy(), self._v_prev.copy(), self._has_prev.copy()
        self._v_prev[:] = v
        self._z_prev[:] = z
        self._has_prev[:] = True
        t_per_m = 0.5 * (act0 + act1) / self.mass_kg
        zx, zy, zz = 0.5 * (z0[0] + z[0]), 0.5 * (z0[1] + z[1]), 0.5 * (z0[2] + z[2])
        a = (v - prev) / self.dt_s
        mod = np.zeros((3, self.n)) if modelled_m_s2 is None else component_rows(modelled_m_s2, 3)
        k = np.asarray(kappa, dtype=float) * t_per_m
        raw = np.stack(
            (a[0] - k * zx - mod[0], a[1] - k * zy - mod[1], a[2] - t_per_m * zz + GRAVITY_M_S2 - mod[2])
        )
        est = self.estimate_rows
        d = est + self._lpf_alpha * (raw - est)
        norm = np.sqrt((d * d).sum(axis=0))
        limit = self.gains.max_accel_m_s2
        d = np.where(norm <= limit, d, d * (limit / np.where(norm > 0.0, norm, 1.0)))
        self.estimate_rows = np.where(has_prev, d, est)
        return self.estimate


class BatchedWindModelPrior:
    """``WindModelPrior`` for N vehicles: ``step(...) -> acc_ff (N, 3)``."""

    def __init__(
        self,
        drag: DragModel,
        mass_kg: float,
        rotor_speed_sum_rad_s: float,
        observer: BatchedDisturbanceObserver,
    ) -> None:
        self.drag = drag
        self.mass_kg = mass_kg
        self.rotor_speed_sum_rad_s = rotor_speed_sum_rad_s
        self.observer = observer
        self._last_ff = np.zeros((observer.n, 3))

    def reset(self, mask: Mask = None) -> None:
        m = as_mask(mask, self.observer.n)
        self.observer.reset(m)
        self._last_ff[m] = 0.0

    def drag_feedforward(self, quat: np.ndarray, vel: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """``wind_prior.drag_feedforward`` per vehicle: (N, 3) m/s^2 ENU."""
        r = _rotations(quat)
        air_body = np.einsum("nji,nj->ni", r, np.asarray(wind) - np.asarray(vel))
        speed = np.sqrt((air_body * air_body).sum(axis=1))
        k_b = self.drag.bluff_coeff_kg_m * speed
        k_h = k_b + self.drag.induced_coeff_kg_rad * self.rotor_speed_sum_rad_s
        force = np.stack((k_h * air_body[:, 0], k_h * air_body[:, 1], k_b * air_body[:, 2]), axis=-1)
        return -np.einsum("nij,nj->ni", r, force) / self.mass_kg

    def step(
        self,
        quat: np.ndarray,
        vel: np.ndarray,
        wind: np.ndarray,
        thrust_sent_n: np.ndarray,
        kappa: np.ndarray,
    ) -> np.ndarray:
        self.observer.update(quat, vel, thrust_sent_n, -self._last_ff, kappa)
        ff = self.drag_feedforward(quat, vel, wind)
        self._last_ff = ff
        return ff - self.observer.estimate
