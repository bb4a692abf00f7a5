"""The batched twin of ``core.hover_thrust_estimator.HoverThrustEstimator``: PX4's hover-thrust estimator
for N vehicles at once (training: ``core.px4_control_batched``).

Whoever changes ``hover_thrust_estimator.py`` changes this file with it: the same operations in the same
order, per vehicle (``tests/test_hover_thrust_estimator.py`` holds them equal). Finite inputs only, as
training gives; arrays are ``(N,)``.
"""

from __future__ import annotations

import numpy as np

from flowdrone_app.core.batch import Mask, as_mask
from flowdrone_app.core.hover_thrust_estimator import (
    ACC_VAR_BOUNDS,
    ACC_VAR_RESET,
    BUMP_FACTOR,
    DT_BOUNDS_S,
    GRAVITY_M_S2,
    LARGE_OFFSET_RATIO,
    LPF_TIME_S,
    NOISE_LEARNING_TIME_S,
    SET_HOVER_BOUNDS,
    STATE_VAR_BOUNDS,
    VALID_HYSTERESIS_S,
    VALID_VAR,
    HteParams,
    hover_thrust_bounds,
)


class BatchedHoverThrustEstimator:
    def __init__(self, n: int, params: HteParams, hover_thrust_norm: float) -> None:
        self.n = n
        self.params = params
        self.mpc_thr_hover = hover_thrust_norm
        self.process_var = params.HTE_HT_NOISE * params.HTE_HT_NOISE
        self.gate_size = params.HTE_ACC_GATE
        self.hover_thr_min, self.hover_thr_max = hover_thrust_bounds(hover_thrust_norm, params.HTE_THR_RANGE)
        self.hover_thr = np.zeros(n)
        self.state_var = np.zeros(n)
        self.acc_var = np.zeros(n)
        self.dt = np.full(n, 0.02)
        self.innov_test_ratio = np.zeros(n)
        self.residual_lpf = np.zeros(n)
        self.signed_innov_test_ratio_lpf = np.zeros(n)
        self.valid = np.zeros(n, dtype=bool)
        self._requested = np.zeros(n, dtype=bool)
        self._since_s = np.zeros(n)
        self.t_s = np.zeros(n)
        self.reset()

    def reset(self, mask: Mask = None) -> None:
        m = as_mask(mask, self.n)
        lo, hi = SET_HOVER_BOUNDS
        self.hover_thr[m] = min(max(self.mpc_thr_hover, lo), hi)
        self.state_var[m] = self.params.HTE_HT_ERR_INIT**2
        self.acc_var[m] = ACC_VAR_RESET
        self.valid[m] = False
        self._requested[m] = False
        self._since_s[m] = 0.0
        self.t_s[m] = 0.0
        # a fresh flight's filter memory (the scalar estimator is built anew per flight)
        self.dt[m] = 0.02
        self.innov_test_ratio[m] = 0.0
        self.residual_lpf[m] = 0.0
        self.signed_innov_test_ratio_lpf[m] = 0.0

    def _hysteresis(self, state: np.ndarray) -> None:
        differs = state != self.valid
        newly = differs & (state != self._requested)
        self._since_s = np.where(newly, self.t_s, self._since_s)
        self._requested = np.where(differs, state, self.valid)
        change = (self._requested != self.valid) & (
            ~self._requested | (self.t_s >= self._since_s + VALID_HYSTERESIS_S)
        )
        self.valid = np.where(change, self._requested, self.valid)

    _STATE = (
        "hover_thr", "state_var", "acc_var", "dt", "innov_test_ratio", "residual_lpf",
        "signed_innov_test_ratio_lpf", "valid", "_requested", "_since_s", "t_s",
    )  # fmt: skip

    def update(
        self,
        dt_s: float,
        acc_up_m_s2: np.ndarray,
        thrust_up_norm: np.ndarray,
        vel_enu_m_s: np.ndarray,
        active: np.ndarray | None = None,
    ) -> np.ndarray:
        """``HoverThrustEstimator.update`` for every vehicle: the hover thrust (N,), NaN where invalid.
        ``vel_enu_m_s``: (N, 3); ``active`` (N,) bool: the vehicles that take the step (the others, just
        reset, have no measurement yet: their estimator is left as it was)."""
        if active is not None and not active.all():
            before = {name: getattr(self, name).copy() for name in self._STATE}
            self._update(dt_s, acc_up_m_s2, thrust_up_norm, vel_enu_m_s)
            for name, old in before.items():
                setattr(self, name, np.where(active, getattr(self, name), old))
            return np.where(active & self.valid, self.hover_thr, np.nan)
        return self._update(dt_s, acc_up_m_s2, thrust_up_norm, vel_enu_m_s)

    def _update(
        self, dt_s: float, acc_up_m_s2: np.ndarray, thrust_up_norm: np.ndarray, vel_enu_m_s: np.ndarray
    ) -> np.ndarray:
        lo, hi = DT_BOUNDS_S
        self.t_s = self.t_s + dt_s
        if not lo < dt_s < hi:  # every vehicle shares the tick
            self._hysteresis(np.zeros(self.n, dtype=bool))
            self.valid[:] = False
            return np.full(self.n, np.nan)
        g = GRAVITY_M_S2
        acc = np.asarray(acc_up_m_s2, dtype=float)
        thrust = np.asarray(thrust_up_norm, dtype=float)
        v = np.asarray(vel_enu_m_s, dtype=float)
        p = self.params
        # predict
        self.state_var = self.state_var + self.process_var * dt_s * dt_s
        self.dt[:] = dt_s
        # measurement noise scale
        coeff_z = np.maximum((np.abs(v[:, 2]) - p.HTE_VZ_THR) + 1.0, 1.0)
        coeff_xy = np.maximum((np.hypot(v[:, 0], v[:, 1]) - p.HTE_VXY_THR) + 1.0, 1.0)
        scale = np.maximum(coeff_xy, coeff_z)
        # fuseAccZ
        ht = self.hover_thr
        h = -g * thrust / (ht * ht)
        r = self.acc_var * (scale * scale)
        innov_var = np.maximum(h * self.state_var * h + r, r)
        innov = acc - (g * thrust / ht - g)
        k = self.state_var * h / innov_var
        ratio = innov * innov / (self.gate_size * self.gate_size * innov_var)
        passing = ratio < 1.0
        new_ht = np.where(passing, np.clip(ht + k * innov, self.hover_thr_min, self.hover_thr_max), ht)
        new_var = np.where(
            passing, np.clip((1.0 - k * h) * self.state_var, *STATE_VAR_BOUNDS), self.state_var
        )
        residual = np.where(passing, acc - (g * thrust / new_ht - g), innov)
        bump = ~passing & (np.abs(self.signed_innov_test_ratio_lpf) > LARGE_OFFSET_RATIO)
        new_var = np.where(bump, new_var + BUMP_FACTOR * self.process_var * dt_s * dt_s, new_var)
        self.hover_thr, self.state_var = new_ht, new_var
        alpha = dt_s / (LPF_TIME_S + dt_s)
        self.residual_lpf = (1.0 - alpha) * self.residual_lpf + alpha * residual
        self.signed_innov_test_ratio_lpf = (1.0 - alpha) * self.signed_innov_test_ratio_lpf + alpha * np.clip(
            np.sign(innov) * ratio, -1.0, 1.0
        )
        alpha = dt_s / (NOISE_LEARNING_TIME_S + dt_s)
        res_no_bias = residual - self.residual_lpf
        self.acc_var = np.clip(
            (1.0 - alpha) * self.acc_var + alpha * (res_no_bias * res_no_bias + h * self.state_var * h),
            *ACC_VAR_BOUNDS,
        )
        self.innov_test_ratio = ratio
        ok = (self.state_var < VALID_VAR) & (self.valid | (ratio < 1.0))
        self._hysteresis(ok)
        return np.where(self.valid, self.hover_thr, np.nan)
