"""A synthetic MAST: the five hot-wire voltages a real unit would put on the MCC118's inputs.

Static response from :mod:`flowdrone_app.sensing.mast_model` (King's law per element, Jorgensen
directional response with the tower's lee asymmetry), with each element's own constants; then the
sensor's dynamics, noise, drift and the ADC:

* dynamics: the overdamped response measured in the paper, -3 dB at 570 Hz, as two equal real poles
  (``f_pole = 570 Hz / sqrt(sqrt(2) - 1)``). At 1 kHz sampling each pole decays by exp(-5.6) per sample,
  so the exact response to a sample-and-hold input is a 3-tap FIR to within 1e-4 (computed below);
* white noise (``noise_v`` rms) and a slow Ornstein-Uhlenbeck drift of each channel's offset;
* MCC118 ADC: +-10 V range, 12 bits (4.88 mV per count), saturating at the rails.

Driven by the air velocity relative to the sensor in the body frame (wind minus the vehicle's
velocity, rotated into the body), so in flight it senses the vehicle's own motion as well as the wind.
A MAST unit is a physical object: ``SyntheticMast.unit(serial)`` always gives the same constants for
the same serial; the noise comes from the generator passed in.

Where the simulator's C kernel is built (``sim.sim_kernel``), :meth:`SyntheticMast.sample` runs in it:
the same arithmetic with libm's transcendental functions instead of numpy's, the same draws from the
generator in the same order; numpy stays the reference (tests/test_sim_kernel.py holds the two together).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim import sim_kernel
from flowdrone_app.sensing.mast_model import (
    N_ELEMENTS,
    NOMINAL_AZIMUTHS_RAD,
    MastParams,
    air_to_speed_angle,
    element_volts,
)

SAMPLE_RATE_HZ = 1000.0
BANDWIDTH_HZ = 570.0
ADC_RANGE_V = 10.0
ADC_BITS = 12


def fir_taps(bandwidth_hz: float, sample_rate_hz: float, n_taps: int = 3) -> np.ndarray:
    """Taps of two equal real poles (overdamped, -3 dB at ``bandwidth_hz``) driven by a held input."""
    tau = 1.0 / (2 * math.pi * bandwidth_hz / math.sqrt(math.sqrt(2.0) - 1.0))
    dt = 1.0 / sample_rate_hz

    def step(t: float) -> float:  # unit step response of 1 / (tau s + 1)^2
        return 0.0 if t <= 0 else 1.0 - math.exp(-t / tau) * (1.0 + t / tau)

    taps = np.array([step((j + 1) * dt) - step(j * dt) for j in range(n_taps)])
    return taps / taps.sum()


@dataclass(frozen=True)
class MastNoise:
    noise_v: float = 0.003
    drift_v: float = 0.002
    drift_time_s: float = 60.0


class SyntheticMast:
    """Voltages of a synthetic MAST unit at 1 kHz. Stateful (filter history, drift): one per flight."""

    def __init__(
        self,
        params: MastParams,
        rng: np.random.Generator,
        noise: MastNoise | None = None,
        sample_rate_hz: float = SAMPLE_RATE_HZ,
        bandwidth_hz: float = BANDWIDTH_HZ,
        kernel: bool = True,
    ) -> None:
        """``kernel`` False: numpy even where the C kernel is built (the reference)."""
        self.params = params
        self.noise = noise or MastNoise()
        self.sample_rate_hz = sample_rate_hz
        self._rng = rng
        self._taps = fir_taps(bandwidth_hz, sample_rate_hz)
        self._history: np.ndarray | None = None  # last (n_taps - 1) static samples
        n = self.noise
        # the channels' offsets, plain floats (five of them, advanced once a block: cheaper than an array)
        self._drift: Sequence[float] = (
            rng.normal(0.0, n.drift_v, N_ELEMENTS).tolist() if n.drift_v > 0 else [0.0] * N_ELEMENTS
        )
        self._drift_a = math.exp(-1.0 / (sample_rate_hz * n.drift_time_s))
        self._lsb_v = 2 * ADC_RANGE_V / 2**ADC_BITS
        kmod = sim_kernel.module() if kernel and len(self._taps) == 3 else None
        consts = np.ascontiguousarray(
            [
                params.azimuth_rad,
                params.king_a_v2,
                params.king_b,
                params.king_n,
                params.yaw_k,
                params.pitch_h,
                params.lee_factor,
            ],
            dtype=float,
        )
        # the C kernel's unit: these constants and its own filter history
        self._kernel = (
            None if kmod is None else kmod.Mast(consts, self._taps.tolist(), self._lsb_v, ADC_RANGE_V)
        )

    @property
    def kernel(self) -> str:
        """Which implementation samples: "c" (the compiled kernel) or "numpy"."""
        return "c" if self._kernel is not None else "numpy"

    @staticmethod
    def unit_params(serial: int = 1) -> MastParams:
        """The calibration constants of MAST unit ``serial``: each element differs from nominal."""
        g = np.random.default_rng(np.random.SeedSequence([0x4D415354, serial]))
        nom = MastParams.nominal()
        return MastParams(
            azimuth_rad=NOMINAL_AZIMUTHS_RAD + np.radians(g.normal(0.0, 1.0, N_ELEMENTS)),
            king_a_v2=nom.king_a_v2 * g.uniform(0.85, 1.15, N_ELEMENTS),
            king_b=nom.king_b * g.uniform(0.85, 1.15, N_ELEMENTS),
            king_n=nom.king_n + g.uniform(-0.04, 0.04, N_ELEMENTS),
            yaw_k=nom.yaw_k * g.uniform(0.8, 1.2, N_ELEMENTS),
            pitch_h=nom.pitch_h * g.uniform(0.8, 1.2, N_ELEMENTS),
            lee_factor=nom.lee_factor + g.uniform(-0.08, 0.08, N_ELEMENTS),
        )

    @classmethod
    def unit(
        cls, rng: np.random.Generator, serial: int = 1, noise: MastNoise | None = None, kernel: bool = True
    ) -> SyntheticMast:
        return cls(cls.unit_params(serial), rng, noise, kernel=kernel)

    def sample(self, air_rel_flu_m_s: np.ndarray) -> np.ndarray:
        """Voltages (n, 5) for consecutive 1 kHz samples of the relative air velocity (n, 3), body FLU."""
        if self._kernel is not None:
            return self._sample_kernel(np.ascontiguousarray(np.atleast_2d(air_rel_flu_m_s), dtype=float))
        speed, angle, vertical = air_to_speed_angle(air_rel_flu_m_s)
        static = element_volts(self.params, speed, angle, vertical)
        return self._measure(static)

    def sample_steady(self, speed_m_s: float, angle_rad: float, n: int) -> np.ndarray:
        """``n`` samples at a steady tunnel condition (flow toward ``angle_rad`` in the MAST frame)."""
        static = element_volts(self.params, np.full(n, speed_m_s), np.full(n, angle_rad))
        return self._measure(static)

    def _sample_kernel(self, air: np.ndarray) -> np.ndarray:
        """:meth:`sample` in the C kernel: drift, static response, filter, noise and ADC in one pass.

        The numpy path draws the drift's five normals, then the block's noise; a normal of scale ``s``
        is ``0.0 + s z`` draw for draw (``Generator.normal``), so the same standard normals, drawn here
        in one call and scaled in the kernel, give the same bits from the same generator state."""
        n = len(air)
        if n == 0:  # nothing sampled: the filter's history waits for the first real sample
            return np.zeros((0, N_ELEMENTS))
        step = self._drift_step(n)
        an, drift_scale = (1.0, None) if step is None else step
        z = self._rng.standard_normal(N_ELEMENTS * (n + 1) if step is not None else N_ELEMENTS * n)
        out = np.empty((n, N_ELEMENTS))
        self._drift = self._kernel.volts(out, air, self._drift, an, drift_scale, self.noise.noise_v, z)  # type: ignore[union-attr]
        return out

    @property
    def history(self) -> np.ndarray | None:
        """The filter's last two static samples (2, 5), older first; None before the first sample."""
        if self._kernel is not None:
            h = self._kernel.history
            return None if h is None else np.array(h)
        return None if self._history is None else self._history.copy()

    def _advance_drift(self, n: int) -> Sequence[float]:
        """The channels' offsets for a block of ``n`` samples (the Ornstein-Uhlenbeck drift, advanced once
        per block: its time constant, 60 s, is so much longer than a block, 25 ms, that holding it within
        the block changes nothing)."""
        step = self._drift_step(n)
        if step is not None:
            an, scale = step
            kick = self._rng.normal(0.0, scale, N_ELEMENTS).tolist()
            # numpy's elementwise operations, one by one: the same bits
            self._drift = [an * d + k for d, k in zip(self._drift, kick, strict=True)]
        return self._drift

    def _drift_step(self, n: int) -> tuple[float, float] | None:
        """Over a block of ``n`` samples, the drift's decay factor and the scale of its random kick
        (exact discretization of the Ornstein-Uhlenbeck process); None without drift."""
        if not self.noise.drift_v > 0:
            return None
        an = self._drift_a**n
        return an, self.noise.drift_v * math.sqrt(1 - an * an)

    def _measure(self, static: np.ndarray) -> np.ndarray:
        if len(static) == 0:  # nothing sampled: the filter's history waits for the first real sample
            return np.zeros((0, N_ELEMENTS))
        k = len(self._taps) - 1
        hist = self._history if self._history is not None else np.repeat(static[:1], k, axis=0)
        ext = np.concatenate([hist, static], axis=0)
        self._history = ext[-k:]
        n = len(static)
        filtered = self._taps[0] * ext[k : k + n]
        for j in range(1, k + 1):
            filtered += self._taps[j] * ext[k - j : k - j + n]
        drift = self._advance_drift(n)
        v = filtered + drift + self._rng.normal(0.0, self.noise.noise_v, filtered.shape)
        np.divide(v, self._lsb_v, out=v)
        np.round(v, out=v)
        np.multiply(v, self._lsb_v, out=v)
        np.maximum(v, -ADC_RANGE_V, out=v)  # the ADC's rails (np.clip's values, at a third of its cost)
        return np.minimum(v, ADC_RANGE_V - self._lsb_v, out=v)
