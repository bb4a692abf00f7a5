"""The paper's wind filter (Sec. IV-B): rolling maximum over the last 0.1 s, and the policy's history.

Pure and stateful only in its explicit buffers. ``RollingWindFilter`` takes world-frame wind samples
(1 kHz) and gives, per control tick, the wind whose horizontal speed is the maximum over the window
and whose direction is that of the window's mean vector: for the paper's steady +X gust this is the
rolling maximum of the X component; for gusts from any direction it keeps the direction stable.
``WindHistory`` keeps the filtered value of every tick and returns the current one and four earlier
ones, five ticks apart (about 0.5 s at 40 Hz), as the residual policy takes them.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


class RollingWindFilter:
    def __init__(self, window_samples: int = 100) -> None:
        if window_samples < 1:
            raise ValueError(f"window_samples must be >= 1, got {window_samples}")
        self.window_samples = window_samples
        self.reset()

    def reset(self) -> None:
        self._buf = np.zeros((self.window_samples, 3))
        self._count = 0  # samples seen (saturates at the window)
        self._head = 0

    @property
    def full(self) -> bool:
        return self._count >= self.window_samples

    def push(self, wind_enu_m_s: np.ndarray) -> None:
        """Add samples (n, 3) in time order."""
        w = np.atleast_2d(wind_enu_m_s)
        n = len(w)
        if n >= self.window_samples:
            self._buf[:] = w[-self.window_samples :]
            self._head = 0
        else:
            end = self._head + n
            if end <= self.window_samples:
                self._buf[self._head : end] = w
            else:
                k = self.window_samples - self._head
                self._buf[self._head :] = w[:k]
                self._buf[: n - k] = w[k:]
            self._head = end % self.window_samples
        self._count = min(self._count + n, self.window_samples)

    def value(self) -> np.ndarray:
        """Filtered wind (3,), world frame: max horizontal speed over the window, mean direction."""
        if self._count == 0:
            return np.full(3, math.nan)
        b = self._buf if self.full else self._buf[: self._count]  # before wrapping, head == count
        speeds = np.hypot(b[:, 0], b[:, 1])
        mean = b.mean(axis=0)
        m = math.hypot(mean[0], mean[1])
        top = float(speeds.max())
        if m < 1e-9:
            return np.array([0.0, 0.0, float(mean[2])])
        return np.array([top * mean[0] / m, top * mean[1] / m, float(mean[2])])


class WindHistory:
    """Current filtered wind and ``n - 1`` earlier ones, ``spacing_ticks`` apart."""

    def __init__(self, n: int = 5, spacing_ticks: int = 5) -> None:
        self.n = n
        self.spacing_ticks = spacing_ticks
        self._ticks: deque[np.ndarray] = deque(maxlen=(n - 1) * spacing_ticks + 1)

    def reset(self) -> None:
        self._ticks.clear()

    def push(self, wind_enu_m_s: np.ndarray) -> None:
        self._ticks.append(np.asarray(wind_enu_m_s, dtype=float))

    def values(self) -> np.ndarray:
        """(n, 3): newest first; before enough ticks exist, the oldest available repeats."""
        if not self._ticks:
            return np.full((self.n, 3), math.nan)
        last = len(self._ticks) - 1
        return np.stack([self._ticks[max(last - i * self.spacing_ticks, 0)] for i in range(self.n)])
