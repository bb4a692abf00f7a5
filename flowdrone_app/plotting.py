"""Plots of a flight log (PNG, matplotlib with the Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_flight(columns: dict[str, list[float]], out_png: Path, title: str = "") -> Path:
    """X(t), Y(t), Z(t) against their setpoints, and the wind (truth and estimate where present)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(columns["t_s"])
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    gust = np.asarray(columns["phase"]) > 0
    gust_t = t[gust][0] if gust.any() else None
    for ax, axis in zip(axes[:3], "xyz", strict=True):
        ax.plot(t, columns[f"pos_enu_{axis}_m"], label=f"{axis.upper()} (ENU)")
        ax.plot(t, columns[f"sp_pos_enu_{axis}_m"], "k--", lw=1, label="setpoint")
        ax.set_ylabel(f"{axis.upper()} [m]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    wind_ax = axes[3]
    for axis, color in zip("xy", ("tab:blue", "tab:orange"), strict=True):
        wind_ax.plot(
            t, columns[f"wind_true_enu_{axis}_m_s"], color=color, label=f"wind {axis.upper()} (truth)"
        )
        est = np.asarray(columns[f"wind_est_enu_{axis}_m_s"])
        if np.isfinite(est).any():
            wind_ax.plot(t, est, color=color, ls=":", label=f"wind {axis.upper()} (estimate)")
    wind_ax.set_ylabel("wind [m/s]")
    wind_ax.set_xlabel("mission time [s]")
    wind_ax.grid(True, alpha=0.3)
    wind_ax.legend(loc="upper left", fontsize=8)
    if gust_t is not None:
        for ax in axes:
            ax.axvline(gust_t, color="grey", lw=0.8, alpha=0.6)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
