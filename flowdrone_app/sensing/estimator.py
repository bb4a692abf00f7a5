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
import operator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flowdrone_app.core.types import N_CHANNELS, DaqBlock
from flowdrone_app.core.types import VehicleState, WindEstimate
from flowdrone_app.core.wind_filter import RollingWindFilter, WindHistory
from flowdrone_app.sensing.mast_model import speed_angle_to_air
from flowdrone_app.sensing.sensor_model import BlockStats


class SpeedAngleModel(Protocol):
    def predict(self, volts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class AirModel(SpeedAngleModel, Protocol):
    """A sensor model with the control loop's fast forms (``SensorModel.world_block_stats`` for the
    common case, ``SensorModel.predict_air_xy`` for the rest)."""

    def predict_air_xy(
        self, volts: np.ndarray, out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]: ...

    def world_block_stats(
        self, volts: np.ndarray, affine: tuple[float, float, float, float, float, float], window: int
    ) -> BlockStats | None: ...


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
        model: AirModel | None = None,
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

    @property
    def kernel(self) -> str:
        """What turns volts into air: the sensor model's kernel ("c-avx2", "numpy", ...), "physical"
        (the inversion alone) or "truth"."""
        if self.source == "truth":
            return "truth"
        return getattr(self.model, "kernel", "numpy") if self.model is not None else "physical"

    def reset(self) -> None:
        self.filter = RollingWindFilter(self.cfg.window_samples)
        self.history = WindHistory(self.cfg.history_n, self.cfg.history_spacing_ticks)
        self._last_seq: int | None = None
        self._last_valid_t: float | None = None
        self._last_v = [math.nan] * N_CHANNELS  # the last sample of the last block, per channel
        self._run = [0] * N_CHANNELS  # identical trailing samples per channel
        self._air: dict[int, np.ndarray] = {}  # per block size: (3, n) air x, y and a row of ones
        self.physical_samples = 0

    # --- checks -------------------------------------------------------------------------------
    def _sequence_reason(self, block: DaqBlock) -> str:
        if block.overrun:
            return "DAQ overrun: samples were lost"
        if block.n == 0:
            return "no DAQ samples this tick (dropped block)"
        if self._last_seq is not None and block.seq != self._last_seq + 1:
            missing = block.seq - self._last_seq - 1
            return f"dropped DAQ block(s): {missing} missing before block {block.seq}"
        return ""

    def _volts_reason(self, volts: np.ndarray) -> str:
        """NaN or saturated channels ("" when none). The sensor path runs it only when the network
        finds a sample outside its training range, which every NaN or saturated sample is."""
        bad = ~np.isfinite(volts)
        if bad.any():
            chans = ", ".join(f"v{c + 1}" for c in np.flatnonzero(bad.any(axis=0)))
            return f"non-finite voltage on {chans}"
        sat = np.abs(volts) >= self.cfg.saturation_v
        if sat.any():
            chans = ", ".join(f"v{c + 1}" for c in np.flatnonzero(sat.any(axis=0)))
            return f"saturated channel {chans} (ADC at its rail)"
        return ""

    def _frozen_reason(self, volts: np.ndarray) -> str:
        """A channel that gave ``frozen_samples`` identical samples in a row is frozen (a dead element
        or a stuck ADC). Plain Python over the block's last samples: a channel whose last two samples
        differ has a run of one; only a channel whose last two are equal (at the MCC118's 12-bit steps of
        4.9 mV, about two channels of five in a block) has its column read, back to where its trailing run
        of equal samples starts: far cheaper than any whole-block array operation, or than reading every
        row. Where every channel's last two samples differ only they are read."""
        n = len(volts)
        if n >= 2:
            before, last = volts[-2:].tolist()
            if self.cfg.frozen_samples > 1 and all(map(operator.ne, before, last)):
                self._last_v = last  # every channel's run is its last sample alone
                self._run = [1] * N_CHANNELS
                return ""
        else:
            before, last = None, volts[-1].tolist()
        previous, self._last_v = self._last_v, last
        runs = self._run
        frozen = []
        for c in range(N_CHANNELS):
            v = last[c]
            if before is not None and before[c] != v:
                runs[c] = 1
            else:
                column = volts[:, c].tolist()
                k = n - 2
                while k >= 0 and column[k] == v:
                    k -= 1
                if k >= 0:
                    runs[c] = n - 1 - k
                else:  # the whole block equals its last sample: the run goes on from the block before
                    runs[c] = runs[c] + n if previous[c] == v else n
            if runs[c] >= self.cfg.frozen_samples:
                frozen.append(f"v{c + 1}")
        if frozen:
            return f"frozen channel {', '.join(frozen)} (no change in {self.cfg.frozen_samples} samples)"
        return ""

    # --- the estimate ---------------------------------------------------------------------------
    def _air_buffer(self, n: int) -> np.ndarray:
        buf = self._air.get(n)
        if buf is None:
            if len(self._air) >= 8:
                self._air.clear()
            buf = self._air[n] = np.ones((3, n))
        return buf

    def _wind_from_volts(self, volts: np.ndarray, affine: tuple[float, ...]) -> tuple[np.ndarray | None, str]:
        """The full path, for blocks that the one-call path (``world_block_stats``) does not take:
        the world wind (2, n) of the samples that can be trusted (in the network's range, or
        recovered by the physical inversion; None when there is none), and the source; "" as the
        source when the volts themselves are bad (NaN, saturated: the reason is then
        ``_volts_reason``)."""
        air, source = self._air_from_volts(volts)
        if not source:
            return None, source
        keep = np.isfinite(air[0])  # drop the samples neither the network nor its fallback could solve
        if not keep.all():
            if not keep.any():
                return None, source
            air = air[:, keep]
        r00, r01, c0, r10, r11, c1 = affine
        return np.array([[r00, r01, c0], [r10, r11, c1]]) @ air, source

    def _air_from_volts(self, volts: np.ndarray) -> tuple[np.ndarray, str]:
        """Relative air (3, n) in the MAST frame from voltages: rows x, y and a row of ones (for the
        affine map to the world); samples that cannot be trusted (outside the network's range and not
        recovered by the physical inversion) are NaN; "" as the source when the volts themselves are
        bad (NaN, saturated: the reason is then ``_volts_reason``)."""
        n = len(volts)
        air = self._air_buffer(n)
        source = "sensor"
        if self.model is not None:
            _, ok = self.model.predict_air_xy(volts, out=air)
            if ok is None:
                return air, source
        else:
            ok = np.zeros(n, dtype=bool)
        if self._volts_reason(volts):
            return air, ""
        air = air.copy()
        air[:2, ~ok] = math.nan
        if self.physical is not None:
            rest = ~ok
            s, a, residual = self.physical.predict(volts[rest])
            good = residual <= self.cfg.max_physical_residual_v
            idx = np.flatnonzero(rest)[good]
            air[:2, idx] = speed_angle_to_air(s[good], a[good])[:, :2].T
            self.physical_samples += int(good.sum())
            if good.any():
                source = "sensor-physical"
        return air, source

    def _push_sensor_block(
        self, volts: np.ndarray, state: VehicleState, r: tuple, vx: float, vy: float
    ) -> tuple[tuple[float, float, float] | None, str, str]:
        """Puts the block's world wind into the rolling maximum: (the newest sample, the source, "");
        or (None, "", the reason) when the block cannot be used."""
        # world wind = R (air at the sensor + omega x r) + v, as one affine map of the MAST's (x, y): the
        # MAST is planar, so only the horizontal rows of R's first two columns act, and no vertical
        # wind is estimated
        wx, wy, _wz = state.rate_flu_rad_s.tolist()
        h = self.cfg.mast_height_m
        bx, by = wy * h, -wx * h  # omega x (0, 0, h)
        (r00, r01, _), (r10, r11, _), _ = r
        affine = (r00, r01, r00 * bx + r01 * by + vx, r10, r11, r10 * bx + r11 * by + vy)
        if self.model is not None:  # the common case in one call: every sample in the network's range
            stats = self.model.world_block_stats(volts, affine, self.cfg.window_samples)
            if stats is not None:
                reason = self._frozen_reason(volts)
                if reason:
                    return None, "", reason
                self.filter.push_stats(stats.samples, stats.top_m_s, stats.sum_x_m_s, stats.sum_y_m_s)
                return (stats.newest_x_m_s, stats.newest_y_m_s, 0.0), "sensor", ""
        wind, source = self._wind_from_volts(volts, affine)
        if not source:
            return None, "", self._volts_reason(volts)
        reason = self._frozen_reason(volts)
        if reason:
            return None, "", reason
        if wind is None:
            return (
                None,
                "",
                (
                    "every sample outside the sensor model's range and unsolved by its physical inversion "
                    "(an uncalibrated unit, or noise far above the calibration's)"
                ),
            )
        return self.filter.push_columns(wind), source, ""

    def update(self, block: DaqBlock | None, state: VehicleState) -> WindEstimate:
        """The wind estimate for this tick. Never raises on bad data: returns ``valid=False``."""
        if block is None:
            return self.invalid(state, "no DAQ block")
        reason = self._sequence_reason(block)
        if block.seq >= 0:  # an empty block that has a number was delivered: no gap after it
            self._last_seq = block.seq
        if reason:
            return self.invalid(state, reason)
        volts = block.volts
        r = state.kinematics.rot_rows
        vx, vy, vz = state.vel_enu_m_s.tolist()
        if self.source == "truth":
            reason = self._volts_reason(volts)
            if not reason and block.truth_wind_enu_m_s is None:
                reason = "this DAQ has no ground truth (truth needs the simulator)"
            if reason:
                return self.invalid(state, reason)
            raw = self.filter.push_columns(block.truth_wind_enu_m_s.T)  # the newest sample, unfiltered
            source = "truth"
        else:
            raw, source, reason = self._push_sensor_block(volts, state, r, vx, vy)
            if reason:
                return self.invalid(state, reason)
        filtered = self.filter.value()
        fx, fy, fz = filtered.tolist()
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):  # e.g. a degenerate output
            self.filter.reset()
            return self.invalid(state, "the sensor model gave a non-finite wind; filter restarted")
        self.history.push(filtered)
        self._last_valid_t = float(block.t_s[-1])
        return WindEstimate(
            t_s=state.t_s,
            wind_enu_m_s=filtered,
            air_rel_flu_m_s=state.kinematics.to_body((fx - vx, fy - vy, fz - vz)),  # the air, relative
            valid=True,
            source=source,
            raw_wind_enu_m_s=np.array(raw),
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
