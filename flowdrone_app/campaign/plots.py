"""The figures of a campaign report (PNG, matplotlib with the Agg backend, imported only when one is
drawn): the X-Y path of every flight, one panel per group, one figure per condition and direction
(``xy_trajectories[_cCOND][_dNNN].png``); the mean position along the gust axis per group with a +-1 std
band, the flights aligned at their gust onset, one panel per condition and direction
(``mean_gust_axis.png``); the raw and filtered wind estimate of the representative flight of the first
condition (``wind_estimate.png``).

Imports the flight values of ``results`` and the statistics of ``statistics``; writes only its PNGs.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flowdrone_app.campaign.results import FlightData
from flowdrone_app.campaign.statistics import aligned_mean, direction_order, representative_flight


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_xy(flights: Sequence[FlightData], groups: Sequence[str], path: Path, title: str) -> Path:
    """X-Y trajectory of every flight, one panel per group; starts marked x, the setpoint +."""
    plt = _pyplot()
    fig, axes = plt.subplots(
        1, len(groups), figsize=(4.2 * len(groups), 4.2), sharex=True, sharey=True, squeeze=False
    )
    for ax, group in zip(axes[0], groups, strict=True):
        members = [f for f in flights if f.group == group]
        for f in members:
            ax.plot(f.pos_enu_m[:, 0], f.pos_enu_m[:, 1], lw=0.9, alpha=0.8)
            ax.plot(f.pos_enu_m[0, 0], f.pos_enu_m[0, 1], "kx", ms=6)
        sp = members[0].setpoint_enu_m
        ax.plot(sp[0], sp[1], "r+", ms=12, mew=2)
        ax.set_title(f"{group} ({len(members)} flights)")
        ax.set_xlabel("X (East) [m]")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("Y (North) [m]")
    fig.suptitle(f"{title} (x: start, red +: setpoint)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_mean_gust_axis(
    flights: Sequence[FlightData],
    groups: Sequence[str],
    directions: Sequence[str],
    path: Path,
    conditions: Sequence[str] = ("",),
) -> Path:
    """Mean along-gust-axis position per group with a +-1 std band, flights aligned at gust onset; one
    panel per condition and direction (``directions``: those to draw of each condition that flew them)."""
    plt = _pyplot()
    panels = [
        (condition, label)
        for condition in conditions
        for label in directions
        if any(f.condition == condition and f.direction_label == label for f in flights)
    ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 3.8 * len(panels)), squeeze=False)
    for ax, (condition, label) in zip(axes[:, 0], panels, strict=True):
        in_panel = [f for f in flights if f.condition == condition and f.direction_label == label]
        for group in groups:
            members = [f for f in in_panel if f.group == group]
            if not members:
                continue
            curve = aligned_mean(members)
            (line,) = ax.plot(curve.t_s, curve.mean_m, lw=1.8, label=f"{group} (n={len(members)})")
            ax.fill_between(
                curve.t_s,
                curve.mean_m - curve.std_m,
                curve.mean_m + curve.std_m,
                color=line.get_color(),
                alpha=0.2,
                lw=0,
            )
        ax.axvline(0.0, color="grey", lw=0.8, ls="--")
        ax.axhline(0.0, color="k", lw=0.6)
        axis_name = "X" if label == "d000" else "along-gust"
        ax.set_ylabel(f"{axis_name} error from setpoint [m]")
        deg = in_panel[0].direction_deg
        title = "gust direction swept" if label == "drnd" else f"gust toward {deg:g} deg from +X"
        ax.set_title(f"condition {condition}: {title}" if condition else title)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time from gust onset [s]")
    fig.suptitle("mean trajectory along the gust axis, ±1 std band, flights aligned at gust onset")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_wind(flight: FlightData, path: Path) -> Path:
    """Raw and filtered wind estimate along the gust axis of one flight, with the simulator's truth."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 3.8))
    axis = flight.axis_enu
    ax.plot(flight.t_s, flight.wind_raw_enu_m_s @ axis, color="tab:blue", lw=0.7, label="raw estimate")
    ax.plot(flight.t_s, flight.wind_est_enu_m_s @ axis, color="tab:orange", lw=1.6, label="filtered estimate")
    true = flight.wind_true_enu_m_s @ axis
    if np.isfinite(true).any():
        ax.plot(flight.t_s, true, "k--", lw=1.0, label="true wind (simulator)")
    ax.axvline(flight.gust_onset_s(), color="grey", lw=0.8, ls=":")
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("wind along the gust axis [m/s]")
    ax.set_title(
        f"{flight.id}: the median {flight.group} flight by max error ({flight.metrics.max_error_m:.3f} m)"
    )
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(
    flights: Sequence[FlightData],
    groups: Sequence[str],
    report_dir: Path,
    conditions: Sequence[str] = ("",),
) -> dict[str, Path]:
    """Every figure of the report into ``report_dir``, by file name, in the order the page shows them;
    ``conditions`` in their order (``("",)`` for a campaign without conditions)."""
    directions = direction_order(flights)
    out: dict[str, Path] = {}
    for condition in conditions:
        in_condition = [f for f in flights if f.condition == condition]
        labels = direction_order(in_condition)
        for label in labels:
            stem = f"xy_trajectories_c{condition}" if condition else "xy_trajectories"
            name = f"{stem}.png" if len(labels) == 1 else f"{stem}_{label}.png"
            title = f"X-Y trajectories, condition {condition}" if condition else "X-Y trajectories"
            title += "" if len(labels) == 1 else f", {label}"
            members = [f for f in in_condition if f.direction_label == label]
            present = [g for g in groups if any(f.group == g for f in members)]
            out[name] = plot_xy(members, present, report_dir / name, title)
    out["mean_gust_axis.png"] = plot_mean_gust_axis(
        flights, groups, directions, report_dir / "mean_gust_axis.png", conditions
    )
    rep = representative_flight([f for f in flights if f.condition == conditions[0]] or flights)
    if rep is not None:
        out["wind_estimate.png"] = plot_wind(rep, report_dir / "wind_estimate.png")
    return out
