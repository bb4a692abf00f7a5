"""The paper's metrics on one axis of a hover trajectory (Table I): max error, MSE, range; and the max error
split at the gust's onset: before it the start-up (settling from the random start offset, in calm air),
from it the gust phase (what a wind-rejecting controller is for)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class AxisMetrics:
    max_error_m: float  # max |p - p_sp|
    mse_m2: float  # mean of (p - p_sp)^2 over the whole flight
    range_m: float  # max(p) - min(p)
    gust_max_error_m: float = math.nan  # max |p - p_sp| from the gust's onset (NaN: no gust phase known)
    startup_max_error_m: float = math.nan  # max |p - p_sp| before it: the start-up's settling, calm air

    def as_dict(self) -> dict[str, float | None]:
        """By name; a split part the flight has not (a mission with no calm or no gust phase): None."""
        split = {"gust_max_error_m": self.gust_max_error_m, "startup_max_error_m": self.startup_max_error_m}
        return {
            "max_error_m": self.max_error_m,
            **{k: (v if math.isfinite(v) else None) for k, v in split.items()},
            "mse_m2": self.mse_m2,
            "range_m": self.range_m,
        }


def axis_metrics(
    pos_enu_m: np.ndarray, setpoint_enu_m: np.ndarray, axis_unit: np.ndarray, gust_from: int | None = None
) -> AxisMetrics:
    """Metrics of the trajectory ``pos_enu_m`` (N x 3) projected on ``axis_unit`` (the paper: +X).
    ``gust_from``: the index of the first sample of the gust phase (the mission's ``calm_time_s``), for the
    max error split there; None: the split is not known (NaN)."""
    pos = np.asarray(pos_enu_m, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) == 0:
        raise ValueError(f"expected an N x 3 trajectory with N > 0, got shape {pos.shape}")
    along = pos @ axis_unit
    err = np.abs(along - float(np.asarray(setpoint_enu_m) @ axis_unit))
    gust = startup = math.nan
    if gust_from is not None:
        k = min(max(int(gust_from), 0), len(err))
        gust = float(np.max(err[k:])) if k < len(err) else math.nan
        startup = float(np.max(err[:k])) if k > 0 else math.nan
    return AxisMetrics(
        max_error_m=float(np.max(err)),
        mse_m2=float(np.mean(err * err)),
        range_m=float(np.ptp(along)),
        gust_max_error_m=gust,
        startup_max_error_m=startup,
    )


def gust_onset_index(t_s: np.ndarray, calm_time_s: float) -> int:
    """The index of the first sample at or after the gust's onset (mission time ``calm_time_s``)."""
    return int(np.searchsorted(np.asarray(t_s, dtype=float), calm_time_s - 1e-9, side="left"))


@dataclass(frozen=True, slots=True)
class TruthComparison:
    """A simulated flight judged on the truth: the metrics of the true trajectory (as a motion-capture
    system gives them, the paper's), and how far the state the controller saw was from it."""

    metrics: AxisMetrics
    estimate_error_rms_m: tuple[float, float, float]  # per ENU axis, estimate - truth
    estimate_error_max_m: float  # the largest |estimate - truth| (3D)
    samples: int

    def as_dict(self) -> dict[str, object]:
        return {
            "metrics": self.metrics.as_dict(),
            "estimate_error_rms_enu_m": list(self.estimate_error_rms_m),
            "estimate_error_max_m": self.estimate_error_max_m,
            "samples": self.samples,
        }


def truth_comparison(
    truth_t_s: np.ndarray,
    truth_pos_enu_m: np.ndarray,
    mission_t0_s: float,
    estimate_t_s: np.ndarray,
    estimate_pos_enu_m: np.ndarray,
    setpoint_enu_m: np.ndarray,
    axis_unit: np.ndarray,
    calm_time_s: float | None = None,
) -> TruthComparison:
    """The true trajectory (times on the truth's clock, mission time 0 at ``mission_t0_s``) over the
    mission's ticks (``estimate_t_s``, mission time), against what the controller saw at those ticks;
    ``calm_time_s``: the gust's onset (mission time), for the split max error."""
    t = np.asarray(truth_t_s, dtype=float)
    pos = np.asarray(truth_pos_enu_m, dtype=float)
    est_t = np.asarray(estimate_t_s, dtype=float)
    est = np.asarray(estimate_pos_enu_m, dtype=float)
    if len(t) < 2 or pos.shape != (len(t), 3) or est.shape != (len(est_t), 3) or len(est_t) == 0:
        raise ValueError(
            "truth_comparison: expected N x 3 truth and M x 3 estimate trajectories, N > 1, M > 0"
        )
    at = est_t + mission_t0_s
    tol = 1e-6  # clocks summed in other steps (a physics step's 1/240 s against the tick's 1/40 s)
    if at[0] < t[0] - tol or at[-1] > t[-1] + tol:
        raise ValueError(
            f"the truth covers {t[0]:.2f} .. {t[-1]:.2f} s, the mission {at[0]:.2f} .. {at[-1]:.2f} s"
        )
    truth = np.column_stack([np.interp(at, t, pos[:, i]) for i in range(3)])
    err = est - truth
    return TruthComparison(
        metrics=axis_metrics(
            truth,
            setpoint_enu_m,
            axis_unit,
            None if calm_time_s is None else gust_onset_index(est_t, calm_time_s),
        ),
        estimate_error_rms_m=tuple(float(v) for v in np.sqrt(np.mean(err * err, axis=0))),  # type: ignore[arg-type]
        estimate_error_max_m=float(np.max(np.linalg.norm(err, axis=1))),
        samples=len(at),
    )
