"""Helpers of the batched twins (N vehicles at once, numpy): masks and component-first blocks.

The batched twins (``core.px4_control_batched``, ``sim.px4_onboard_batched``, ``sim.quadrotor_batched``,
``sim.wind.BatchedGusts``) keep state component-first, ``(width, N)``, so that each component is a
contiguous row and the arithmetic reads like the scalar code it mirrors.
"""

from __future__ import annotations

import numpy as np

Mask = np.ndarray | None  # None: every vehicle; a boolean (N,) mask; or indices


def as_mask(mask: Mask, n: int) -> np.ndarray:
    """A boolean mask over ``n`` vehicles from ``None`` (all), a boolean mask or indices."""
    if mask is None:
        return np.ones(n, dtype=bool)
    m = np.asarray(mask)
    if m.dtype == bool:
        if m.shape != (n,):
            raise ValueError(f"mask must have shape ({n},), got {m.shape}")
        return m
    out = np.zeros(n, dtype=bool)
    out[m] = True
    return out


def component_rows(value: np.ndarray | float, width: int) -> np.ndarray:
    """Component-first ``(width, N)`` view of ``(N, width)`` values, or ``(width, 1)`` from ``(width,)``."""
    v = np.asarray(value, dtype=float)
    return v.T if v.ndim == 2 else v.reshape(width, 1)


def column(values: tuple[float, ...]) -> np.ndarray:
    """Per-axis constants as a column, to scale component-first blocks."""
    return np.array(values, dtype=float).reshape(-1, 1)
