"""Evaluate controllers the way the paper's Table I does, in the simulator, through the product itself.

Each flight is ``flowdrone fly``'s own path (``flowdrone_app.app.fly``): the 30 s hover-gust mission,
calm for 12 s then a 5 m/s gust, the wind estimated from the synthetic MAST's voltages by the shipped
sensor model (not the true wind), one seeded flight per seed. Metrics along the gust axis.
"""

from __future__ import annotations

import asyncio
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from flowdrone_app.app import FlightRequest, fly
from flowdrone_app.config import FlowdroneConfig, load_config

METRICS = ("max_error_m", "mse_m2", "range_m")


def evaluate(
    controllers: Iterable[str],
    seeds: Iterable[int],
    *,
    direction_deg: float = 0.0,
    overrides: Iterable[str] = (),
    policies: dict[str, Path] | None = None,
    wind_source: str = "sensor",
    log_dir: Path | None = None,
) -> dict[str, dict[str, list[float]]]:
    """{controller: {metric: [value per seed]}} (plus 'fallback_ticks')."""
    cfg: FlowdroneConfig = load_config(overrides=[*overrides, f"mission.direction_deg={direction_deg}"])
    out: dict[str, dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        logs = log_dir or Path(tmp)
        for controller in controllers:
            rows: dict[str, list[float]] = {m: [] for m in (*METRICS, "fallback_ticks")}
            for seed in seeds:
                req = FlightRequest(
                    controller=controller,
                    seed=seed,
                    log_dir=logs,
                    wind_source=wind_source,
                    policy=(policies or {}).get(controller),
                )
                res = asyncio.run(fly(req, cfg))
                for m in METRICS:
                    rows[m].append(getattr(res.metrics, m))
                rows["fallback_ticks"].append(float(res.loop["fallback_ticks"]))
            out[controller] = rows
    return out


def table_markdown(results: dict[str, dict[str, list[float]]], baseline: str = "baseline") -> str:
    """Table I layout: mean (std) per controller, and the change of max error against the baseline."""
    names = list(results)
    lines = ["| metric | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
    for m, label in zip(METRICS, ("max error (m)", "MSE (m^2)", "range (m)"), strict=True):
        cells = [f"{np.mean(results[c][m]):.3f} ({np.std(results[c][m]):.3f})" for c in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    if baseline in results:
        base = np.mean(results[baseline]["max_error_m"])
        cells = [f"{100 * (np.mean(results[c]['max_error_m']) / base - 1):+.0f} %" for c in names]
        lines.append("| max error vs baseline | " + " | ".join(cells) + " |")
    return "\n".join(lines)
