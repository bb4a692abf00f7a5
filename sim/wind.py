"""Wind profiles: the wind velocity (world ENU) as a pure function of time.

``NoWind`` and ``ConstantWind`` are the trivial profiles; ``StepGust`` is the paper's step-like gust
(Low, Slope, High with a dip) with optional turbulence. Randomness is drawn once, at construction,
from a passed-in ``numpy.random.Generator``, so a profile answers the same for the same time whatever
the order of queries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class WindProfile(Protocol):
    def velocity_enu_m_s(self, t_s: float) -> np.ndarray: ...

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """The wind (n, 3) at each of the times ``t_s`` (n,), vectorized."""


def direction_unit(direction_deg: float) -> np.ndarray:
    """Unit vector (ENU, horizontal) of a wind blowing toward ``direction_deg`` (from +X, CCW)."""
    a = math.radians(direction_deg)
    return np.array([math.cos(a), math.sin(a), 0.0])


@dataclass(frozen=True)
class NoWind:
    def velocity_enu_m_s(self, t_s: float) -> np.ndarray:
        return np.zeros(3)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        return np.zeros((len(t_s), 3))


@dataclass(frozen=True)
class ConstantWind:
    wind_enu_m_s: tuple[float, float, float]

    def velocity_enu_m_s(self, t_s: float) -> np.ndarray:
        return np.array(self.wind_enu_m_s, dtype=float)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        return np.tile(np.array(self.wind_enu_m_s, dtype=float), (len(t_s), 1))


@dataclass(frozen=True)
class Turbulence:
    """Ornstein-Uhlenbeck speed fluctuation, sampled on a fixed grid and linearly interpolated."""

    samples_m_s: np.ndarray
    dt_s: float

    @classmethod
    def sample(
        cls,
        rng: np.random.Generator,
        std_m_s: float,
        time_const_s: float,
        duration_s: float,
        dt_s: float = 0.01,
    ) -> Turbulence:
        n = math.ceil(duration_s / dt_s) + 2
        if std_m_s <= 0.0:
            return cls(np.zeros(n), dt_s)
        a = math.exp(-dt_s / time_const_s)
        noise = rng.standard_normal(n) * std_m_s * math.sqrt(1 - a * a)
        out = np.empty(n)
        out[0] = rng.standard_normal() * std_m_s
        for i in range(1, n):
            out[i] = a * out[i - 1] + noise[i]
        return cls(out, dt_s)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_list", [float(v) for v in self.samples_m_s])

    def at(self, t_s: float) -> float:
        s: list[float] = self._list  # type: ignore[attr-defined]
        x = t_s / self.dt_s
        i = int(x)
        if i < 0:
            return s[0]
        if i >= len(s) - 1:
            return s[-1]
        f = x - i
        return s[i] * (1 - f) + s[i + 1] * f

    def at_many(self, t_s: np.ndarray) -> np.ndarray:
        grid = self.__dict__.get("_grid")
        if grid is None:  # built once: the sample instants of the grid
            grid = np.arange(len(self.samples_m_s)) * self.dt_s
            object.__setattr__(self, "_grid", grid)
        return np.interp(t_s, grid, self.samples_m_s)


@dataclass(frozen=True)
class StepGust:
    """The paper's step-like gust along a fixed horizontal direction.

    Low: ``base_m_s`` until ``start_s``; Slope: rises at ``slope_m_s2`` to ``top_m_s``; High: holds
    ``top_m_s`` with one smooth dip of ``dip_depth_m_s`` lasting ``dip_duration_s``, starting
    ``dip_start_after_high_s`` after High begins; back to Low at ``end_s`` (if given). Turbulence, if any,
    scales with the mean speed (still air stays still).
    """

    start_s: float
    base_m_s: float
    top_m_s: float
    slope_m_s2: float
    direction_deg: float = 0.0
    dip_start_after_high_s: float = math.inf
    dip_depth_m_s: float = 0.0
    dip_duration_s: float = 0.0
    end_s: float = math.inf
    turbulence: Turbulence | None = None
    _unit: tuple[float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.slope_m_s2 <= 0:
            raise ValueError(f"slope_m_s2 must be positive, got {self.slope_m_s2}")
        object.__setattr__(self, "_unit", tuple(direction_unit(self.direction_deg).tolist()))

    @property
    def high_start_s(self) -> float:
        return self.start_s + max(self.top_m_s - self.base_m_s, 0.0) / self.slope_m_s2

    def speed_m_s(self, t_s: float) -> float:
        """Mean speed (no turbulence) at ``t_s``."""
        if t_s < self.start_s or t_s >= self.end_s:
            return self.base_m_s
        high_t = self.high_start_s
        if t_s < high_t:
            return self.base_m_s + self.slope_m_s2 * (t_s - self.start_s)
        speed = self.top_m_s
        dip_t = t_s - (high_t + self.dip_start_after_high_s)
        if self.dip_duration_s > 0.0 and 0.0 <= dip_t < self.dip_duration_s:
            speed -= self.dip_depth_m_s * 0.5 * (1 - math.cos(2 * math.pi * dip_t / self.dip_duration_s))
        return max(speed, 0.0)

    def velocity_enu_m_s(self, t_s: float) -> np.ndarray:
        speed = self.speed_m_s(t_s)
        if self.turbulence is not None and self.top_m_s > 0.0:
            speed = max(speed + self.turbulence.at(t_s) * speed / self.top_m_s, 0.0)
        return np.array((self._unit[0] * speed, self._unit[1] * speed, 0.0))

    def speeds_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """Mean speed at each time, vectorized (same as :meth:`speed_m_s`). Times that all lie within
        one phase (Low, or High away from the dip) are answered without the other phases' arithmetic:
        the same values, bit for bit, at a fraction of the cost (the DAQ asks every tick)."""
        t = np.asarray(t_s, dtype=float)
        if t.ndim == 1 and len(t):
            first, last = float(t.min()), float(t.max())
            if last < self.start_s or first >= self.end_s:  # Low
                return np.full(len(t), max(self.base_m_s, 0.0))
            high_t = self.high_start_s
            dip_t0 = high_t + self.dip_start_after_high_s  # the dip's test below, as _speeds_any has it
            no_dip = self.dip_duration_s <= 0.0 or last < dip_t0 or first - dip_t0 >= self.dip_duration_s
            if first >= high_t and last < self.end_s and no_dip:  # High, outside the dip
                return np.full(len(t), max(self.top_m_s, 0.0))
        return self._speeds_any(t)

    def _speeds_any(self, t: np.ndarray) -> np.ndarray:
        high_t = self.high_start_s
        speed = np.where(t < high_t, self.base_m_s + self.slope_m_s2 * (t - self.start_s), self.top_m_s)
        if self.dip_duration_s > 0.0:
            dip_t = t - (high_t + self.dip_start_after_high_s)
            in_dip = (dip_t >= 0.0) & (dip_t < self.dip_duration_s) & (t >= high_t)
            dip = self.dip_depth_m_s * 0.5 * (1 - np.cos(2 * math.pi * dip_t / self.dip_duration_s))
            speed = np.where(in_dip, speed - dip, speed)
        speed = np.where((t < self.start_s) | (t >= self.end_s), self.base_m_s, speed)
        return np.maximum(speed, 0.0)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        speed = self.speeds_m_s(t_s)
        if self.turbulence is not None and self.top_m_s > 0.0:
            speed = np.maximum(speed + self.turbulence.at_many(np.asarray(t_s)) * speed / self.top_m_s, 0.0)
        out = np.zeros((len(speed), 3))
        np.multiply(self._unit[0], speed, out=out[:, 0])
        np.multiply(self._unit[1], speed, out=out[:, 1])
        return out

    @classmethod
    def randomized(
        cls,
        rng: np.random.Generator,
        *,
        start_s: float,
        top_m_s: float,
        direction_deg: float,
        base_range_m_s: tuple[float, float],
        slope_range_m_s2: tuple[float, float],
        dip_depth_range_m_s: tuple[float, float],
        dip_duration_range_s: tuple[float, float],
        dip_start_range_s: tuple[float, float],
        turbulence_m_s: float,
        turbulence_time_s: float,
        duration_s: float,
        end_s: float = math.inf,
    ) -> StepGust:
        """Draw one gust from the given ranges (each ``(low, high)``)."""
        return cls(
            start_s=start_s,
            base_m_s=float(rng.uniform(*base_range_m_s)),
            top_m_s=top_m_s,
            slope_m_s2=float(rng.uniform(*slope_range_m_s2)),
            direction_deg=direction_deg,
            dip_start_after_high_s=float(rng.uniform(*dip_start_range_s)),
            dip_depth_m_s=float(rng.uniform(*dip_depth_range_m_s)),
            dip_duration_s=float(rng.uniform(*dip_duration_range_s)),
            end_s=end_s,
            turbulence=Turbulence.sample(rng, turbulence_m_s, turbulence_time_s, duration_s),
        )
