"""The settle test before offboard starts: at the hover point and still, for a while, through an
estimator's noise. Pure: values in, a verdict out."""

from __future__ import annotations

import math

import numpy as np

FAST_FILTER_S = 0.25  # the second, quick low-pass (at most filter_s): what the vehicle does now
FAST_FACTOR = 2.0  # ... may be this many times the limits, no more


class SettleTest:
    """At the hover point and still, for a while: the settle test before offboard starts.

    Pure. The position error and the velocity are low-passed (first order, ``filter_s``) before they
    are compared with ``tolerance_m`` and ``speed_m_s``: an estimator's noise (EKF2's velocity in a
    PX4 SITL hover: |v| p50 0.08 m/s, max 0.23 m/s, only 69 % of samples below 0.1 m/s) averages out,
    while a vehicle still moving does not. A quicker low-pass of the same (``FAST_FILTER_S``, which
    averages the noise of a few samples only) must stay within ``FAST_FACTOR`` times the limits as well:
    a low-pass of seconds lags a vehicle that drops (measured through PX4 SITL with a 20 % heavier
    vehicle: its Hold sank at 1.2 m/s while the slow filter still read 0.3 m/s, and offboard started
    0.5 m low, falling). ``update`` returns True once all held for ``hold_s``.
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
        self._fast_err = np.zeros(3)
        self._fast_vel = np.zeros(3)
        self._fast_s = min(FAST_FILTER_S, filter_s)

    def update(self, t_s: float, pos_err_m: np.ndarray, vel_m_s: np.ndarray, in_air: bool = True) -> bool:
        err, vel = np.asarray(pos_err_m, dtype=float), np.asarray(vel_m_s, dtype=float)
        if not (np.isfinite(err).all() and np.isfinite(vel).all()) or not in_air:
            self._t, self._since = None, None  # start over: no filter history through a gap
            return False
        if self._t is None:
            self._err, self._vel = err.copy(), vel.copy()
            self._fast_err, self._fast_vel = err.copy(), vel.copy()
        else:
            dt = max(t_s - self._t, 0.0)
            a = 1.0 - math.exp(-dt / self.filter_s)
            self._err += a * (err - self._err)
            self._vel += a * (vel - self._vel)
            b = 1.0 - math.exp(-dt / self._fast_s)
            self._fast_err += b * (err - self._fast_err)
            self._fast_vel += b * (vel - self._fast_vel)
        self._t = t_s
        if (
            float(np.linalg.norm(self._err)) >= self.tolerance_m
            or float(np.linalg.norm(self._vel)) >= self.speed_m_s
            or float(np.linalg.norm(self._fast_err)) >= FAST_FACTOR * self.tolerance_m
            or float(np.linalg.norm(self._fast_vel)) >= FAST_FACTOR * self.speed_m_s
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
            f"speed {float(np.linalg.norm(self._vel)):.2f} m/s (limit {self.speed_m_s:g}); now "
            f"{float(np.linalg.norm(self._fast_err)):.2f} m, {float(np.linalg.norm(self._fast_vel)):.2f} m/s "
            f"(limits x{FAST_FACTOR:g})"
        )
