"""The paper's metrics on one axis of a hover trajectory (Table I): max error, MSE, range."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class AxisMetrics:
    max_error_m: float  # max |p - p_sp|
    mse_m2: float  # mean of (p - p_sp)^2 over the whole flight
    range_m: float  # max(p) - min(p)

    def as_dict(self) -> dict[str, float]:
        return {"max_error_m": self.max_error_m, "mse_m2": self.mse_m2, "range_m": self.range_m}


def axis_metrics(pos_enu_m: np.ndarray, setpoint_enu_m: np.ndarray, axis_unit: np.ndarray) -> AxisMetrics:
    """Metrics of the trajectory ``pos_enu_m`` (N x 3) projected on ``axis_unit`` (the paper: +X)."""
    pos = np.asarray(pos_enu_m, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) == 0:
        raise ValueError(f"expected an N x 3 trajectory with N > 0, got shape {pos.shape}")
    along = pos @ axis_unit
    err = along - float(np.asarray(setpoint_enu_m) @ axis_unit)
    return AxisMetrics(
        max_error_m=float(np.max(np.abs(err))),
        mse_m2=float(np.mean(err * err)),
        range_m=float(np.ptp(along)),
    )
