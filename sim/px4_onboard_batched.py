"""The batched twin of ``sim.px4_onboard``: PX4's rate loop and quad-X allocation for N vehicles.

Whoever changes ``px4_onboard.py`` changes this file with it (``tests/test_px4_onboard_conformance.py``
and ``tests/test_batched.py`` hold them equal). Commands are component-first ``(4, N)``.
"""

from __future__ import annotations

import math

import numpy as np

from flowdrone_app.core.batch import column
from sim.px4_onboard import (
    _I_FACTOR_SCALE,
    _YAW_MAX,
    FLT_EPSILON,
    MIX_FACTORS,
    MIX_ROLL_PITCH,
    TORQUE_ACHIEVED_NORM_SQ,
    RateGains,
)


def _desaturation_gain_rows(u: np.ndarray, d: np.ndarray, u_max: float) -> np.ndarray:
    """``px4_onboard._desaturation_gain`` for (4, M) commands along a (4, 1) vector -> (M,)."""
    k = np.where(u < 0.0, (0.0 - u) / d, np.where(u > u_max, (u_max - u) / d, 0.0))
    return np.minimum(k.min(axis=0), 0.0) + np.maximum(k.max(axis=0), 0.0)


def _desaturate_rows(u: np.ndarray, d: np.ndarray, u_max: float, increase_only: bool) -> np.ndarray:
    """``px4_onboard._desaturate`` (PX4's desaturateActuators) for (4, M) commands."""
    gain = _desaturation_gain_rows(u, d, u_max)
    refused = gain < 0.0 if increase_only else None  # these vehicles keep their commands, both passes
    if refused is not None and refused.any():
        gain = np.where(refused, 0.0, gain)
    else:
        refused = None
    u = u + gain * d
    gain = 0.5 * _desaturation_gain_rows(u, d, u_max)
    if refused is not None:
        gain = np.where(refused, 0.0, gain)
    return u + gain * d


def _rows_out_of_range(u: np.ndarray) -> np.ndarray:
    """Indices of the vehicles with a motor command outside [0, 1] (cheap when there is none)."""
    if u.min() >= 0.0 and u.max() <= 1.0:
        return _NO_ROWS
    return np.flatnonzero(((u < 0.0) | (u > 1.0)).any(axis=0))


_NO_ROWS = np.zeros(0, dtype=np.intp)


def _allocate(
    torque_frd: np.ndarray, thrust: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(motor commands (4, N), the vehicles some limit touched (M,), their unallocated torque (3, M) and
    thrust (M,)); every other vehicle's demand was mixed exactly."""
    roll, pitch, yaw = torque_frd
    r = MIX_ROLL_PITCH * roll
    p = MIX_ROLL_PITCH * pitch
    u = np.empty((4, len(roll)))
    u[0] = thrust - r + p
    u[1] = thrust + r - p
    u[2] = thrust + r + p
    u[3] = thrust - r - p
    rp_rows = _rows_out_of_range(u)
    if rp_rows.size:  # mixAirmodeDisabled
        v = _desaturate_rows(u[:, rp_rows], _THRUST_Z_MIX, 1.0, True)
        v = _desaturate_rows(v, _ROLL_MIX, 1.0, False)
        u[:, rp_rows] = _desaturate_rows(v, _PITCH_MIX, 1.0, False)
    u += _YAW_MIX * yaw  # mixYaw
    yaw_rows = _rows_out_of_range(u)
    if yaw_rows.size:
        v = _desaturate_rows(u[:, yaw_rows], _YAW_MIX, _YAW_MAX, False)
        v = _desaturate_rows(v, _THRUST_Z_MIX, 1.0, True)
        u[:, yaw_rows] = np.minimum(np.maximum(v, 0.0), 1.0)
    if not (rp_rows.size or yaw_rows.size):
        return u, _NO_ROWS, np.zeros((3, 0)), np.zeros(0)
    rows = np.union1d(rp_rows, yaw_rows)
    u1, u2, u3, u4 = u[:, rows]
    s12, d12, s34, d34 = u1 + u2, u1 - u2, u3 + u4, u3 - u4
    unallocated = np.stack(
        (
            roll[rows] - (d34 - d12) * (0.5 * MIX_ROLL_PITCH),
            pitch[rows] - (d12 + d34) * (0.5 * MIX_ROLL_PITCH),
            yaw[rows] - (s12 - s34) * 0.25,
        )
    )
    return u, rows, unallocated, thrust[rows] - (s12 + s34) * 0.25


def allocate_rows(
    torque_frd: np.ndarray, thrust_norm: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``sim.px4_onboard.allocate`` for N vehicles: normalized torques FRD (3, N) and thrust (N,) in
    [0, 1] -> motor commands (4, N) in [0, 1] (PX4 motor order), unallocated torque (3, N) and
    unallocated thrust (N,).

    PX4's sequential desaturation (MC_AIRMODE = 0) runs only on the vehicles with a motor out of range,
    with the scalar code's arithmetic in the same order: the results agree bit for bit (the unallocated
    torque and thrust are exactly 0 where no limit was touched, as in the scalar code).
    """
    torque = np.asarray(torque_frd, dtype=float)
    thrust = np.broadcast_to(np.asarray(thrust_norm, dtype=float), torque.shape[1:])
    u, rows, unallocated_rows, thrust_rows = _allocate(torque, thrust)
    unallocated = np.zeros(torque.shape)
    unallocated[:, rows] = unallocated_rows
    unallocated_thrust = np.zeros(thrust.shape)
    unallocated_thrust[rows] = thrust_rows
    return u, unallocated, unallocated_thrust


def saturation_flags_rows(unallocated_torque: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sim.px4_onboard.saturation_flags`` for (3, N): (positive, negative) saturation, each (3, N) bool."""
    failed = (unallocated_torque * unallocated_torque).sum(axis=0) >= TORQUE_ACHIEVED_NORM_SQ
    return (unallocated_torque > FLT_EPSILON) & failed, (unallocated_torque < -FLT_EPSILON) & failed


def mix_rows(torque_frd: np.ndarray, thrust_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sim.px4_onboard.mix`` for N vehicles: (motor commands (4, N), whether each demand was not
    achieved (N,))."""
    u, unallocated, thrust = allocate_rows(torque_frd, thrust_norm)
    failed = (unallocated * unallocated).sum(axis=0) >= TORQUE_ACHIEVED_NORM_SQ
    return u, failed | (thrust * thrust >= TORQUE_ACHIEVED_NORM_SQ)


_YAW_MIX = column(tuple(f[2] for f in MIX_FACTORS))  # the normalized mix's columns, (4, 1)
_ROLL_MIX = column(tuple(f[0] for f in MIX_FACTORS))
_PITCH_MIX = column(tuple(f[1] for f in MIX_FACTORS))
_THRUST_Z_MIX = column((-1.0, -1.0, -1.0, -1.0))


class BatchedPx4Onboard:
    """``px4_onboard.Px4Onboard`` for N vehicles: the rate loop (``RateController``) and the allocation,
    with the allocator's saturation fed back to the next rate-loop step. State (3, N), FRD."""

    def __init__(self, n: int, gains: RateGains, dt_s: float, dterm_cutoff_hz: float = 30.0) -> None:
        self.n = n
        self.dt_s = dt_s
        self._dterm_alpha = dt_s / (dt_s + 1.0 / (2 * math.pi * dterm_cutoff_hz))
        self._rate_p, self._rate_i = column(gains.p), column(gains.i)
        self._rate_d, self._rate_int_lim = column(gains.d), column(gains.int_lim)
        self.integral = np.zeros((3, n))
        self._rate_prev_frd = np.zeros((3, n))
        self._rate_dot_frd = np.zeros((3, n))
        self._has_prev = np.zeros(n)
        self.saturation_positive = np.zeros((3, n), dtype=bool)  # the allocator's, per axis (FRD)
        self.saturation_negative = np.zeros((3, n), dtype=bool)
        self._any_saturation = False

    def reset(self, m: np.ndarray) -> None:
        """Reset the rate loop of the vehicles of boolean mask ``m``."""
        self.integral[:, m] = 0.0
        self._rate_prev_frd[:, m] = 0.0
        self._rate_dot_frd[:, m] = 0.0
        self._has_prev[m] = 0.0
        self.saturation_positive[:, m] = False
        self.saturation_negative[:, m] = False
        self._any_saturation = bool(self.saturation_positive.any() or self.saturation_negative.any())

    def step(self, rate_sp_frd: np.ndarray, rate_frd: np.ndarray, thrust_norm: np.ndarray) -> np.ndarray:
        """One onboard cycle (``Px4Onboard.step``): motor commands (4, N) in [0, 1]; ``thrust_norm``
        already clamped to [0, 1]."""
        u, rows, unallocated, _ = _allocate(self._rate_loop(rate_sp_frd, rate_frd), thrust_norm)
        self._set_saturation(rows, unallocated)
        return u

    def _rate_loop(self, rate_sp_frd: np.ndarray, rate_frd: np.ndarray) -> np.ndarray:
        """PX4 MulticopterRateControl on body rates FRD (3, N) -> normalized torques (``RateController``),
        unclamped; the integrator stops per axis and direction where the previous allocation saturated."""
        dt = self.dt_s
        rd, integ = self._rate_dot_frd, self.integral
        rd += (self._dterm_alpha * self._has_prev) * ((rate_frd - self._rate_prev_frd) / dt - rd)
        self._rate_prev_frd[:] = rate_frd
        self._has_prev[:] = 1.0
        err = rate_sp_frd - rate_frd
        torque = self._rate_p * err + integ - self._rate_d * rd
        if not math.isfinite(torque.sum()):  # MulticopterRateControl publishes 0 for a non-finite torque
            torque = np.where(np.isfinite(torque), torque, 0.0)
        if self._any_saturation:  # rate_control.cpp updateIntegral: not towards a saturated direction
            sat_pos, sat_neg = self.saturation_positive, self.saturation_negative
            err = np.where((sat_pos & (err > 0.0)) | (sat_neg & (err < 0.0)), 0.0, err)
        x = err / _I_FACTOR_SCALE
        i_factor = np.maximum(0.0, 1.0 - x * x)
        lim = self._rate_int_lim
        updated = np.minimum(np.maximum(integ + i_factor * self._rate_i * err * dt, -lim), lim)
        if math.isfinite(updated.sum()):
            integ[:] = updated
        else:  # a NaN never reaches the integrator (rate_control.cpp)
            integ[:] = np.where(np.isfinite(updated), updated, integ)
        return torque

    def _set_saturation(self, rows: np.ndarray, unallocated: np.ndarray) -> None:
        """The allocator's status for the next rate-loop step (MulticopterRateControl::Run)."""
        if self._any_saturation:
            self.saturation_positive.fill(False)
            self.saturation_negative.fill(False)
        self._any_saturation = bool(rows.size)
        if rows.size:
            pos, neg = saturation_flags_rows(unallocated)
            self.saturation_positive[:, rows] = pos
            self.saturation_negative[:, rows] = neg
