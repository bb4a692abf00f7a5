"""What a controller reads on a real PX4 instead of the truth: EKF2's estimate, as a model of its errors.

Through PX4 SITL on FlowDrone's simulator (118 flights of ``missions/campaigns/px4_sitl.toml``, EKF2's
estimate in each flight's log against the bridge's truth: ``benchmarks/ekf2_estimate_errors.py``,
docs/PX4_SITL.md), the estimate differs from the truth in four ways, each modelled here per axis:

* an **offset** that holds through a flight and differs between flights: 0.5-0.9 cm horizontally but
  13 cm vertically (EKF2's height follows the barometer and GPS, not the ground the vehicle armed on),
  1.3-1.4 deg in roll and pitch (the accelerometers' turn-on bias, 0.2 m/s^2 in Gazebo Classic's model,
  is a tilt until EKF2 has learnt it) and 1.6 deg in heading;
* a **wander** about it, a second-order Gauss-Markov process (an Ornstein-Uhlenbeck process through a
  low-pass of a quarter of its correlation time: EKF2's errors are smooth, it integrates the IMU):
  position 1 cm / 8 cm (horizontal / vertical, 2.4 s / 6 s), velocity 1.6 cm/s / 3.9 cm/s (2.3 s / 6 s),
  attitude 0.08-0.3 deg (3-4 s);
* **noise** on the body rates the rate loop is fed (PX4's filtered gyro): 0.4 / 0.7 / 0.2 deg/s, white
  at the control rate;
* a **delay** of the position and velocity: the estimated horizontal velocity lags the true one by
  10-40 ms, the vertical by none measurable.

Position and velocity errors are drawn independently (EKF2's are coupled: a simplification). The
attitude error is a small rotation in the world frame (roll and pitch about east and north, heading
about up), put before the true attitude. Pure and seeded: the same generator and ticks give the same
errors; with ``ESTIMATE_MODELS["none"]`` nothing is drawn and the truth passes unchanged.

``BatchedEstimateErrors`` serves N vehicles at once (the training env), ``EstimateErrors`` one flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from flowdrone_app.core.types import VehicleState

SMOOTHING = 4.0  # the wander's low-pass time constant is its correlation time / this
MAX_SCALE = 4.0  # the most the sizes may be scaled (``EstimateErrorSpec.scaled``)


@dataclass(frozen=True)
class EstimateErrorSpec:
    """The errors' sizes, (horizontal, vertical) pairs for position and velocity, (roll, pitch, yaw) for
    attitude and (p, q, r) for rates. Offsets and wanders are standard deviations."""

    pos_offset_m: tuple[float, float] = (0.0, 0.0)
    pos_wander_m: tuple[float, float] = (0.0, 0.0)
    pos_tau_s: tuple[float, float] = (2.4, 6.1)
    vel_offset_m_s: tuple[float, float] = (0.0, 0.0)
    vel_wander_m_s: tuple[float, float] = (0.0, 0.0)
    vel_tau_s: tuple[float, float] = (2.3, 6.2)
    att_offset_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    att_wander_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    att_tau_s: tuple[float, float, float] = (3.7, 2.7, 4.4)
    rate_noise_deg_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    delay_s: tuple[float, float] = (0.0, 0.0)  # position and velocity, horizontal and vertical

    def __post_init__(self) -> None:
        for f in fields(self):
            values = getattr(self, f.name)
            ok = all(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 for v in values)
            if not ok or (f.name.endswith("tau_s") and min(values) <= 0):
                raise ValueError(
                    f"estimate errors: {f.name} = {values}: finite and >= 0"
                    + (" (correlation times > 0)" if f.name.endswith("tau_s") else "")
                )
        if max(self.delay_s) > 0.1:
            raise ValueError(f"estimate errors: delay_s = {self.delay_s}: at most 0.1 s")

    @property
    def is_none(self) -> bool:
        return not any(any(getattr(self, f.name)) for f in fields(self) if not f.name.endswith("tau_s"))

    def scaled(self, factor: float) -> EstimateErrorSpec:
        """Every size (offsets, wanders, noise) times ``factor`` (0..MAX_SCALE); correlation times and
        the delay kept."""
        if not (math.isfinite(factor) and 0.0 <= factor <= MAX_SCALE):
            raise ValueError(f"estimate error scale {factor}: expected 0..{MAX_SCALE:g}")
        return replace(
            self,
            **{
                f.name: tuple(v * factor for v in getattr(self, f.name))
                for f in fields(self)
                if not f.name.endswith("tau_s") and f.name != "delay_s"
            },
        )


# EKF2 through PX4 v1.15.2 SITL on FlowDrone's simulator, Gazebo Classic's sensor errors (see the module)
EKF2_BRIDGE = EstimateErrorSpec(
    pos_offset_m=(0.007, 0.128),
    pos_wander_m=(0.009, 0.081),
    vel_offset_m_s=(0.011, 0.053),
    vel_wander_m_s=(0.016, 0.039),
    att_offset_deg=(1.39, 1.26, 1.57),
    att_wander_deg=(0.08, 0.19, 0.31),
    rate_noise_deg_s=(0.37, 0.66, 0.18),
    delay_s=(0.025, 0.0),
)
_NONE = EstimateErrorSpec()
ESTIMATE_MODELS: dict[str, EstimateErrorSpec] = {
    "none": _NONE,
    "ekf2": EKF2_BRIDGE,
    # its parts alone, to tell which of them moves a result
    "ekf2-position": replace(
        _NONE,
        pos_offset_m=EKF2_BRIDGE.pos_offset_m,
        pos_wander_m=EKF2_BRIDGE.pos_wander_m,
        vel_offset_m_s=EKF2_BRIDGE.vel_offset_m_s,
        vel_wander_m_s=EKF2_BRIDGE.vel_wander_m_s,
    ),
    "ekf2-attitude": replace(
        _NONE, att_offset_deg=EKF2_BRIDGE.att_offset_deg, att_wander_deg=EKF2_BRIDGE.att_wander_deg
    ),
    "ekf2-rates": replace(_NONE, rate_noise_deg_s=EKF2_BRIDGE.rate_noise_deg_s),
    "ekf2-delay": replace(_NONE, delay_s=EKF2_BRIDGE.delay_s),
}


def estimate_model(name: str, scale: float = 1.0) -> EstimateErrorSpec:
    """A named model (``ESTIMATE_MODELS``), its sizes scaled."""
    if name not in ESTIMATE_MODELS:
        raise ValueError(f"estimate model {name!r}: expected one of {', '.join(ESTIMATE_MODELS)}")
    spec = ESTIMATE_MODELS[name]
    return spec if scale == 1.0 else spec.scaled(scale)


def _hvv(pair: tuple[float, float]) -> np.ndarray:
    return np.array([pair[0], pair[0], pair[1]], dtype=float)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (N, 4) quaternions, w first."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


def _small_rotation(angles_rad: np.ndarray) -> np.ndarray:
    """(N, 3) rotation vectors about the world's east, north, up as (N, 4) quaternions."""
    angle = np.linalg.norm(angles_rad, axis=1)
    half = 0.5 * angle
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.column_stack([np.cos(half), angles_rad * k[:, None]])


class BatchedEstimateErrors:
    """The errors of N vehicles' estimates, advanced one control tick (``dt_s``) per ``apply``."""

    def __init__(self, spec: EstimateErrorSpec, n: int, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"estimate errors: tick {dt_s} s: expected > 0")
        if max(spec.delay_s) > dt_s:
            raise ValueError(
                f"estimate errors: delay_s = {spec.delay_s}: at most one control tick ({dt_s:g} s)"
            )
        self.spec = spec
        self.n = n
        self.dt_s = dt_s
        self.off = spec.is_none
        # the slow errors, 9 per vehicle: position (3), velocity (3), attitude (3, rad)
        deg = math.pi / 180.0
        self._offset_sd = np.concatenate(
            [_hvv(spec.pos_offset_m), _hvv(spec.vel_offset_m_s), np.array(spec.att_offset_deg) * deg]
        )
        sigma = np.concatenate(
            [_hvv(spec.pos_wander_m), _hvv(spec.vel_wander_m_s), np.array(spec.att_wander_deg) * deg]
        )
        tau = np.concatenate([_hvv(spec.pos_tau_s), _hvv(spec.vel_tau_s), np.array(spec.att_tau_s)])
        tau_lp = tau / SMOOTHING
        # the OU process x and its low-pass y: y's stationary variance is tau / (tau + tau_lp), scaled
        self._scale = sigma * np.sqrt((tau + tau_lp) / tau)
        self._ratio = tau / (tau + tau_lp)
        self._a = np.exp(-dt_s / tau)
        self._b = np.exp(-dt_s / tau_lp)
        self._rate_sd = np.array(spec.rate_noise_deg_s) * deg
        self._delay_frac = _hvv(spec.delay_s) / dt_s
        self._offset = np.zeros((n, 9))
        self._gain = np.ones(n)
        self._x = np.zeros((n, 9))
        self._y = np.zeros((n, 9))
        self._prev_pos = np.zeros((n, 3))
        self._prev_vel = np.zeros((n, 3))
        self._fresh = np.ones(n, dtype=bool)  # no previous tick yet: no delay to apply
        self.position_error_m = np.zeros((n, 3))  # the last estimate's position error, delay aside

    def reset(self, mask: np.ndarray, rng: np.random.Generator, scale: np.ndarray | None = None) -> None:
        """New flights for the vehicles in ``mask``: new offsets, the wander from its stationary spread
        (the estimator has run since boot); ``scale`` (M,): each one's sizes times this (0..MAX_SCALE),
        the delay kept."""
        m = int(np.count_nonzero(mask))
        if self.off or m == 0:
            return
        gain = np.ones(m) if scale is None else np.asarray(scale, dtype=float)
        in_range = np.isfinite(gain).all() and (gain >= 0).all() and (gain <= MAX_SCALE).all()
        if gain.shape != (m,) or not in_range:
            raise ValueError(f"estimate errors: scale must be {m} values in 0..{MAX_SCALE:g}")
        self._gain[mask] = gain
        self._offset[mask] = rng.standard_normal((m, 9)) * self._offset_sd
        x = rng.standard_normal((m, 9))
        self._x[mask] = x
        self._y[mask] = x * self._ratio + rng.standard_normal((m, 9)) * np.sqrt(
            np.maximum(self._ratio - self._ratio**2, 0.0)
        )
        self._fresh[mask] = True

    def apply(
        self,
        pos_enu_m: np.ndarray,
        vel_enu_m_s: np.ndarray,
        quat_enu_flu: np.ndarray,
        rate_flu_rad_s: np.ndarray,
        rng: np.random.Generator,
        mask: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The estimate of this tick's true states (N, ...), the errors advanced by one tick; with
        ``mask``, of those vehicles only (M, ...: the ones just reset, the others left as they are)."""
        sel = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        pos_t = np.asarray(pos_enu_m, dtype=float)[sel]
        vel_t = np.asarray(vel_enu_m_s, dtype=float)[sel]
        quat_t = np.asarray(quat_enu_flu, dtype=float)[sel]
        rate_t = np.asarray(rate_flu_rad_s, dtype=float)[sel]
        if self.off:
            return pos_t, vel_t, quat_t, rate_t
        x_before = self._x[sel]
        x = self._a * x_before + np.sqrt(1.0 - self._a**2) * rng.standard_normal(x_before.shape)
        y = self._b * self._y[sel] + (1.0 - self._b) * 0.5 * (x_before + x)
        self._x[sel], self._y[sel] = x, y
        gain = self._gain[sel][:, None]
        err = (self._offset[sel] + y * self._scale) * gain
        frac = np.where(self._fresh[sel][:, None], 0.0, self._delay_frac)
        self.position_error_m[sel] = err[:, :3]
        pos = pos_t - frac * (pos_t - self._prev_pos[sel]) + err[:, :3]
        vel = vel_t - frac * (vel_t - self._prev_vel[sel]) + err[:, 3:6]
        self._prev_pos[sel], self._prev_vel[sel] = pos_t, vel_t
        self._fresh[sel] = False
        quat = _quat_mul(_small_rotation(err[:, 6:9]), quat_t)
        rate = rate_t + rng.standard_normal(rate_t.shape) * self._rate_sd * gain
        return pos, vel, quat, rate


class EstimateErrors:
    """One flight's estimate: ``estimate(state)`` once per control tick."""

    def __init__(self, spec: EstimateErrorSpec, dt_s: float, rng: np.random.Generator) -> None:
        self._batch = BatchedEstimateErrors(spec, 1, dt_s)
        self._rng = rng
        self._batch.reset(np.ones(1, dtype=bool), rng)

    @property
    def off(self) -> bool:
        return self._batch.off

    @property
    def position_error_m(self) -> np.ndarray:
        """The last estimate's position error (offset and wander, the delay aside), ENU m."""
        return self._batch.position_error_m[0]

    def estimate(self, state: VehicleState) -> VehicleState:
        if self._batch.off:
            return state
        pos, vel, quat, rate = self._batch.apply(
            state.pos_enu_m[None, :],
            state.vel_enu_m_s[None, :],
            np.asarray(state.quat_enu_flu, dtype=float)[None, :],
            state.rate_flu_rad_s[None, :],
            self._rng,
        )
        return VehicleState(
            t_s=state.t_s,
            pos_enu_m=pos[0],
            vel_enu_m_s=vel[0],
            quat_enu_flu=quat[0],
            rate_flu_rad_s=rate[0],
        )
