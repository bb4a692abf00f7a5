"""The paper's wind filter (Sec. IV-B): rolling maximum over the last 0.1 s, and the policy's history.

Pure and stateful only in its explicit buffers. ``RollingWindFilter`` takes world-frame wind samples
(1 kHz) and gives, per control tick, the wind whose horizontal speed is the maximum over the window
and whose direction is that of the window's mean vector: for the paper's steady +X gust this is the
rolling maximum of the X component; for gusts from any direction it keeps the direction stable.
``WindHistory`` keeps the filtered value of every tick and returns the current one and four earlier
ones, five ticks apart (about 0.5 s at 40 Hz), as the residual policy takes them.

Both run every control tick, so they keep preallocated ring buffers and cost a handful of numpy
calls per tick whatever the block size (see ``benchmarks/bench_estimator.py``).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


class RollingWindFilter:
    """The rolling maximum over the newest ``window_samples`` samples, kept per block.

    The control loop pushes one block per tick (25 samples at 1 kHz / 40 Hz), so the filter keeps
    each block's maximum speed and vector sum and combines the newest blocks that together cover the
    window: exactly the last 100 samples at 25 per tick. With uneven blocks the oldest block taken
    counts whole (the window then reaches up to one block further back), and a block longer than the
    window counts by its last ``window_samples`` samples. Three numpy calls per push, none per value.
    """

    def __init__(self, window_samples: int = 100) -> None:
        if window_samples < 1:
            raise ValueError(f"window_samples must be >= 1, got {window_samples}")
        self.window_samples = window_samples
        self.reset()

    def reset(self) -> None:
        # per block, oldest first: (samples, max horizontal speed, sum x, sum y, sum z)
        self._blocks: deque[tuple[int, float, float, float, float]] = deque()
        self._count = 0  # samples in the kept blocks

    @property
    def full(self) -> bool:
        return self._count >= self.window_samples

    def push(self, wind_enu_m_s: np.ndarray) -> None:
        """Add one block of samples (n, 3) in time order."""
        self.push_columns(np.atleast_2d(wind_enu_m_s).T)

    def push_columns(self, wind_enu_m_s: np.ndarray) -> tuple[float, float, float] | None:
        """Add one block as columns: (3, n) x/y/z, or (2, n) x/y with no vertical wind (the planar MAST).
        Returns the block's newest sample (x, y, z), None for an empty block. The block's maximum speed
        and sums are taken in plain Python over its rows (C-level map/max/sum): cheaper than whole-array
        numpy calls on 25 samples, and this runs every control tick."""
        rows = wind_enu_m_s.tolist()
        n = len(rows[0])
        if n == 0:
            return None
        if n > self.window_samples:  # only the newest window's worth can matter
            rows = [r[n - self.window_samples :] for r in rows]
            n = self.window_samples
        wx, wy = rows[0], rows[1]
        z = rows[2] if len(rows) == 3 else None
        self.push_stats(n, max(map(math.hypot, wx, wy)), sum(wx), sum(wy), sum(z) if z is not None else 0.0)
        return wx[-1], wy[-1], z[-1] if z is not None else 0.0

    def push_stats(self, n: int, top_m_s: float, sum_x: float, sum_y: float, sum_z: float = 0.0) -> None:
        """Add one block by its statistics: ``n`` samples (at most the window), their maximum
        horizontal speed and the sums of their x, y, z (what :meth:`push_columns` computes)."""
        if n <= 0:
            return
        self._blocks.append((n, top_m_s, sum_x, sum_y, sum_z))
        self._count += n
        while self._count - self._blocks[0][0] >= self.window_samples:  # the rest still covers it
            self._count -= self._blocks.popleft()[0]

    def value(self) -> np.ndarray:
        """Filtered wind (3,), world frame: max horizontal speed over the window, mean direction."""
        if not self._blocks:
            return np.full(3, math.nan)
        top = sx = sy = sz = 0.0
        for _n, t, x, y, z in self._blocks:
            top = t if t > top else top
            sx += x
            sy += y
            sz += z
        m = math.hypot(sx, sy)
        mz = sz / self._count
        if not m > 1e-9 * self._count:  # also NaN
            if math.isnan(m) or math.isnan(top):
                return np.full(3, math.nan)
            return np.array([0.0, 0.0, mz])
        return np.array([top * sx / m, top * sy / m, mz])


class WindHistory:
    """Current filtered wind and ``n - 1`` earlier ones, ``spacing_ticks`` apart."""

    def __init__(self, n: int = 5, spacing_ticks: int = 5) -> None:
        if n < 1 or spacing_ticks < 1:
            raise ValueError(f"WindHistory needs n >= 1 and spacing_ticks >= 1, got {n}, {spacing_ticks}")
        self.n = n
        self.spacing_ticks = spacing_ticks
        self._size = (n - 1) * spacing_ticks + 1
        self._ring = np.zeros((self._size, 3))
        self._index: dict[tuple[int, int], np.ndarray] = {}  # (head, stored) -> rows, newest first
        self.reset()

    def reset(self) -> None:
        self._count = 0  # ticks pushed (not saturating)
        self._head = 0  # the slot the next push writes

    @property
    def count(self) -> int:
        """Ticks pushed since the last reset."""
        return self._count

    def push(self, wind_enu_m_s: np.ndarray) -> None:
        self._ring[self._head] = wind_enu_m_s
        self._head = (self._head + 1) % self._size
        self._count += 1

    def values(self) -> np.ndarray:
        """(n, 3): newest first; before enough ticks exist, the oldest available repeats."""
        if self._count == 0:
            return np.full((self.n, 3), math.nan)
        stored = min(self._count, self._size)
        key = (self._head, stored)
        idx = self._index.get(key)
        if idx is None:
            newest = self._head - 1
            steps = [min(i * self.spacing_ticks, stored - 1) for i in range(self.n)]
            idx = self._index[key] = np.array([(newest - k) % self._size for k in steps], dtype=np.intp)
        return self._ring.take(idx, axis=0)
