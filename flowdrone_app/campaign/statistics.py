"""Statistics across a campaign's flights: the groups, conditions and their order, mean and sample std of
each metric per condition, gust direction and group (:class:`GroupStats`), per condition and group across
its directions with the divergences from the baseline (:class:`ConditionStats`), the paper's hardware
Table I to set beside them, the gust-aligned mean trajectory, and the representative flight.

Imports numpy and the flight values of ``results``; reads and writes nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from flowdrone_app.campaign.results import METRICS, FlightData


class MeanStd(NamedTuple):
    mean: float
    std: float


# The paper's Table I: hardware, mean (std) over 10 flights each (Sec. V-C). Means as in cli.PAPER_TABLE_I.
PAPER_TABLE_I = {
    "wind-aware": {
        "max_error_m": MeanStd(0.441, 0.064),
        "mse_m2": MeanStd(0.035, 0.006),
        "range_m": MeanStd(0.538, 0.072),
    },
    "wind-unaware": {
        "max_error_m": MeanStd(0.582, 0.094),
        "mse_m2": MeanStd(0.079, 0.013),
        "range_m": MeanStd(0.773, 0.100),
    },
    "baseline": {
        "max_error_m": MeanStd(0.780, 0.142),
        "mse_m2": MeanStd(0.057, 0.016),
        "range_m": MeanStd(0.962, 0.222),
    },
}
CONTROLLER_ORDER = ("wind-aware", "wind-unaware", "baseline", "wind-feedforward")


@dataclass
class GroupStats:
    group: str
    controller: str
    direction_label: str
    direction_deg: float | None  # None when swept
    flights: int
    mean: dict[str, float]
    std: dict[str, float]
    condition: str = ""  # "" in a campaign without conditions

    @property
    def paper(self) -> dict[str, MeanStd] | None:
        return PAPER_TABLE_I.get(self.controller) if self.group == self.controller else None


class AlignedMean(NamedTuple):
    """The along-gust-axis error of several flights on one grid of time from their gust onsets."""

    t_s: np.ndarray  # time from gust onset
    mean_m: np.ndarray
    std_m: np.ndarray  # sample std; zeros for one flight


def group_order(flights: Sequence[FlightData], campaign: dict[str, Any] | None) -> list[str]:
    """The groups present: the campaign's order first, then the paper's controllers, then by name."""
    listed = list(((campaign or {}).get("spec") or {}).get("controllers") or [])
    seen = {f.group for f in flights}
    known = [g for g in listed if g in seen]
    rank = {c: i for i, c in enumerate(CONTROLLER_ORDER)}
    rest = sorted(seen - set(known), key=lambda g: (rank.get(g, len(rank)), g))
    return known + rest


def condition_order(flights: Sequence[FlightData], campaign: dict[str, Any] | None) -> list[str]:
    """The conditions present (``[""]`` without conditions): the campaign file's order, then by name."""
    listed = list(((campaign or {}).get("spec") or {}).get("conditions") or {})
    seen = {f.condition for f in flights}
    return [c for c in listed if c in seen] + sorted(seen - set(listed))


def is_baseline(group: str, controller: str) -> bool:
    """The group the others are measured against: the plain PX4 baseline, by its own name."""
    return group == "baseline" and controller == "baseline"


def direction_order(flights: Sequence[FlightData]) -> list[str]:
    """The direction labels present, by direction; a swept direction last."""
    labels = {f.direction_label: f.direction_deg for f in flights}
    return sorted(labels, key=lambda lab: (lab == "drnd", labels[lab]))


def _std(values: Sequence[float]) -> float:
    return float(np.std(values, ddof=1)) if len(values) > 1 else 0.0


def group_stats(flights: Sequence[FlightData], campaign: dict[str, Any] | None = None) -> list[GroupStats]:
    """Mean and sample std of each metric, per condition (the campaign's order), direction (sorted) and
    group (the campaign's order)."""
    out = []
    groups = group_order(flights, campaign)
    for condition in condition_order(flights, campaign):
        in_condition = [f for f in flights if f.condition == condition]
        for label in direction_order(in_condition):
            for group in groups:
                members = [f for f in in_condition if f.group == group and f.direction_label == label]
                if not members:
                    continue
                values = {m: [getattr(f.metrics, m) for f in members] for m in METRICS}
                out.append(
                    GroupStats(
                        group=group,
                        controller=members[0].controller,
                        direction_label=label,
                        direction_deg=None if label == "drnd" else members[0].direction_deg,
                        flights=len(members),
                        mean={m: float(np.mean(v)) for m, v in values.items()},
                        std={m: _std(v) for m, v in values.items()},
                        condition=condition,
                    )
                )
    return out


@dataclass
class ConditionStats:
    """One group under one condition, over all its flights (every direction of the condition)."""

    condition: str
    group: str
    controller: str
    directions: list[str]  # the direction labels flown
    values: dict[str, list[float]]  # metric -> one value per flight
    vs_baseline_pct: float | None  # mean max error against the baseline's, in %; None without a baseline
    divergences: int | None  # flights whose max error exceeds the baseline's same-seed flight's
    paired: int  # flights that had a baseline flight of the same seed (and direction) to compare with

    @property
    def flights(self) -> int:
        return len(self.values[METRICS[0]])

    def mean(self, metric: str) -> float:
        return float(np.mean(self.values[metric]))

    def std(self, metric: str) -> float:
        return _std(self.values[metric])


def condition_stats(
    flights: Sequence[FlightData], campaign: dict[str, Any] | None = None
) -> list[ConditionStats]:
    """Per condition (the campaign's order) and group (the campaign's order): each metric over the
    condition's flights, the mean max error against the baseline's in %, and the divergences: the flights
    whose max error exceeds that of the baseline's flight with the same seed and direction.

    Empty for a campaign without conditions."""
    conditions = condition_order(flights, campaign)
    if conditions == [""]:
        return []
    out = []
    groups = group_order(flights, campaign)
    for condition in conditions:
        in_condition = [f for f in flights if f.condition == condition]
        base = {
            (f.direction_label, f.seed): f.metrics.max_error_m
            for f in in_condition
            if is_baseline(f.group, f.controller)
        }
        base_mean = float(np.mean(list(base.values()))) if base else None
        for group in groups:
            members = [f for f in in_condition if f.group == group]
            if not members:
                continue
            controller = members[0].controller
            mean_max = float(np.mean([f.metrics.max_error_m for f in members]))
            pairs = [
                (f.metrics.max_error_m, base[(f.direction_label, f.seed)])
                for f in members
                if (f.direction_label, f.seed) in base
            ]
            own = is_baseline(group, controller)
            out.append(
                ConditionStats(
                    condition=condition,
                    group=group,
                    controller=controller,
                    directions=direction_order(members),
                    values={m: [float(getattr(f.metrics, m)) for f in members] for m in METRICS},
                    vs_baseline_pct=(
                        100 * (mean_max / base_mean - 1) if base_mean is not None and base_mean > 0 else None
                    ),
                    divergences=None if own or not base else sum(e > b for e, b in pairs),
                    paired=0 if own else len(pairs),
                )
            )
    return out


def aligned_mean(members: Sequence[FlightData]) -> AlignedMean:
    """Time from gust onset, and the mean and std of the along-gust-axis error on that common grid."""
    onsets = [f.gust_onset_s() for f in members]
    start = max(float(f.t_s[0]) - o for f, o in zip(members, onsets, strict=True))
    end = min(float(f.t_s[-1]) - o for f, o in zip(members, onsets, strict=True))
    dt = float(np.median(np.diff(members[0].t_s))) if len(members[0].t_s) > 1 else 1.0
    grid = np.arange(start, end + 1e-9, dt)
    curves = np.array(
        [np.interp(grid, f.t_s - o, f.along_axis_error_m()) for f, o in zip(members, onsets, strict=True)]
    )
    std = curves.std(axis=0, ddof=1) if len(curves) > 1 else np.zeros_like(grid)
    return AlignedMean(grid, curves.mean(axis=0), std)


def representative_flight(flights: Sequence[FlightData]) -> FlightData | None:
    """The median flight, by max error, of the wind-aware flights (else of the first group with a wind
    estimate); the lower median for an even count."""
    with_wind = [
        f for f in flights if np.isfinite(f.wind_raw_enu_m_s).any() or np.isfinite(f.wind_est_enu_m_s).any()
    ]
    pool = [f for f in with_wind if f.controller == "wind-aware"]
    if not pool and with_wind:
        pool = [f for f in with_wind if f.group == with_wind[0].group]
    if not pool:
        return None
    ranked = sorted(pool, key=lambda f: (f.metrics.max_error_m, f.id))
    return ranked[(len(ranked) - 1) // 2]
