"""The settle test before offboard starts: at the hover point and still, for a while, through an
estimator's noise. Pure: values in, a verdict out."""

from __future__ import annotations

import math

import numpy as np


class SettleTest:
    """At the hover point and still, for a while: the settle test before offboard starts.

    Pure. The position error and the velocity are low-passed (first order, ``filter_s``) before they
    are compared with ``tolerance_m`` and ``speed_m_s``: an estimator's noise (EKF2's velocity in a
    PX4 SITL hover: |v| p50 0.08 m/s, max 0.23 m/s, only 69 % of samples below 0.1 m/s) averages out,
    while a vehicle still moving does not. ``update`` returns True once both held for ``hold_s``.
    """

    def __init__(self, tolerance_m: float, speed_m_s: float, hold_s: float, filter_s: float) -> None:
        for name, value in (
            ("tolerance_m", tolerance_m),
            ("speed_m_s", speed_m_s),
            ("hold_s", hold_s),
            ("filter_s", filter_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SettleTest {name} must be finite and > 0, got {value}")
        self.tolerance_m, self.speed_m_s, self.hold_s, self.filter_s = (
            tolerance_m,
            speed_m_s,
            hold_s,
            filter_s,
        )
        self._t: float | None = None
        self._err = np.zeros(3)
        self._vel = np.zeros(3)
        self._since: float | None = None

    def update(self, t_s: float, pos_err_m: np.ndarray, vel_m_s: np.ndarray, in_air: bool = True) -> bool:
        err, vel = np.asarray(pos_err_m, dtype=float), np.asarray(vel_m_s, dtype=float)
        if not (np.isfinite(err).all() and np.isfinite(vel).all()) or not in_air:
            self._t, self._since = None, None  # start over: no filter history through a gap
            return False
        if self._t is None:
            self._err, self._vel = err.copy(), vel.copy()
        else:
            a = 1.0 - math.exp(-max(t_s - self._t, 0.0) / self.filter_s)
            self._err += a * (err - self._err)
            self._vel += a * (vel - self._vel)
        self._t = t_s
        if (
            float(np.linalg.norm(self._err)) >= self.tolerance_m
            or float(np.linalg.norm(self._vel)) >= self.speed_m_s
        ):
            self._since = None
            return False
        if self._since is None:
            self._since = t_s
        return t_s - self._since >= self.hold_s

    def describe(self) -> str:
        if self._t is None:
            return "not in the air"
        return (
            f"filtered error {float(np.linalg.norm(self._err)):.2f} m (tolerance {self.tolerance_m:g}), "
            f"speed {float(np.linalg.norm(self._vel)):.2f} m/s (limit {self.speed_m_s:g})"
        )
