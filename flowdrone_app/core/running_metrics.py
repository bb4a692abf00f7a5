"""The paper's metrics on one axis (``core.metrics``) kept tick by tick, for the live telemetry.

:func:`core.metrics.axis_metrics` reads a whole trajectory; a flight in progress needs the same values
after every tick, so :class:`RunningAxisMetrics` keeps running sums instead: O(1) a tick, no trajectory
held. Its MSE is a running sum divided by the count, so it can differ from ``axis_metrics``' (numpy's
pairwise mean) in the last bits. Pure computation: the standard library and ``core.metrics`` only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from flowdrone_app.core.metrics import AxisMetrics

_NO_TICKS = AxisMetrics(max_error_m=math.nan, mse_m2=math.nan, range_m=math.nan)


class RunningAxisMetrics:
    """:func:`core.metrics.axis_metrics` of the ticks pushed so far, along ``axis_enu`` (normalized)."""

    __slots__ = ("_axis", "_max_abs", "_max_along", "_min_along", "_n", "_sum_sq")

    def __init__(self, axis_enu: Sequence[float]) -> None:
        ax = [float(c) for c in axis_enu]
        n = math.sqrt(sum(c * c for c in ax))
        if not (math.isfinite(n) and n > 0.0):
            raise ValueError(f"gust axis must be a non-zero finite vector, got {axis_enu!r}")
        self._axis = [c / n for c in ax]
        self._n = 0
        self._sum_sq = 0.0
        self._max_abs = 0.0
        self._min_along = math.inf
        self._max_along = -math.inf

    def push(self, pos: Sequence[float], sp: Sequence[float]) -> float:
        """Add one tick (position and setpoint, ENU m); its signed error along the axis (NaN, and not
        counted, when not finite)."""
        a = self._axis
        along = pos[0] * a[0] + pos[1] * a[1] + pos[2] * a[2]
        err = along - (sp[0] * a[0] + sp[1] * a[1] + sp[2] * a[2])
        if not math.isfinite(err):
            return math.nan  # a non-finite state is not part of the trajectory
        self._n += 1
        self._sum_sq += err * err
        self._max_abs = max(self._max_abs, abs(err))
        self._min_along = min(self._min_along, along)
        self._max_along = max(self._max_along, along)
        return err

    @property
    def ticks(self) -> int:
        """The ticks counted (the finite ones pushed)."""
        return self._n

    def metrics(self) -> AxisMetrics:
        """The metrics so far; NaN before the first counted tick."""
        if self._n == 0:
            return _NO_TICKS
        return AxisMetrics(
            max_error_m=self._max_abs,
            mse_m2=self._sum_sq / self._n,
            range_m=self._max_along - self._min_along,
        )
