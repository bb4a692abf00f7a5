"""The wind estimator in the control loop: DAQ block -> wind estimate, world and body frame.

Each tick it takes every sample the DAQ acquired since the last tick (25 at 1 kHz / 40 Hz):

1. checks the block: a DAQ overrun, a missing or skipped block, NaN, a channel at the ADC rails or
   frozen (no change over ``frozen_samples``) make the estimate invalid, with the reason;
2. turns the voltages into the air velocity relative to the MAST (the sensor network; samples outside
   its training range go to the physical inversion; with ``source="truth"`` the simulator's true wind);
3. removes the rotation-induced flow at the sensor (``omega x r``) and adds the vehicle's velocity,
   rotated by its attitude: the wind in the world frame (the MAST is planar: no vertical wind);
4. applies the paper's rolling maximum over 0.1 s and keeps the policy's history (5 values, 5 ticks
   apart);
5. declares the estimate stale when no valid sample arrived for ``stale_after_s``.

Failures never raise into the control loop: they come back as ``valid=False`` with a reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flowdrone_app.backends.daq import N_CHANNELS, DaqBlock
from flowdrone_app.core.frames import quat_to_rotmat
from flowdrone_app.core.types import VehicleState, WindEstimate
from flowdrone_app.core.wind_filter import RollingWindFilter, WindHistory
from flowdrone_app.sensing.mast_model import speed_angle_to_air


class SpeedAngleModel(Protocol):
    def predict(self, volts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class EstimatorConfig:
    window_samples: int = 100  # rolling max over 0.1 s at 1 kHz (paper)
    history_n: int = 5
    history_spacing_ticks: int = 5
    stale_after_s: float = 0.1
    saturation_v: float = 9.99  # MCC118 range is +-10 V
    frozen_samples: int = 100
    max_physical_residual_v: float = 0.05
    mast_height_m: float = 0.15


class WindEstimator:
    def __init__(
        self,
        source: str,
        model: SpeedAngleModel | None = None,
        physical: SpeedAngleModel | None = None,
        cfg: EstimatorConfig | None = None,
    ) -> None:
        if source not in ("sensor", "truth"):
            raise ValueError(f"wind source must be 'sensor' or 'truth', got {source!r}")
        if source == "sensor" and model is None and physical is None:
            raise ValueError("wind source 'sensor' needs a sensor model or a physical inversion")
        self.source = source
        self.model = model
        self.physical = physical
        self.cfg = cfg or EstimatorConfig()
        self.reset()

    def reset(self) -> None:
        self.filter = RollingWindFilter(self.cfg.window_samples)
        self.history = WindHistory(self.cfg.history_n, self.cfg.history_spacing_ticks)
        self._last_seq: int | None = None
        self._last_valid_t: float | None = None
        self._last_v = np.full(N_CHANNELS, np.nan)
        self._unchanged = np.zeros(N_CHANNELS, dtype=int)
        self.physical_samples = 0

    # --- checks -------------------------------------------------------------------------------
    def _check_block(self, block: DaqBlock) -> str:
        if block.overrun:
            return "DAQ overrun: samples were lost"
        if block.n == 0:
            return "no DAQ samples this tick (dropped block)"
        if self._last_seq is not None and block.seq != self._last_seq + 1:
            missing = block.seq - self._last_seq - 1
            return f"dropped DAQ block(s): {missing} missing before block {block.seq}"
        v = block.volts
        bad = ~np.isfinite(v)
        if bad.any():
            chans = ", ".join(f"v{c + 1}" for c in np.flatnonzero(bad.any(axis=0)))
            return f"non-finite voltage on {chans}"
        sat = np.abs(v) >= self.cfg.saturation_v
        if sat.any():
            chans = ", ".join(f"v{c + 1}" for c in np.flatnonzero(sat.any(axis=0)))
            return f"saturated channel {chans} (ADC at its rail)"
        return ""

    def _check_frozen(self, volts: np.ndarray) -> str:
        """A channel whose value has not changed for ``frozen_samples`` samples is frozen."""
        n = len(volts)
        ext = np.vstack([self._last_v[None, :], volts])
        changed = ext[1:] != ext[:-1]  # NaN start counts as a change
        any_changed = changed.any(axis=0)
        last_change = n - 1 - np.argmax(changed[::-1], axis=0)
        self._unchanged = np.where(any_changed, n - 1 - last_change, self._unchanged + n)
        self._last_v = volts[-1].copy()
        frozen = self._unchanged + 1 >= self.cfg.frozen_samples  # that many identical samples
        if frozen.any():
            chans = ", ".join(f"v{c + 1}" for c in np.flatnonzero(frozen))
            return f"frozen channel {chans} (no change in {self.cfg.frozen_samples} samples)"
        return ""

    # --- the estimate ---------------------------------------------------------------------------
    def _air_from_volts(self, volts: np.ndarray) -> tuple[np.ndarray, str]:
        """Relative air (n, 3) in the MAST frame from voltages; rows that cannot be trusted are NaN."""
        n = len(volts)
        source = "sensor"
        if self.model is not None:
            speed, angle, ok = self.model.predict(volts)
        else:
            speed, angle, ok = np.full(n, math.nan), np.full(n, math.nan), np.zeros(n, dtype=bool)
        if not ok.all():
            speed, angle = np.where(ok, speed, math.nan), np.where(ok, angle, math.nan)
            if self.physical is not None:
                rest = ~ok
                s, a, residual = self.physical.predict(volts[rest])
                good = residual <= self.cfg.max_physical_residual_v
                idx = np.flatnonzero(rest)[good]
                speed[idx], angle[idx] = s[good], a[good]
                self.physical_samples += int(good.sum())
                if good.any():
                    source = "sensor-physical"
        return speed_angle_to_air(speed, angle), source

    def update(self, block: DaqBlock | None, state: VehicleState) -> WindEstimate:
        """The wind estimate for this tick. Never raises on bad data: returns ``valid=False``."""
        if block is None:
            return self.invalid(state, "no DAQ block")
        reason = self._check_block(block)
        if block.n:
            self._last_seq = block.seq
        if not reason and self.source == "sensor":
            reason = self._check_frozen(block.volts)
        if reason:
            return self.invalid(state, reason)

        r = quat_to_rotmat(state.quat_enu_flu)
        if self.source == "truth":
            if block.truth_wind_enu_m_s is None:
                return self.invalid(state, "this DAQ has no ground truth (truth needs the simulator)")
            wind = block.truth_wind_enu_m_s
            source = "truth"
        else:
            air_mast, source = self._air_from_volts(block.volts)
            keep = np.isfinite(air_mast[:, 0])
            if not keep.any():
                return self.invalid(state, "every sample outside the sensor model's range")
            # the MAST feels the rotation too: air at the sensor = R^T (w - v) - omega x r
            wx, wy, _wz = state.rate_flu_rad_s.tolist()
            h = self.cfg.mast_height_m
            air_body = air_mast[keep] + np.array([wy * h, -wx * h, 0.0])  # + omega x (0, 0, h)
            wind = air_body @ r.T + state.vel_enu_m_s
            wind[:, 2] = 0.0  # planar sensor: no vertical wind estimate
        self.filter.push(wind)
        filtered = self.filter.value()
        self.history.push(filtered)
        self._last_valid_t = float(block.t_s[-1])
        air_rel = r.T @ (filtered - state.vel_enu_m_s)
        return WindEstimate(
            t_s=state.t_s,
            wind_enu_m_s=filtered,
            air_rel_flu_m_s=air_rel,
            valid=True,
            source=source,
            raw_wind_enu_m_s=wind[-1].copy(),
            history_enu_m_s=self.history.values(),
        )

    def invalid(self, state: VehicleState, reason: str) -> WindEstimate:
        """This tick's estimate is not to be used, for ``reason``. The history still advances one tick
        (holding the last filtered value) so that its values stay 5 ticks apart."""
        held = self.filter.value()
        if np.isfinite(held).all():
            self.history.push(held)
        stale = self._last_valid_t is None or state.t_s - self._last_valid_t > self.cfg.stale_after_s
        if stale and self._last_valid_t is not None:
            reason = f"{reason}; stale: no valid sample for {state.t_s - self._last_valid_t:.2f} s"
        return WindEstimate(
            t_s=state.t_s,
            wind_enu_m_s=held,
            air_rel_flu_m_s=np.full(3, math.nan),
            valid=False,
            source=self.source,
            reason=reason,
            history_enu_m_s=self.history.values(),
        )
