"""Wind profiles: the wind velocity (world ENU) as a pure function of time.

``NoWind`` and ``ConstantWind`` are the trivial profiles; ``StepGust`` is the paper's step-like gust
(Low, Slope, High with a dip) with optional turbulence, ``GustRanges`` what it is drawn from, and
``BatchedGusts`` its batched twin (one gust per vehicle, for training). Randomness is drawn once, at
construction, from a passed-in ``numpy.random.Generator``, so a profile answers the same for the same
time whatever the order of queries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from flowdrone_app.config.models import MissionConfig
from flowdrone_app.core.batch import Mask, as_mask
from sim import sim_kernel


class WindProfile(Protocol):
    def velocity_enu_m_s(self, t_s: float) -> np.ndarray: ...

    def velocity_xyz(self, t_s: float) -> tuple[float, float, float]:
        """:meth:`velocity_enu_m_s` as three floats (the physics step asks 240 times a second)."""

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

    def velocity_xyz(self, t_s: float) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        return np.zeros((len(t_s), 3))


@dataclass(frozen=True)
class ConstantWind:
    wind_enu_m_s: tuple[float, float, float]

    def velocity_enu_m_s(self, t_s: float) -> np.ndarray:
        return np.array(self.wind_enu_m_s, dtype=float)

    def velocity_xyz(self, t_s: float) -> tuple[float, float, float]:
        w = self.wind_enu_m_s
        return (float(w[0]), float(w[1]), float(w[2]))

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        return np.tile(np.array(self.wind_enu_m_s, dtype=float), (len(t_s), 1))


@dataclass(frozen=True)
class Turbulence:
    """Ornstein-Uhlenbeck speed fluctuation, sampled on a fixed grid and linearly interpolated."""

    samples_m_s: np.ndarray  # float64, contiguous (made so here): what numpy.interp and the C kernel read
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
        noise = (rng.standard_normal(n) * std_m_s * math.sqrt(1 - a * a)).tolist()
        x = rng.standard_normal() * std_m_s
        out = [x]
        for v in noise[1:]:  # plain floats: the same arithmetic as numpy's scalars, a tenth of the cost
            x = a * x + v
            out.append(x)
        return cls(np.array(out), dt_s)

    def __post_init__(self) -> None:
        object.__setattr__(self, "samples_m_s", np.ascontiguousarray(self.samples_m_s, dtype=float))
        object.__setattr__(self, "_list", self.samples_m_s.tolist())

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
    _high_start_s: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.slope_m_s2 <= 0:
            raise ValueError(f"slope_m_s2 must be positive, got {self.slope_m_s2}")
        object.__setattr__(self, "_unit", tuple(direction_unit(self.direction_deg).tolist()))
        high = self.start_s + max(self.top_m_s - self.base_m_s, 0.0) / self.slope_m_s2
        object.__setattr__(self, "_high_start_s", high)

    @property
    def high_start_s(self) -> float:
        """When High begins: the end of the slope."""
        return self._high_start_s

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
        return np.array(self.velocity_xyz(t_s))

    def velocity_xyz(self, t_s: float) -> tuple[float, float, float]:
        speed = self.speed_m_s(t_s)
        if self.turbulence is not None and self.top_m_s > 0.0:
            speed = max(speed + self.turbulence.at(t_s) * speed / self.top_m_s, 0.0)
        return (self._unit[0] * speed, self._unit[1] * speed, 0.0)

    def kernel_spec(self) -> tuple[object, ...]:
        """What the simulator's C kernel evaluates :meth:`velocity_xyz` from (``sim/_sim_kernel.c``
        ``gust_at``, held to it bit for bit by tests/test_sim_kernel.py)."""
        turb = self.turbulence
        return (
            self.start_s,
            self.base_m_s,
            self.top_m_s,
            self.slope_m_s2,
            self._high_start_s,
            self.dip_start_after_high_s,
            self.dip_depth_m_s,
            self.dip_duration_s,
            self.end_s,
            self._unit[0],
            self._unit[1],
            None if turb is None else turb.samples_m_s,
            1.0 if turb is None else turb.dt_s,
        )

    def speeds_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """Mean speed at each time, vectorized (same as :meth:`speed_m_s`). Times that all lie within
        one phase (Low, or High away from the dip) are answered without the other phases' arithmetic:
        the same values, bit for bit, at a fraction of the cost (the DAQ asks every tick)."""
        t = np.asarray(t_s, dtype=float)
        steady = self._steady_speed(t)
        return self._speeds_any(t) if steady is None else np.full(len(t), steady)

    def _steady_speed(self, t: np.ndarray) -> float | None:
        """The one mean speed at all of the times ``t`` (n,) where they lie within Low, or within High
        away from the dip; None otherwise (or for no times, or a NaN among them)."""
        if t.ndim != 1 or not len(t):
            return None
        times = t.tolist()  # min and max of a few floats: cheaper in Python than numpy's reductions
        if math.isnan(sum(times)):
            return None
        first, last = min(times), max(times)
        if last < self.start_s or first >= self.end_s:  # Low
            return max(self.base_m_s, 0.0)
        high_t = self.high_start_s
        dip_t0 = high_t + self.dip_start_after_high_s  # the dip's test below, as _speeds_any has it
        no_dip = self.dip_duration_s <= 0.0 or last < dip_t0 or first - dip_t0 >= self.dip_duration_s
        if first >= high_t and last < self.end_s and no_dip:  # High, outside the dip
            return max(self.top_m_s, 0.0)
        return None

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
        t = np.asarray(t_s, dtype=float)
        steady = self._steady_speed(t)
        kernel = sim_kernel.module()
        if steady is not None and kernel is not None:  # the same arithmetic in C, bit for bit
            out = np.empty((len(t), 3))
            turb = self.turbulence if self.top_m_s > 0.0 else None  # still air stays still
            kernel.steady_wind(
                out,
                np.ascontiguousarray(t),
                steady,
                self.top_m_s,
                self._unit[0],
                self._unit[1],
                None if turb is None else turb.samples_m_s,
                1.0 if turb is None else turb.dt_s,
            )
            return out
        # a steady mean speed stays a number: numpy broadcasts it, value for value as the full array
        speed: float | np.ndarray = self._speeds_any(t) if steady is None else steady
        if self.turbulence is not None and self.top_m_s > 0.0:
            speed = np.maximum(speed + self.turbulence.at_many(t) * speed / self.top_m_s, 0.0)
        out = np.zeros((len(t), 3))
        np.multiply(self._unit[0], speed, out=out[:, 0])
        np.multiply(self._unit[1], speed, out=out[:, 1])
        return out

    @classmethod
    def draw(cls, rng: np.random.Generator, ranges: GustRanges, duration_s: float) -> StepGust:
        """One gust from ``ranges`` (a pair is drawn uniformly, a number is fixed), with its turbulence
        sampled over ``duration_s``. Draws in the order direction, start, base, top, slope, dip start,
        dip depth, dip duration, then the turbulence: the same ranges and generator give the same gust."""
        pick = ranges.draw_one
        direction = pick(rng, ranges.direction_deg)
        start = pick(rng, ranges.start_s)
        base = pick(rng, ranges.base_m_s)
        top = pick(rng, ranges.top_m_s)
        slope = pick(rng, ranges.slope_m_s2)
        dip_start = pick(rng, ranges.dip_start_after_high_s)
        dip_depth = pick(rng, ranges.dip_depth_m_s)
        dip_duration = pick(rng, ranges.dip_duration_s)
        return cls(
            start_s=start,
            base_m_s=base,
            top_m_s=top,
            slope_m_s2=slope,
            direction_deg=direction,
            dip_start_after_high_s=dip_start,
            dip_depth_m_s=dip_depth,
            dip_duration_s=dip_duration,
            end_s=pick(rng, ranges.end_s),
            turbulence=Turbulence.sample(
                rng, pick(rng, ranges.turbulence_m_s), ranges.turbulence_time_s, duration_s
            ),
        )


Range = float | tuple[float, float]  # a fixed value, or (low, high) drawn uniformly


@dataclass(frozen=True, slots=True)
class GustRanges:
    """What a gust is drawn from: the one definition of the gust's ranges, for flights and training.

    Each field is a number (fixed) or a pair ``(low, high)`` (uniform). The stages follow
    :class:`StepGust`: Low (``base_m_s``) until ``start_s``, Slope at ``slope_m_s2`` up to ``top_m_s``,
    High with one dip, back to Low at ``end_s``; toward ``direction_deg`` (from +X, CCW). Turbulence: an
    Ornstein-Uhlenbeck speed component of std ``turbulence_m_s`` (at the top speed, scaled by mean speed /
    top speed) and correlation time ``turbulence_time_s``; 0 turns it off. ``StepGust.draw`` draws one
    gust, ``BatchedGusts.resample`` one per vehicle.
    """

    start_s: Range = 12.0
    base_m_s: Range = 0.0
    top_m_s: Range = 5.0
    slope_m_s2: Range = (5.0, 10.0)
    direction_deg: Range = 0.0
    dip_depth_m_s: Range = 0.0
    dip_duration_s: Range = 0.0
    dip_start_after_high_s: Range = math.inf
    end_s: Range = math.inf
    turbulence_m_s: Range = 0.0
    turbulence_time_s: float = 0.5

    @classmethod
    def from_mission(cls, mission: MissionConfig) -> GustRanges:
        """The mission's gust: fixed start (``calm_time_s``), top speed and direction, the rest from
        ``mission.gust``'s ranges (``config.models.GustConfig``, where the user sets them)."""
        g = mission.gust
        return cls(
            start_s=mission.calm_time_s,
            base_m_s=(g.base_speed_m_s[0], g.base_speed_m_s[1]),
            top_m_s=mission.peak_speed_m_s,
            slope_m_s2=(g.slope_m_s2[0], g.slope_m_s2[1]),
            direction_deg=mission.direction_deg,
            dip_depth_m_s=(g.dip_depth_m_s[0], g.dip_depth_m_s[1]),
            dip_duration_s=(g.dip_duration_s[0], g.dip_duration_s[1]),
            dip_start_after_high_s=(g.dip_start_after_high_s[0], g.dip_start_after_high_s[1]),
            turbulence_m_s=g.turbulence_m_s,
            turbulence_time_s=g.turbulence_time_s,
        )

    @staticmethod
    def bounds(value: Range) -> tuple[float, float]:
        return (float(value), float(value)) if isinstance(value, int | float) else value

    @staticmethod
    def draw_one(rng: np.random.Generator, value: Range) -> float:
        """A pair is drawn (even a degenerate one: the generator moves on alike), a number is kept."""
        if isinstance(value, int | float):
            return float(value)
        lo, hi = value
        if lo > hi:
            raise ValueError(f"range ({lo}, {hi}) has low > high")
        return float(rng.uniform(lo, hi))


def _draw(rng: np.random.Generator, value: Range, m: int) -> np.ndarray:
    lo, hi = GustRanges.bounds(value)
    if lo > hi:
        raise ValueError(f"range ({lo}, {hi}) has low > high")
    return np.full(m, float(lo)) if lo == hi else rng.uniform(lo, hi, size=m)


class BatchedGusts:
    """Per-vehicle step-like gusts (``StepGust`` semantics), optionally turbulent.

    ``velocities_enu_m_s(t_s)`` is a pure function of each vehicle's time and of the turbulence state;
    the turbulence (one Ornstein-Uhlenbeck speed per vehicle) moves only in :meth:`advance_turbulence`,
    which the caller runs once per physics step or once per control tick (the turbulence is then held
    over the tick). Starts calm (no gust) until :meth:`resample` or :meth:`set_from_step_gust`, the only
    ways to change the parameters: the per-vehicle parameter arrays are read-only.
    """

    _PARAMS = (
        "start_s",
        "base_m_s",
        "top_m_s",
        "slope_m_s2",
        "direction_deg",
        "dip_depth_m_s",
        "dip_duration_s",
        "dip_start_after_high_s",
        "end_s",
        "turbulence_std_m_s",
        "turbulence_time_s",
    )

    def __init__(self, n: int) -> None:
        self.n = n
        calm = {
            "start_s": math.inf,
            "slope_m_s2": 1.0,
            "dip_start_after_high_s": math.inf,
            "end_s": math.inf,
            "turbulence_time_s": 0.5,
        }
        self._set(np.ones(n, dtype=bool), {name: calm.get(name, 0.0) for name in self._PARAMS})
        self.turbulence_m_s = np.zeros(n)  # the current Ornstein-Uhlenbeck value (at the top speed), m/s

    def _set(self, m: np.ndarray, values: dict[str, np.ndarray | float]) -> None:
        for name, v in values.items():
            arr = np.array(getattr(self, name, np.zeros(self.n)), dtype=float)
            arr[m] = v
            arr.flags.writeable = False
            setattr(self, name, arr)
        # derived per-vehicle constants, for velocities_enu_m_s
        self.high_start_s = self.start_s + np.maximum(self.top_m_s - self.base_m_s, 0.0) / self.slope_m_s2
        self.high_start_s.flags.writeable = False
        self._dip_start_s = self.high_start_s + self.dip_start_after_high_s
        self._has_dip = self.dip_duration_s > 0.0
        self._turbulent = (self.turbulence_std_m_s > 0.0) & (self.top_m_s > 0.0)
        a = np.radians(self.direction_deg)
        self._unit_x, self._unit_y = np.cos(a), np.sin(a)

    @classmethod
    def from_step_gust(cls, gust: StepGust, n: int) -> BatchedGusts:
        """N copies of one ``StepGust`` (its mean profile: a sampled ``Turbulence`` is not carried over)."""
        out = cls(n)
        out.set_from_step_gust(None, gust)
        return out

    def set_from_step_gust(self, mask: Mask, gust: StepGust) -> None:
        m = as_mask(mask, self.n)
        values: dict[str, np.ndarray | float] = {name: getattr(gust, name) for name in self._PARAMS[:9]}
        self._set(m, {**values, "turbulence_std_m_s": 0.0})
        self.turbulence_m_s[m] = 0.0

    def resample(self, mask: Mask, rng: np.random.Generator, ranges: GustRanges) -> None:
        """Draw new gusts for the masked vehicles (for envs that reset)."""
        m = as_mask(mask, self.n)
        k = int(m.sum())
        values: dict[str, np.ndarray | float] = {
            name: _draw(rng, getattr(ranges, name), k) for name in self._PARAMS[:9]
        }
        if (values["slope_m_s2"] <= 0.0).any():  # type: ignore[operator]
            raise ValueError(f"slope_m_s2 must be positive, got range {ranges.slope_m_s2}")
        std = _draw(rng, ranges.turbulence_m_s, k)
        self._set(m, {**values, "turbulence_std_m_s": std, "turbulence_time_s": ranges.turbulence_time_s})
        self.turbulence_m_s[m] = rng.standard_normal(k) * std  # stationary start

    def advance_turbulence(self, dt_s: float, rng: np.random.Generator) -> None:
        """One exact Ornstein-Uhlenbeck step of ``dt_s`` for every vehicle."""
        a = np.exp(-dt_s / self.turbulence_time_s)
        noise = rng.standard_normal(self.n) * self.turbulence_std_m_s * np.sqrt(1.0 - a * a)
        self.turbulence_m_s = a * self.turbulence_m_s + noise

    def speeds_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """Mean speed (N,) of each vehicle's gust at its time ``t_s`` (N,), as ``StepGust.speed_m_s``."""
        t = np.asarray(t_s, dtype=float)
        high_t = self.high_start_s
        speed = np.where(t < high_t, self.base_m_s + self.slope_m_s2 * (t - self.start_s), self.top_m_s)
        dip_t = t - self._dip_start_s
        in_dip = self._has_dip & (dip_t >= 0.0) & (dip_t < self.dip_duration_s) & (t >= high_t)
        if in_dip.any():
            phase = np.where(in_dip, dip_t, 0.0) / np.where(in_dip, self.dip_duration_s, 1.0)
            dip = self.dip_depth_m_s * 0.5 * (1 - np.cos(2 * math.pi * phase))
            speed = np.where(in_dip, speed - dip, speed)
        speed = np.where((t < self.start_s) | (t >= self.end_s), self.base_m_s, speed)
        return np.maximum(speed, 0.0)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """Wind (N, 3) ENU, m/s, of each vehicle at its own time ``t_s`` (N,): a ``WindFn``."""
        speed = self.speeds_m_s(t_s)
        turbulent = self._turbulent
        if turbulent.any():
            gain = np.where(turbulent, speed / np.where(turbulent, self.top_m_s, 1.0), 0.0)
            speed = np.where(turbulent, np.maximum(speed + self.turbulence_m_s * gain, 0.0), speed)
        out = np.zeros((self.n, 3))
        out[:, 0] = self._unit_x * speed
        out[:, 1] = self._unit_y * speed
        return out
