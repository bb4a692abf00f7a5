"""PX4 v1.15's hover-thrust estimator (``mc_hover_thrust_estimator``), ported: what tells PX4's position
controller the thrust that carries the vehicle's true weight (``MPC_USE_HTE = 1``, PX4's default).

Two parts, as in PX4:

* :class:`ZeroOrderHoverThrustEkf` is ``zero_order_hover_thrust_ekf.cpp`` line for line: a one-state
  Kalman filter on the hover thrust ``Th``, the state constant but for process noise
  (``P += Q dt^2``), the vertical acceleration its measurement (``h = g T / Th - g``,
  ``H = -g T / Th^2``), the measurement's variance learnt from the residual (forgetting time 2 s,
  bounded to [1, 400] m^2/s^4), the innovation gated (NIS against ``HTE_ACC_GATE``), and a state
  variance "bump" when the gated innovations stay one-sided (``|lpf(signed ratio)| > 0.2``, 1 s low-pass):
  the hover thrust changed, or the filter diverged. The estimate is bounded to
  ``MPC_THR_HOVER -+ HTE_THR_RANGE`` (within [0, 0.8] and [0.2, 0.9]).
* :class:`HoverThrustEstimator` is ``MulticopterHoverThrustEstimator::Run`` for a vehicle in flight
  (armed, in the air: the port runs only then): a step whose ``dt`` is not in (0.001, 1) s, or whose
  acceleration is not finite, invalidates the estimate; the measurement's noise grows with the speed
  above ``HTE_VZ_THR`` (vertical) and ``HTE_VXY_THR`` (horizontal), so that drag and prop wash of fast
  motion do not bias it; the estimate is *valid* once its variance is below 0.001 (and, until it first
  is, its test ratio below 1) for 2 s without a break (PX4's ``Hysteresis``, false -> true after 2 s,
  true -> false at once). PX4's position controller takes only a valid estimate
  (``MulticopterPositionControl``: ``if (hte.valid) _control.updateHoverThrust(hte.hover_thrust)``).

Where the port's inputs differ from PX4's, and why:

* the measured vertical acceleration is the velocity estimate differenced over one control tick (what a
  companion computer reads over MAVLink); PX4 takes EKF2's ``vehicle_local_position.az``;
* the thrust is the vertical component of the thrust *sent* on the previous tick (what accelerated the
  vehicle between the two velocities), PX4's normalized units; PX4 takes its position controller's own
  thrust setpoint, which is the thrust sent when nothing is added to it. Here a learned residual may add
  thrust: the estimator must see what flew;
* it runs at the control rate (40 Hz) instead of EKF2's output rate, with the same per-step equations
  (PX4's process noise enters as ``Q dt^2`` per step, so the rate changes how fast the variance grows,
  as it would in PX4 at that rate).

Pure: values in, values out; one instance per flight. ``hover_thrust_estimator_batched.py`` is its twin
for training, held equal by ``tests/test_hover_thrust_estimator.py``; the EKF is held to PX4's compiled
C++ by golden sequences in the same test.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

GRAVITY_M_S2 = 9.80665  # CONSTANTS_ONE_G

# zero_order_hover_thrust_ekf.hpp
ACC_VAR_RESET = 5.0  # resetAccelNoise(), m^2/s^4
ACC_VAR_BOUNDS = (1.0, 400.0)  # updateMeasurementNoise's constrain
STATE_VAR_BOUNDS = (1e-10, 1.0)  # updateStateCovariance's constrain
NOISE_LEARNING_TIME_S = 2.0  # _noise_learning_time_constant
LPF_TIME_S = 1.0  # _lpf_time_constant
LARGE_OFFSET_RATIO = 0.2  # isLargeOffsetDetected
BUMP_FACTOR = 1e3  # bumpStateVariance: P += 1e3 Q dt^2
SET_HOVER_BOUNDS = (0.1, 0.9)  # setHoverThrust's constrain
# MulticopterHoverThrustEstimator.cpp
VALID_VAR = 0.001  # an estimate whose variance is below this is valid ...
VALID_HYSTERESIS_S = 2.0  # ... after being so for this long
DT_BOUNDS_S = (0.001, 1.0)  # a step outside this (exclusive) invalidates the estimate


@dataclass(frozen=True, slots=True)
class HteParams:
    """PX4's ``HTE_*`` parameters (hover_thrust_estimator_params.c, v1.15 defaults and ranges)."""

    HTE_HT_NOISE: float = 0.0036  # hover thrust process noise, normalized thrust/s [0.0001, 1]
    HTE_ACC_GATE: float = 3.0  # innovation gate, SD [1, 10]
    HTE_HT_ERR_INIT: float = 0.1  # initial hover thrust uncertainty, normalized thrust [0, 1]
    HTE_VXY_THR: float = 10.0  # horizontal speed above which the measurement is trusted less, m/s [1, 20]
    HTE_VZ_THR: float = 2.0  # vertical speed above which the measurement is trusted less, m/s [1, 10]
    HTE_THR_RANGE: float = 0.2  # the estimate stays within MPC_THR_HOVER -+ this [0.01, 0.4]

    RANGES = {  # noqa: RUF012 (a class constant, not a field: no annotation)
        "HTE_HT_NOISE": (0.0001, 1.0),
        "HTE_ACC_GATE": (1.0, 10.0),
        "HTE_HT_ERR_INIT": (0.0, 1.0),
        "HTE_VXY_THR": (1.0, 20.0),
        "HTE_VZ_THR": (1.0, 10.0),
        "HTE_THR_RANGE": (0.01, 0.4),
    }

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            lo, hi = self.RANGES[f.name]
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{f.name} = {v!r}: must be in [{lo:g}, {hi:g}] (PX4's range)")

    @classmethod
    def from_params(cls, params: Mapping[str, float]) -> HteParams:
        return cls(**{f.name: float(params[f.name]) for f in fields(cls)})


def _constrain(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x  # math::constrain (a NaN passes, as in C++)


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else -1.0 if x < 0.0 else 0.0  # matrix::sign


class ZeroOrderHoverThrustEkf:
    """``ZeroOrderHoverThrustEkf`` (PX4 v1.15), its members by the same names."""

    def __init__(self) -> None:
        self.hover_thr = 0.5
        self.hover_thr_min = 0.1
        self.hover_thr_max = 0.9
        self.gate_size = 3.0
        self.state_var = 0.01
        self.process_var = 12.5e-6
        self.acc_var = ACC_VAR_RESET
        self.acc_var_scale = 1.0
        self.dt = 0.02
        self.innov = 0.0
        self.innov_var = 0.0
        self.innov_test_ratio = 0.0
        self.residual_lpf = 0.0
        self.signed_innov_test_ratio_lpf = 0.0

    # setters, as the header's
    def reset_accel_noise(self) -> None:
        self.acc_var = ACC_VAR_RESET

    def set_hover_thrust(self, hover_thrust: float) -> None:
        self.hover_thr = _constrain(hover_thrust, *SET_HOVER_BOUNDS)

    def set_process_noise_std_dev(self, process_noise: float) -> None:
        self.process_var = process_noise * process_noise

    def set_measurement_noise_scale(self, scale: float) -> None:
        self.acc_var_scale = scale * scale

    def set_hover_thrust_std_dev(self, hover_thrust_noise: float) -> None:
        self.state_var = hover_thrust_noise * hover_thrust_noise

    def predict(self, dt: float) -> None:
        self.state_var += self.process_var * dt * dt
        self.dt = dt

    def fuse_acc_z(self, acc_z: float, thrust: float) -> None:
        """One measurement: ``acc_z`` the vertical acceleration (m/s^2, up), ``thrust`` the vertical
        thrust (normalized, up)."""
        g = GRAVITY_M_S2
        h = -g * thrust / (self.hover_thr * self.hover_thr)  # computeH
        r = self.acc_var * self.acc_var_scale
        innov_var = max(h * self.state_var * h + r, r)  # computeInnovVar
        innov = acc_z - (g * thrust / self.hover_thr - g)  # computeInnov
        k = self.state_var * h / innov_var  # computeKalmanGain
        ratio = innov * innov / (self.gate_size * self.gate_size * innov_var)  # computeInnovTestRatio
        residual = innov
        if ratio < 1.0:  # isTestRatioPassing
            self.hover_thr = _constrain(self.hover_thr + k * innov, self.hover_thr_min, self.hover_thr_max)
            self.state_var = _constrain((1.0 - k * h) * self.state_var, *STATE_VAR_BOUNDS)
            residual = acc_z - (g * thrust / self.hover_thr - g)  # the hover thrust changed
        elif abs(self.signed_innov_test_ratio_lpf) > LARGE_OFFSET_RATIO:  # isLargeOffsetDetected
            self.state_var += BUMP_FACTOR * self.process_var * self.dt * self.dt  # bumpStateVariance
        # updateLpf
        alpha = self.dt / (LPF_TIME_S + self.dt)
        self.residual_lpf = (1.0 - alpha) * self.residual_lpf + alpha * residual
        self.signed_innov_test_ratio_lpf = (
            1.0 - alpha
        ) * self.signed_innov_test_ratio_lpf + alpha * _constrain(_sign(innov) * ratio, -1.0, 1.0)
        # updateMeasurementNoise
        alpha = self.dt / (NOISE_LEARNING_TIME_S + self.dt)
        res_no_bias = residual - self.residual_lpf
        self.acc_var = _constrain(
            (1.0 - alpha) * self.acc_var + alpha * (res_no_bias * res_no_bias + h * self.state_var * h),
            *ACC_VAR_BOUNDS,
        )
        self.innov, self.innov_var, self.innov_test_ratio = innov, innov_var, ratio


def hover_thrust_bounds(hover_thrust_norm: float, thr_range: float) -> tuple[float, float]:
    """The estimate's bounds: MulticopterHoverThrustEstimator::updateParams."""
    return (
        _constrain(hover_thrust_norm - thr_range, 0.0, 0.8),
        _constrain(hover_thrust_norm + thr_range, 0.2, 0.9),
    )


def _fmax(a: float, b: float) -> float:
    return b if a != a else a if b != b or a > b else b  # fmaxf: a NaN loses to a number


def measurement_noise_scale(params: HteParams, vel_enu_m_s: tuple[float, float, float]) -> float:
    """How much less the measurement is trusted at this velocity (1 below the thresholds)."""
    coeff_z = _fmax((abs(vel_enu_m_s[2]) - params.HTE_VZ_THR) + 1.0, 1.0)
    coeff_xy = _fmax((math.hypot(vel_enu_m_s[0], vel_enu_m_s[1]) - params.HTE_VXY_THR) + 1.0, 1.0)
    return _fmax(coeff_xy, coeff_z)


class HoverThrustEstimator:
    """``update(...)`` once per control tick in flight -> the hover thrust (normalized) while the
    estimate is valid, else None. ``hover_thrust_norm``: MPC_THR_HOVER, where it starts."""

    def __init__(self, params: HteParams, hover_thrust_norm: float) -> None:
        self.params = params
        self.mpc_thr_hover = hover_thrust_norm
        self.reset()

    def reset(self) -> None:
        """A new flight: the module as PX4 starts it (its constructor's updateParams and reset), the
        validity cleared."""
        p = self.params
        self.ekf = ZeroOrderHoverThrustEkf()
        self.ekf.set_process_noise_std_dev(p.HTE_HT_NOISE)
        self.ekf.gate_size = p.HTE_ACC_GATE
        self.ekf.hover_thr_min, self.ekf.hover_thr_max = hover_thrust_bounds(
            self.mpc_thr_hover, p.HTE_THR_RANGE
        )
        self.ekf.set_hover_thrust(self.mpc_thr_hover)
        self.ekf.set_hover_thrust_std_dev(self.params.HTE_HT_ERR_INIT)
        self.ekf.reset_accel_noise()
        self.valid = False
        self._requested = False  # the hysteresis's requested state ...
        self._since_s = 0.0  # ... and when it was requested
        self.t_s = 0.0  # the estimator's clock: the sum of its steps

    @property
    def hover_thrust_norm(self) -> float:
        return self.ekf.hover_thr

    def _hysteresis(self, state: bool) -> None:
        """systemlib::Hysteresis with set_hysteresis_time_from(false, 2 s): true after 2 s, false at once."""
        if state != self.valid:
            if state != self._requested:
                self._requested, self._since_s = state, self.t_s
        else:
            self._requested = self.valid
        if self._requested != self.valid:
            if not self._requested or self.t_s >= self._since_s + VALID_HYSTERESIS_S:
                self.valid = self._requested

    def update(
        self,
        dt_s: float,
        acc_up_m_s2: float,
        thrust_up_norm: float,
        vel_enu_m_s: tuple[float, float, float],
    ) -> float | None:
        """One step: the vertical acceleration measured over the last ``dt_s`` and the vertical thrust
        (normalized) that produced it, at velocity ``vel_enu_m_s``."""
        lo, hi = DT_BOUNDS_S
        if math.isfinite(dt_s):
            self.t_s += dt_s
        if not (lo < dt_s < hi and math.isfinite(acc_up_m_s2)):
            self._hysteresis(False)
            self.valid = False
            return None
        self.ekf.predict(dt_s)
        if math.isfinite(thrust_up_norm):
            self.ekf.set_measurement_noise_scale(measurement_noise_scale(self.params, vel_enu_m_s))
            self.ekf.fuse_acc_z(acc_up_m_s2, thrust_up_norm)
            ok = self.ekf.state_var < VALID_VAR
            if not self.valid:  # the test ratio need not pass all the time once valid
                ok = ok and self.ekf.innov_test_ratio < 1.0
            self._hysteresis(ok)
        return self.ekf.hover_thr if self.valid else None
