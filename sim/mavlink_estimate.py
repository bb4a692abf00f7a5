"""What the simulated vehicle's telemetry adds to the truth, as PX4's EKF2 does: the estimate a MAVLink
client sees, not where the vehicle is.

Measured in PX4 v1.15.2 SITL (SIH quad-X, headless; five flights' ULogs, EKF2's ``vehicle_local_position``
against SIH's ``vehicle_local_position_groundtruth``; docs/PX4_SITL.md):

* **The local origin is not where the vehicle stands.** At arming, estimate minus truth was 0.31 .. 0.73 m
  north, -0.67 .. +0.52 m east and 1.41 .. 1.70 m down (NED; the issue's own boots: -0.25 .. +1.69 m
  down), different at every boot: EKF2's origin is where it started, its height follows GPS.
* **The estimate wanders around the truth**: in offboard hover, position error standard deviation
  0.15 / 0.08 m north / east and 0.51 m vertical (its height drifts), correlation times 2-4 s and 4-6 s;
  velocity error 0.26 / 0.15 m/s horizontal and 0.12 m/s vertical, correlation ~2-3 s.

``px4-sitl`` (the default) draws the origin offset per boot from those ranges (or takes it as given) and
adds smooth random errors with those deviations and correlation times to the position and velocity the
telemetry reports and the flight modes fly; ``ideal`` reports the truth. Each error is a second-order
Gauss-Markov process (an Ornstein-Uhlenbeck process, correlation time tau, through a first-order
low-pass of tau / SMOOTHING): EKF2's errors are smooth (it integrates the IMU), where a plain OU process
would jitter by centimetres every physics step. Position and velocity errors are drawn independently
(EKF2's are not: a simplification). Pure and seeded: the same seed and times give the same estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.types import VehicleState

ESTIMATORS = ("px4-sitl", "ideal")
SMOOTHING = 4.0  # the low-pass's time constant is the correlation time / this
# estimate - truth at arming in PX4 SITL, ENU: east, north, up ranges (up: -(NED down))
ORIGIN_OFFSET_RANGE_ENU_M = ((-0.7, 0.55), (0.3, 0.75), (-1.7, 0.25))
MAX_ORIGIN_OFFSET_M = 100.0


@dataclass(frozen=True)
class EstimateErrors:
    """The errors' sizes (ENU: horizontal, vertical) and correlation times (s)."""

    pos_sigma_m: tuple[float, float] = (0.12, 0.5)
    pos_tau_s: tuple[float, float] = (3.0, 5.0)
    vel_sigma_m_s: tuple[float, float] = (0.21, 0.12)
    vel_tau_s: tuple[float, float] = (2.5, 2.2)


PX4_SITL_ERRORS = EstimateErrors()


def check_origin_offset(offset: tuple[float, float, float]) -> tuple[float, float, float]:
    if len(offset) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_ORIGIN_OFFSET_M for v in offset):
        raise ValueError(
            f"origin offset {offset}: three finite numbers (east, north, up, m), each within "
            f"+-{MAX_ORIGIN_OFFSET_M:g} m"
        )
    return (float(offset[0]), float(offset[1]), float(offset[2]))


class EstimateModel:
    """The truth in, the estimate out (see the module). ``estimator``: "px4-sitl" or "ideal"."""

    def __init__(
        self,
        estimator: str,
        rng: np.random.Generator,
        origin_offset_enu_m: tuple[float, float, float] | None = None,
        errors: EstimateErrors = PX4_SITL_ERRORS,
    ) -> None:
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator {estimator!r}: expected one of {', '.join(ESTIMATORS)}")
        self.ideal = estimator == "ideal"
        self._rng = rng
        if origin_offset_enu_m is not None:
            self.origin_offset_enu_m = np.array(check_origin_offset(origin_offset_enu_m))
        elif self.ideal:
            self.origin_offset_enu_m = np.zeros(3)
        else:
            self.origin_offset_enu_m = np.array([rng.uniform(lo, hi) for lo, hi in ORIGIN_OFFSET_RANGE_ENU_M])
        e = errors
        self._sigma = np.array(
            [*(e.pos_sigma_m[0],) * 2, e.pos_sigma_m[1], *(e.vel_sigma_m_s[0],) * 2, e.vel_sigma_m_s[1]]
        )
        self._tau = np.array([*(e.pos_tau_s[0],) * 2, e.pos_tau_s[1], *(e.vel_tau_s[0],) * 2, e.vel_tau_s[1]])
        if not (np.isfinite(self._sigma).all() and (self._sigma >= 0).all() and (self._tau > 0).all()):
            raise ValueError(f"estimate errors {errors}: deviations >= 0 and correlation times > 0")
        # a unit OU process per error (x) and its low-pass (y), whose stationary variance is
        # tau / (tau + tau_lp): the output is y scaled to sigma
        self._tau_lp = self._tau / SMOOTHING
        self._scale = self._sigma * np.sqrt((self._tau + self._tau_lp) / self._tau)
        # the errors start in their stationary distribution: the estimator has run since boot
        x = rng.standard_normal(6)
        ratio = self._tau / (self._tau + self._tau_lp)
        self._x = x
        self._y = x * ratio + rng.standard_normal(6) * np.sqrt(np.maximum(ratio - ratio**2, 0.0))
        self._err = np.zeros(6) if self.ideal else self._y * self._scale
        self._t_s: float | None = None

    def errors_at(self, t_s: float) -> np.ndarray:
        """Position (3) and velocity (3) errors at ``t_s`` (s since boot, not decreasing)."""
        if self.ideal:
            return self._err
        if self._t_s is not None and t_s > self._t_s:
            dt = t_s - self._t_s
            a = np.exp(-dt / self._tau)
            x_before = self._x
            self._x = a * self._x + np.sqrt(1.0 - a * a) * self._rng.standard_normal(6)
            b = np.exp(-dt / self._tau_lp)  # the low-pass, its input taken as the interval's mean
            self._y = b * self._y + (1.0 - b) * 0.5 * (x_before + self._x)
            self._err = self._y * self._scale
        if self._t_s is None or t_s > self._t_s:
            self._t_s = t_s
        return self._err

    def estimate(self, state: VehicleState) -> VehicleState:
        """What EKF2 would report for the true ``state``: its origin offset and errors added."""
        if self.ideal:
            return state
        err = self.errors_at(state.t_s)
        return VehicleState(
            t_s=state.t_s,
            pos_enu_m=state.pos_enu_m + self.origin_offset_enu_m + err[:3],
            vel_enu_m_s=state.vel_enu_m_s + err[3:],
            quat_enu_flu=state.quat_enu_flu,
            rate_flu_rad_s=state.rate_flu_rad_s,
        )
