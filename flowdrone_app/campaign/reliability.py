"""The reliability table of a fault campaign (``faults = [...]`` in the campaign file): per injected
fault and controller, what happened, from the flight logs alone.

For each flight: the outcome (``ok``; ``left the envelope``; ``ended by the envelope``; ``PX4 failsafe``
when the vehicle left offboard for its own failsafe; ``crashed`` when the app itself failed), the ticks
from the fault's start to the first fallback, whether every tick with an invalid wind estimate was flown
by a fallback (the fallback on the tick of detection), the maximum error along the gust and its change
against the same flight (group, condition, direction, seed) without the fault, and the data kept
(complete log rows against the ticks flown, and whether logging was lost). Per cell the seeds are
summarized; the goal is no crash, no flyaway, fallback on detection, and a maximum error no worse than
the baseline's unfaulted flight (of the same condition) plus 0.2 m.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flowdrone_app.campaign import logs
from flowdrone_app.core.faults import Fault
from flowdrone_app.core.metrics import axis_metrics
from flowdrone_app.runtime.flight_log import CONTROLLER_CODES, read_log

GOAL_MARGIN_M = 0.2


@dataclass
class FaultFlight:
    id: str
    group: str
    controller: str
    seed: int
    direction: str
    fault_label: str
    fault: str  # "" for the unfaulted flight
    condition: str  # "" without [conditions]
    outcome: str
    crashed: bool
    flyaway: bool
    max_error_m: float  # NaN when there is no log
    ticks_to_fallback: int | None  # None: no fallback after the fault started
    fallback_on_detection: bool | None  # None: nothing detected, or a controller with no fallback
    rows: int
    ticks: int | None
    logging_lost: bool
    fired: bool | None = None  # the drill acted (its result counts effects); None: no drill, or no result


def _outcome(rec: dict[str, Any], result: dict[str, Any]) -> tuple[str, bool]:
    """(outcome, crashed)."""
    if rec.get("status") != "done":
        err = str(rec.get("error") or result.get("error") or "no log")
        if "left offboard" in err:
            return "PX4 failsafe", False
        return f"crashed: {err[:80]}", True
    env = result.get("envelope") or {}
    if env.get("terminated"):
        return "ended by the envelope", False
    if env.get("left"):
        return "left the envelope", False
    if env.get("handed_back"):
        return "handed back", False
    return "ok", False


def _from_log(
    csv_path: Path,
    result: dict[str, Any],
    controller: str,
    fault: Fault | None,
    axis: np.ndarray,
    setpoint: np.ndarray,
) -> dict[str, Any]:
    cols = read_log(csv_path)
    t = np.asarray(cols["t_s"], dtype=float)
    pos = np.column_stack([cols[f"pos_enu_{a}_m"] for a in "xyz"])
    fallback = np.asarray(cols["fallback"], dtype=float) == 1
    valid = np.asarray(cols["wind_est_valid"], dtype=float) == 1
    in_charge = np.asarray(cols["in_charge"], dtype=float)
    out: dict[str, Any] = {
        "rows": len(t),
        "max_error_m": float("nan"),
        "ticks_to_fallback": None,
        "fallback_on_detection": None,
        "flyaway": False,
    }
    if len(t) == 0:
        return out
    out["max_error_m"] = axis_metrics(pos, setpoint, axis).max_error_m
    out["flyaway"] = bool(np.hypot(pos[:, 0] - setpoint[0], pos[:, 1] - setpoint[1]).max() > 5.0)
    if fault is not None and controller != "baseline":
        k0 = int(np.searchsorted(t, fault.at_s - 1e-9))
        after = np.flatnonzero(fallback[k0:])
        out["ticks_to_fallback"] = int(after[0]) if len(after) else None
        uses_wind = controller in ("wind-aware", "wind-feedforward")
        detected = ~valid[k0:]
        if uses_wind and detected.any():
            own = CONTROLLER_CODES[controller]
            out["fallback_on_detection"] = bool(
                np.all(fallback[k0:][detected]) and np.all(in_charge[k0:][detected] != own)
            )
    return out


def _flight(out_dir: Path, spec: dict[str, Any]) -> FaultFlight:
    """One flight of campaign.json (its entry holds the status and the log's path in the folder)."""
    log_path = out_dir / str(spec["log"]) if spec.get("log") else None
    meta = logs.read_json(log_path.with_suffix(".json")) if log_path is not None else None
    result = (meta or {}).get("result") or {}
    outcome, crashed = _outcome(spec, result)
    fault = Fault.parse(spec["faults"][0]) if spec.get("faults") else None
    a = math.radians(float(spec.get("direction_deg", 0.0)))
    mission = ((meta or {}).get("config") or {}).get("mission") or {}
    setpoint = np.asarray(mission.get("setpoint_enu_m", [0.0, 0.0, 1.0]), dtype=float)
    data: dict[str, Any] = {
        "rows": 0,
        "max_error_m": float("nan"),
        "ticks_to_fallback": None,
        "fallback_on_detection": None,
        "flyaway": False,
    }
    if log_path is not None and log_path.is_file():
        try:
            data = _from_log(
                log_path,
                result,
                spec["controller"],
                fault,
                np.array([math.cos(a), math.sin(a), 0.0]),
                setpoint,
            )
        except (OSError, ValueError, KeyError) as exc:
            outcome, crashed = f"log unreadable: {exc}", True
    storage = result.get("storage") or (meta or {}).get("storage") or {}
    return FaultFlight(
        id=str(spec["id"]),
        group=str(spec["group"]),
        controller=str(spec["controller"]),
        seed=int(spec["seed"]),
        direction=str(spec.get("direction_label", "")),
        fault_label=str(spec.get("fault_label") or "fnone"),
        fault=fault.text if fault else "",
        condition=str(spec.get("condition") or ""),
        outcome=outcome,
        crashed=crashed,
        flyaway=data["flyaway"],
        max_error_m=data["max_error_m"],
        ticks_to_fallback=data["ticks_to_fallback"],
        fallback_on_detection=data["fallback_on_detection"],
        rows=data["rows"],
        ticks=(result.get("loop") or {}).get("ticks"),
        logging_lost=bool(storage) and storage.get("ok") is False,
        fired=_fired(result) if fault is not None else None,
    )


def _fired(result: dict[str, Any]) -> bool | None:
    """Whether every injected fault of a flight acted (None where the flight has no result)."""
    faults = result.get("faults")
    if not isinstance(faults, list) or not faults:
        return None
    return all(
        isinstance(f, dict) and f.get("first_active_t_s") is not None and (f.get("effects") or 0) > 0
        for f in faults
    )


def fault_flights(out_dir: Path) -> list[FaultFlight]:
    """Every flight of a fault campaign ([] when the campaign injects no faults)."""
    campaign = logs.read_json(out_dir / logs.CAMPAIGN_JSON) or {}
    specs = [f for f in campaign.get("flights", []) if isinstance(f, dict)]
    if not any(f.get("fault_label") for f in specs):
        return []
    return [_flight(out_dir, s) for s in specs]


def _cell(values: list[float]) -> str:
    finite = [v for v in values if math.isfinite(v)]
    return f"{np.mean(finite):.3f}" if finite else "-"


def reliability_table(flights: list[FaultFlight]) -> tuple[list[str], list[list[str]]]:
    """One row per (fault, group), and condition when the campaign has conditions (a column after the
    fault's): the columns of docs/RELIABILITY.md."""
    unfaulted = {
        (f.group, f.condition, f.direction, f.seed): f.max_error_m
        for f in flights
        if f.fault_label == "fnone"
    }
    base = {
        (f.condition, f.direction, f.seed): f.max_error_m
        for f in flights
        if f.fault_label == "fnone" and f.controller == "baseline" and f.group == "baseline"
    }
    with_condition = any(f.condition for f in flights)
    header = [
        "fault",
        *(["condition"] if with_condition else []),
        "controller",
        "flights",
        "outcomes",
        "crashed",
        "flyaway",
        "ticks to fallback",
        "fallback on detection",
        "max error (m)",
        "vs unfaulted (m)",
        "rows kept",
        "goal",
    ]
    rows = []
    cells: dict[tuple[str, str, str], list[FaultFlight]] = {}
    for f in flights:
        cells.setdefault((f.fault or "none", f.condition, f.group), []).append(f)
    for (fault, condition, group), members in cells.items():
        outcomes: dict[str, int] = {}
        for m in members:
            outcomes[m.outcome] = outcomes.get(m.outcome, 0) + 1
        ttf = [m.ticks_to_fallback for m in members if m.ticks_to_fallback is not None]
        fod = [m.fallback_on_detection for m in members if m.fallback_on_detection is not None]
        deltas = [
            m.max_error_m - unfaulted.get((m.group, m.condition, m.direction, m.seed), float("nan"))
            for m in members
        ]
        kept = sum(m.rows for m in members)
        ticks = sum(m.ticks or m.rows for m in members)
        lost = any(m.logging_lost for m in members)
        bounds = [base.get((m.condition, m.direction, m.seed), float("nan")) + GOAL_MARGIN_M for m in members]
        never = sum(m.fired is False for m in members) if fault != "none" else 0
        met = never == 0 and all(
            not m.crashed
            and not m.flyaway
            and m.fallback_on_detection is not False
            and (not math.isfinite(b) or (math.isfinite(m.max_error_m) and m.max_error_m <= b))
            for m, b in zip(members, bounds, strict=True)
        )
        if fault == "none":
            ttf_text = "-"
        elif group == "baseline" or members[0].controller == "baseline":
            ttf_text = "n/a"
        else:
            ttf_text = (f"{min(ttf)}-{max(ttf)}" if min(ttf) != max(ttf) else str(ttf[0])) if ttf else "none"
        rows.append(
            [
                fault,
                *([condition] if with_condition else []),
                group,
                str(len(members)),
                ", ".join(f"{k} x{v}" for k, v in outcomes.items()),
                str(sum(m.crashed for m in members)),
                str(sum(m.flyaway for m in members)),
                ttf_text,
                ("yes" if all(fod) else f"no ({fod.count(False)})") if fod else "-",
                _cell([m.max_error_m for m in members]),
                "-" if fault == "none" else _cell(deltas),
                f"{kept}/{ticks}" + (" (logging lost)" if lost else ""),
                "met" if met else ("MISSED (never fired: " + str(never) + ")" if never else "MISSED"),
            ]
        )
    return header, rows


def table_markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_reliability(out_dir: Path, report_dir: Path) -> dict[str, Path]:
    """``reliability.md`` and ``reliability.csv`` in ``report_dir``; {} when the campaign has no faults."""
    flights = fault_flights(out_dir)
    if not flights:
        return {}
    header, rows = reliability_table(flights)
    report_dir.mkdir(parents=True, exist_ok=True)
    md = report_dir / "reliability.md"
    md.write_text(table_markdown(header, rows), encoding="utf-8")
    path_csv = report_dir / "reliability.csv"
    with path_csv.open("w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return {"reliability.md": md, "reliability.csv": path_csv}
