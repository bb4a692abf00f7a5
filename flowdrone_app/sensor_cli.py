"""``flowdrone sensor ...``: record or synthesize tunnel sweeps, train and evaluate the MAST sensor model.

* ``flowdrone sensor record --out F --daq SPEC (--plan P | --speeds ... --angles ...) [--yes] ...``
* ``flowdrone sensor synth --out F [--seed S] [--serial N] [--samples-per-point K] [--test [--points P]]``
* ``flowdrone sensor train CSV --out DIR [--seed S] [--epochs E]``
* ``flowdrone sensor evaluate MODEL_DIR CSV [--json]``

Handlers return the exit status; unusable inputs raise :class:`CalibrationError` or
:class:`SensorModelError` (the caller's ``main`` prints the message and exits 2). Torch is imported only
by ``train``; the recorder (``flowdrone_app/sensor_record.py``) and its DAQs only by ``record``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from flowdrone_app.sensing.calibration import CalibrationError, read_calibration_csv, write_calibration_csv
from flowdrone_app.sensing.sensor_eval import METRIC_KEYS, evaluate
from flowdrone_app.sensing.sensor_model import SensorModel

# The paper's MAST (Sec. III-C): mean and empirical 95 % bound of the angle and speed errors.
PAPER_TARGETS = {"angle_mean_deg": 1.6, "angle_p95_deg": 5.0, "speed_mean_m_s": 0.14, "speed_p95_m_s": 0.36}
MAX_RATIO_TO_PHYSICAL = 1.2  # the network is to be within 1.2x of the physical inversion's errors
METRIC_LABELS = {
    "angle_mean_deg": "angle error, mean (deg)",
    "angle_p95_deg": "angle error, p95 (deg)",
    "speed_mean_m_s": "speed error, mean (m/s)",
    "speed_p95_m_s": "speed error, p95 (m/s)",
}
GRID_STREAM, TEST_STREAM = 0, 1  # seed streams: the training grid and the held-out random sweep


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = _non_negative_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_sensor_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``sensor`` command and its subcommands (each with ``func``) to ``subparsers``."""
    sensor = subparsers.add_parser("sensor", help="MAST sensor model: synthetic tunnel data, train, evaluate")
    sub = sensor.add_subparsers(dest="sensor_command", required=True)

    _add_record_parser(sub)

    synth = sub.add_parser("synth", help="write a synthetic wind-tunnel sweep CSV of a synthetic MAST unit")
    synth.add_argument("--out", type=Path, required=True, metavar="FILE", help="CSV to write")
    synth.add_argument("--seed", type=_non_negative_int, default=0, help="noise seed (default 0)")
    synth.add_argument("--serial", type=_positive_int, default=1, help="MAST unit serial (default 1)")
    synth.add_argument(
        "--samples-per-point",
        type=_positive_int,
        default=20,
        metavar="K",
        help="1 kHz samples recorded per (speed, angle) point (default 20)",
    )
    synth.add_argument(
        "--test",
        action="store_true",
        help="held-out sweep: random off-grid points, from a seed stream apart from the grid",
    )
    synth.add_argument(
        "--speed-range",
        type=float,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="speeds of the sweep, m/s (default: the paper's tunnel, 1.3 5.0)",
    )
    synth.add_argument(
        "--points",
        type=_positive_int,
        default=1000,
        help="number of random points with --test (default 1000)",
    )
    synth.set_defaults(func=cmd_synth)

    train = sub.add_parser("train", help="train the sensor model on a tunnel CSV; write the model directory")
    train.add_argument("csv", type=Path, metavar="CSV")
    train.add_argument("--out", type=Path, required=True, metavar="DIR", help="model directory to write")
    train.add_argument("--seed", type=_non_negative_int, default=0, help="training seed (default 0)")
    train.add_argument("--epochs", type=_positive_int, default=None, help="epochs (default: the recipe's)")
    train.add_argument(
        "--source",
        default=None,
        metavar="TEXT",
        help="what the data are, for the model card (default: the CSV's path)",
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(func=cmd_train)

    ev = sub.add_parser("evaluate", help="errors of a sensor model and of the physical inversion on a CSV")
    ev.add_argument("model_dir", type=Path, metavar="MODEL_DIR")
    ev.add_argument("csv", type=Path, metavar="CSV")
    ev.add_argument("--json", action="store_true", help="print one JSON object")
    ev.set_defaults(func=cmd_evaluate)
    return sensor


def _add_record_parser(sub: Any) -> None:
    rec = sub.add_parser(
        "record",
        help="record a tunnel calibration sweep of a MAST from a DAQ into a tunnel CSV (resumable)",
        description="Record a wind-tunnel calibration sweep, station by station (speeds x angles), into the "
        "CSV that 'flowdrone sensor train' reads. Rerun the same command to continue an interrupted sweep.",
    )
    rec.add_argument("--out", type=Path, required=True, metavar="FILE", help="tunnel CSV to write")
    rec.add_argument(
        "--daq",
        required=True,
        metavar="SPEC",
        help="mcc118[:ADDRESS] (the HAT), udp[:HOST:PORT] (the MAST link), sim (the simulated tunnel), "
        "replay:FILE (a DAQ recording)",
    )
    rec.add_argument("--plan", type=Path, default=None, metavar="PLAN.toml", help="stations and settings")
    rec.add_argument(
        "--speeds", nargs="+", default=None, metavar="V", help="m/s: numbers, or START:STOP:COUNT (both ends)"
    )
    rec.add_argument(
        "--angles",
        nargs="+",
        default=None,
        metavar="DEG",
        help="deg: numbers, or START:STOP:STEP (stop excluded)",
    )
    rec.add_argument(
        "--settle-s",
        type=float,
        default=None,
        metavar="S",
        help="settling after the turntable turns (default 2)",
    )
    rec.add_argument(
        "--speed-settle-s",
        type=float,
        default=None,
        metavar="S",
        help="settling after the tunnel's speed changes (default 10)",
    )
    rec.add_argument(
        "--record-s", type=float, default=None, metavar="S", help="seconds recorded per station (default 1)"
    )
    rec.add_argument(
        "--rows-per-station",
        type=int,
        default=None,
        metavar="K",
        help="rows written per station (default all)",
    )
    rec.add_argument(
        "--reference-every",
        type=int,
        default=None,
        metavar="N",
        help="a still-air reference reading every N stations (default: once per speed; 0: none)",
    )
    rec.add_argument(
        "--max-rerecords",
        type=int,
        default=None,
        metavar="K",
        help="with --yes: re-records of a failed station (default 2)",
    )
    rec.add_argument(
        "--yes", action="store_true", help="ask nothing: the tunnel is scripted (--set-command, or --daq sim)"
    )
    rec.add_argument(
        "--set-command",
        default=None,
        metavar="CMD",
        help="run for each station to set the tunnel and turntable, with {speed} (m/s) and {angle} (deg)",
    )
    rec.add_argument("--skip-failed", action="store_true", help="with --yes: go on past a station that fails")
    rec.add_argument("--seed", type=_non_negative_int, default=None, help="--daq sim: noise seed (default 0)")
    rec.add_argument("--serial", type=_positive_int, default=None, help="--daq sim: MAST unit (default 1)")
    rec.add_argument("--no-progress", action="store_true", help="no progress bar")
    rec.set_defaults(func=cmd_record)


def _plan_overrides(args: argparse.Namespace) -> dict[str, Any]:
    from flowdrone_app.sensing.calibration_plan import parse_values_arg

    out: dict[str, Any] = {}
    if args.speeds is not None:
        out["speeds_m_s"] = parse_values_arg(args.speeds, "--speeds", "speeds")
    if args.angles is not None:
        out["angles_deg"] = parse_values_arg(args.angles, "--angles", "angles")
    for key in ("settle_s", "speed_settle_s", "record_s", "rows_per_station", "reference_every"):
        if getattr(args, key) is not None:
            out[key] = getattr(args, key)
    if args.max_rerecords is not None:
        out["checks"] = {"max_rerecords": args.max_rerecords}
    return out


def cmd_record(args: argparse.Namespace) -> int:
    from flowdrone_app.sensor_record import RecordOptions, SweepStopped, build_plan, kept, record

    err = Console(stderr=True, highlight=False)
    plan = build_plan(args.plan, _plan_overrides(args))
    opts = RecordOptions(
        out=args.out,
        daq=args.daq,
        plan=plan,
        yes=args.yes,
        set_command=args.set_command,
        skip_failed=args.skip_failed,
        seed=args.seed,
        serial=args.serial,
        progress=not args.no_progress,
    )
    err.print(
        f"plan: {len(plan.speeds_m_s)} speeds x {len(plan.angles_deg)} angles = {plan.n_stations} stations, "
        f"{plan.samples_per_station} samples each after {plan.settle_s:g} s settling "
        f"({plan.speed_settle_s:g} s after a change of speed), "
        f"{plan.rows_written_per_station} rows written; about {plan.tunnel_time_s() / 60:.1f} min of tunnel "
        "time (plus the tunnel's and turntable's moves)",
        markup=False,
        soft_wrap=True,
    )
    try:
        result, _ = record(opts, lambda prompt: err.input(prompt, markup=False), err)
    except SweepStopped as exc:
        err.print(
            f"flowdrone: sweep stopped: {exc}\nflowdrone: {kept(args.out)}", markup=False, soft_wrap=True
        )
        return 1
    except KeyboardInterrupt:
        err.print(f"flowdrone: interrupted; {kept(args.out)}", markup=False, soft_wrap=True)
        return 130
    out = Console(highlight=False)
    if result.recorded == 0 and result.complete:
        out.print(f"{args.out}: the sweep is already complete ({result.done} stations, {result.rows} rows)")
    else:
        out.print(
            f"recorded {result.recorded} stations in {result.wall_s:.1f} s "
            f"({result.tunnel_s:.1f} s of tunnel time); {args.out} holds {result.done} of {result.total} "
            f"stations, {result.rows} rows"
        )
    for index, reason in sorted(result.failed.items()):
        out.print(f"  station {index + 1} failed: {reason}", markup=False)
    if not result.complete:
        out.print("the sweep is not complete: run the same command again to record what is missing")
        return 1
    out.print(f"next: flowdrone sensor train {args.out} --out MODEL_DIR")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from sim.tunnel import TunnelGrid, grid_sweep, random_sweep

    from sim.tunnel import TUNNEL_SPEED_MAX_M_S, TUNNEL_SPEED_MIN_M_S

    stream = TEST_STREAM if args.test else GRID_STREAM
    rng = np.random.default_rng(np.random.SeedSequence([args.seed, stream]))
    lo, hi = args.speed_range or (TUNNEL_SPEED_MIN_M_S, TUNNEL_SPEED_MAX_M_S)
    if not 0.0 <= lo < hi:
        raise CalibrationError(f"--speed-range {lo} {hi}: need 0 <= LOW < HIGH (m/s)")
    if args.test:
        data = random_sweep(
            rng,
            serial=args.serial,
            n_points=args.points,
            samples_per_point=args.samples_per_point,
            speed_range_m_s=(lo, hi),
        )
    else:
        n_speeds = max(24, round(24 * (hi - lo) / (TUNNEL_SPEED_MAX_M_S - TUNNEL_SPEED_MIN_M_S)))
        speeds = tuple(float(s) for s in np.linspace(lo, hi, n_speeds))
        grid = TunnelGrid(speeds_m_s=speeds, samples_per_point=args.samples_per_point)
        data = grid_sweep(rng, serial=args.serial, grid=grid)
    path = write_calibration_csv(data, args.out)
    Console(highlight=False).print(f"wrote {len(data)} samples to {path}: {data.source}, seed {args.seed}")
    return 0


def metrics_table(title: str, result: dict[str, Any], caption: str | None = None) -> Table:
    """Network vs physical inversion vs the paper's targets, as a rich table."""
    table = Table(title=title, caption=caption)
    for col in ("metric", "network", "physical", "network / physical", "paper target"):
        table.add_column(col, justify="left" if col == "metric" else "right")
    for key in METRIC_KEYS:
        net, phys, ratio = result["network"][key], result["physical"][key], result["ratio"][key]
        fmt = "{:.2f}" if key.startswith("angle") else "{:.3f}"
        ok_net = "" if net <= PAPER_TARGETS[key] else " [red](over)[/red]"
        ok_ratio = "" if ratio is not None and ratio <= MAX_RATIO_TO_PHYSICAL else " [red](over)[/red]"
        table.add_row(
            METRIC_LABELS[key],
            fmt.format(net) + ok_net,
            fmt.format(phys),
            ("-" if ratio is None else f"{ratio:.2f}") + ok_ratio,
            fmt.format(PAPER_TARGETS[key]),
        )
    return table


def cmd_train(args: argparse.Namespace) -> int:
    from flowdrone_app.sensor_training import train_sensor_model

    data = read_calibration_csv(args.csv)
    if args.source:
        data = replace(data, source=f"{args.source} ({args.csv})")
    err = Console(stderr=True, highlight=False)
    err.print(f"training on {len(data)} samples of {args.csv} (sha256 {data.sha256[:12]}), seed {args.seed}")
    model, report = train_sensor_model(
        data, seed=args.seed, epochs=args.epochs, progress=not args.no_progress, console=err
    )
    model_dir = model.save(args.out)
    console = Console(highlight=False)
    console.print(
        metrics_table(
            f"sensor model test split ({report['n_samples']} held-out rows of {args.csv.name})",
            report,
            caption=f"ratio limit {MAX_RATIO_TO_PHYSICAL}; trained in {report['train_wall_time_s']:.1f} s "
            f"({report['epochs']} epochs), {report['wall_time_s']:.1f} s with the physical fit",
        )
    )
    console.print(f"model written to {model_dir}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    model = SensorModel.load(args.model_dir)
    data = read_calibration_csv(args.csv)
    result = evaluate(model, data)
    out = {
        "model_dir": str(args.model_dir),
        "csv": str(args.csv),
        "csv_sha256": data.sha256,
        "n_samples": result["n_samples"],
        "still_air_rows": result["still_air_rows"],
        "in_range_fraction": result["in_range_fraction"],
        "network": result["network"],
        "physical": result["physical"],
        "ratio": result["ratio"],
        "paper_targets": PAPER_TARGETS,
        "meets_paper_targets": all(result["network"][k] <= PAPER_TARGETS[k] for k in METRIC_KEYS),
        "within_ratio_of_physical": all(
            r is not None and r <= MAX_RATIO_TO_PHYSICAL for r in result["ratio"].values()
        ),
    }
    if args.json:
        print(json.dumps(out))
        return 0
    console = Console(highlight=False)
    console.print(
        metrics_table(
            f"{args.model_dir} on {args.csv.name} ({out['n_samples']} samples)",
            result,
            caption=f"{out['in_range_fraction']:.1%} of the rows within the training input range; "
            f"physical inversion with the card's fitted parameters"
            + (
                f"; {out['still_air_rows']} still-air rows (no flow direction) left out of the angle errors"
                if out["still_air_rows"]
                else ""
            ),
        )
    )
    return 0
