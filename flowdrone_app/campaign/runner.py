"""Fly a campaign: every flight of the expanded spec, in parallel, resumably.

``run_campaign(file, out_dir)`` flies the flights that ``out_dir`` does not hold a finished log of. A
flight whose folder holds only a partial or aborted log is flown again into a fresh file, the old one
kept aside in ``flights/<id>/incomplete/``; a finished log is never overwritten, moved or deleted. A
flight that fails is recorded as failed with its error and the campaign goes on. Ctrl-C stops
cleanly: the flights not started are dropped, those in the air finish (a second Ctrl-C aborts them) and
``campaign.json`` says what is done; running the same command again resumes.

The worker side, :func:`~flowdrone_app.campaign.worker.fly_flight`, is one ``flowdrone fly`` (``fly_sync``)
per flight.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import fcntl
import os
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from flowdrone_app.campaign import logs
from flowdrone_app.campaign.executors import FlightExecutor, make_executor
from flowdrone_app.campaign.spec import Campaign, FlightSpec, load_campaign
from flowdrone_app.config.loader import ConfigError

STATUS_WRITE_PERIOD_S = 1.0


# --- the driver side --------------------------------------------------------------------------------


@dataclass
class FlightStatus:
    spec: FlightSpec
    status: str = "pending"  # "done", "failed", "pending"
    log: str | None = None  # relative to the campaign folder
    error: str | None = None
    metrics: dict[str, float] | None = None
    wall_time_s: float | None = None
    set_aside: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        out = self.spec.as_dict()
        out.update(
            status=self.status,
            log=self.log,
            error=self.error,
            metrics=self.metrics,
            wall_time_s=self.wall_time_s,
        )
        if self.set_aside:
            out["set_aside"] = self.set_aside
        return out


@dataclass
class CampaignRun:
    """What one ``run_campaign`` call did."""

    out_dir: Path
    campaign: Campaign
    flights: list[FlightStatus]
    already_done: int = 0
    flown: int = 0
    interrupted: bool = False
    wall_time_s: float = 0.0
    executor: str = "local"
    workers: int = 1

    @property
    def failed(self) -> list[FlightStatus]:
        return [f for f in self.flights if f.status == "failed"]

    @property
    def done(self) -> list[FlightStatus]:
        return [f for f in self.flights if f.status == "done"]

    @property
    def state(self) -> str:
        if self.interrupted:
            return "interrupted"
        if any(f.status == "pending" for f in self.flights):
            return "incomplete"
        return "failed" if self.failed else "complete"

    def summary(self) -> dict[str, Any]:
        return {
            "state": self.state,
            "total": len(self.flights),
            "done": len(self.done),
            "failed": len(self.failed),
            "pending": sum(f.status == "pending" for f in self.flights),
        }


@contextlib.contextmanager
def _locked(out_dir: Path) -> Iterator[None]:
    """One campaign run per folder at a time."""
    lock_path = out_dir / ".campaign.lock"
    with lock_path.open("a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ConfigError(f"{out_dir}: another campaign run is using this folder") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


# where the config files lie may change (a moved checkout), and the configuration hash with any new field
# of a newer flowdrone: the configuration itself is compared field by field
_NOT_COMPARED = frozenset({"config_files", "config_sha256"})
# configuration sections a simulated flight does not read: how to reach a real vehicle
_NOT_FLOWN = frozenset({"link"})


def _spec_differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    return sorted(k for k in (set(a) | set(b)) - _NOT_COMPARED if a.get(k) != b.get(k))


def config_differences(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Dotted names of the fields whose values differ, over the fields both configurations have (a field
    added or removed by another flowdrone version is not a difference)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for key in sorted(set(old) & set(new)):
            out += config_differences(old[key], new[key], f"{prefix}{key}.")
        return out
    return [] if old == new else [prefix.rstrip(".")]


def _mismatch(fdir: Path, spec: FlightSpec, resolved: dict[str, Any]) -> str:
    """Why the finished flight in ``fdir`` is not this ``spec`` (empty when it is)."""
    finished = logs.finished_log(fdir)
    if finished is None:
        return ""
    why = []
    recorded = logs.read_json(fdir / logs.FLIGHT_JSON)
    if isinstance(recorded, dict):
        why += _spec_differences(recorded, spec.as_dict())
    meta = finished.meta or {}
    if isinstance(meta.get("config"), dict):
        fields = [
            f for f in config_differences(meta["config"], resolved) if f.split(".")[0] not in _NOT_FLOWN
        ]
        why += [f"config {', '.join(fields[:3])}{' ...' if len(fields) > 3 else ''}"] if fields else []
    why += [k for k in ("controller", "seed") if k in meta and meta[k] != getattr(spec, k)]
    return ", ".join(dict.fromkeys(why))


def _check_same_campaign(out_dir: Path, campaign: Campaign) -> None:
    """Refuse, before touching anything, to resume into a folder of another campaign: another name in its
    campaign.json, or finished flights flown with other settings. (The same campaign with more seeds,
    groups or directions resumes: only the new flights are flown.)"""
    old = logs.read_json(out_dir / logs.CAMPAIGN_JSON)
    old_name = ((old or {}).get("spec") or {}).get("name") if isinstance(old, dict) else None
    if old_name is not None and old_name != campaign.spec.name:
        raise ConfigError(
            f"{out_dir}: holds campaign {old_name!r}, not {campaign.spec.name!r}; use a new --out folder"
        )
    bad = []
    resolved: dict[tuple[tuple[str, ...], tuple[str, ...]], dict[str, Any]] = {}
    for spec in campaign.flights:
        key = (spec.config_files, spec.overrides)
        if key not in resolved:
            resolved[key] = spec.load_config().model_dump(mode="json")
        why = _mismatch(out_dir / logs.FLIGHTS_DIR / spec.id, spec, resolved[key])
        if why:
            bad.append(f"{logs.FLIGHTS_DIR}/{spec.id} (differs in: {why})")
    if bad:
        more = f" and {len(bad) - 5} more" if len(bad) > 5 else ""
        raise ConfigError(
            f"{out_dir}: holds finished flights of a different campaign: {'; '.join(bad[:5])}{more}; "
            "fly this campaign into a new --out folder"
        )


def _prepare_flight(out_dir: Path, spec: FlightSpec) -> FlightStatus:
    """Judge what the flight's folder holds: a finished log (done), or a flight to fly (its leftovers and a
    stale flight.json set aside)."""
    fdir = out_dir / logs.FLIGHTS_DIR / spec.id
    status = FlightStatus(spec)
    found = logs.find_logs(fdir)
    finished = [f for f in found if f.finished]
    if finished:
        status.status = "done"
        status.log = str(finished[0].csv.relative_to(out_dir))
        result = (finished[0].meta or {}).get("result", {})
        status.metrics = result.get("metrics")
        status.wall_time_s = result.get("wall_time_s")
        return status
    leftovers = [p for f in found for p in f.files()]
    recorded = logs.read_json(fdir / logs.FLIGHT_JSON)
    if isinstance(recorded, dict) and _spec_differences(recorded, spec.as_dict()):
        leftovers.append(fdir / logs.FLIGHT_JSON)
    if leftovers:
        status.set_aside += [str(p.relative_to(out_dir)) for p in logs.set_aside(fdir, leftovers)]
    return status


class _StatusFile:
    """``campaign.json``, rewritten (atomically) as flights end, at most once a second."""

    def __init__(self, out_dir: Path, run: CampaignRun, history: list[dict[str, Any]]) -> None:
        self.path = out_dir / logs.CAMPAIGN_JSON
        self.run = run
        self.history = history
        self._last = 0.0

    def write(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < STATUS_WRITE_PERIOD_S:
            return
        self._last = now
        data = self.run.campaign.as_dict()
        data.update(
            status=self.run.summary(), runs=self.history, flights=[f.as_dict() for f in self.run.flights]
        )
        logs.write_json_atomic(self.path, data)


def _previous_runs(out_dir: Path) -> list[dict[str, Any]]:
    old = logs.read_json(out_dir / logs.CAMPAIGN_JSON)
    runs = old.get("runs") if isinstance(old, dict) else None
    return list(runs) if isinstance(runs, list) else []


def _store_shipped(record: dict[str, Any], flight_dir: Path) -> None:
    """Write the log files a remote worker sent back; never over an existing file."""
    files: dict[str, bytes] = record.pop("files", None) or {}
    flight_dir.mkdir(parents=True, exist_ok=True)
    clash = [name for name in files if (flight_dir / name).exists()]
    if clash:
        record.update(status="failed", error=f"the returned log would overwrite {', '.join(clash)}")
        return
    for name, data in files.items():
        (flight_dir / name).write_bytes(data)


def _record(status: FlightStatus, fut: cf.Future[dict[str, Any]], out_dir: Path, interrupted: bool) -> None:
    fdir = out_dir / logs.FLIGHTS_DIR / status.spec.id
    try:
        rec = fut.result()
    except cf.CancelledError:
        return  # not started: stays pending
    except Exception as exc:  # the worker process died, or (Ray) the task was cancelled
        if not interrupted:
            status.status, status.error = "failed", f"{type(exc).__name__}: {exc}"
        return
    if "files" in rec:
        _store_shipped(rec, fdir)
    status.status = rec["status"]
    status.error = rec.get("error")
    status.metrics = rec.get("metrics")
    status.wall_time_s = rec.get("wall_time_s")
    status.log = str((fdir / rec["log"]).relative_to(out_dir)) if rec.get("log") else None


def _reconcile(out_dir: Path, statuses: list[FlightStatus]) -> None:
    """After an interrupt, once the workers have stopped: a flight still pending whose folder holds a
    finished log did finish (a Ctrl-C cut the driver off between a flight's submission or result and its
    record): record it as a resumed run would."""
    for s in statuses:
        if s.status == "pending" and logs.finished_log(out_dir / logs.FLIGHTS_DIR / s.spec.id) is not None:
            done = _prepare_flight(out_dir, s.spec)
            s.status, s.log, s.metrics, s.wall_time_s = done.status, done.log, done.metrics, done.wall_time_s


def _progress(console: Console, enabled: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[note]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=not enabled,
    )


def _fly(
    run: CampaignRun,
    todo: list[FlightStatus],
    executor: FlightExecutor,
    status_file: _StatusFile,
    console: Console,
    show_progress: bool,
) -> None:
    """Keep up to a few flights per worker submitted until all are flown. Ctrl-C stops submitting and lets
    the flights in the air finish; a second Ctrl-C aborts them (their logs stay partial, set aside and
    flown again on the next run)."""
    out_dir = run.out_dir
    queue = deque(todo)
    in_flight: dict[cf.Future[dict[str, Any]], FlightStatus] = {}
    limit = executor.workers * (1 if executor.name == "local" else 2)
    with _progress(console, show_progress) as progress:
        task = progress.add_task(run.campaign.spec.name, total=len(todo), note="")

        def top_up() -> None:
            while queue and len(in_flight) < limit and not run.interrupted:
                status = queue.popleft()
                fdir = out_dir / logs.FLIGHTS_DIR / status.spec.id
                fdir.mkdir(parents=True, exist_ok=True)
                logs.write_json_atomic(fdir / logs.FLIGHT_JSON, status.spec.as_dict())
                in_flight[executor.submit(status.spec.as_dict(), fdir)] = status

        recorded: set[cf.Future[dict[str, Any]]] = set()

        def wait_some() -> None:
            done, _ = cf.wait(list(in_flight), timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                # a flight leaves in_flight only once recorded: a Ctrl-C landing in between must not lose
                # a flight that finished (recording twice gives the same status)
                status = in_flight[fut]
                if fut not in recorded:
                    _record(status, fut, out_dir, interrupted=run.interrupted)
                    recorded.add(fut)
                    if status.status != "pending":
                        run.flown += 1
                        progress.advance(task)
                    if status.status == "failed":
                        console.print(f"[red]flight {status.spec.id} failed:[/red] {status.error}")
                del in_flight[fut]
                n_failed = sum(f.status == "failed" for f in todo)
                progress.update(task, note=f"{n_failed} failed" if n_failed else "")
                status_file.write()

        try:
            top_up()
            while in_flight:
                wait_some()
                top_up()
        except KeyboardInterrupt:
            run.interrupted = True
            console.print(
                f"[yellow]interrupted: finishing the {len(in_flight)} flight(s) in the air "
                "(Ctrl-C again to abort them)[/yellow]"
            )
            try:
                while in_flight:
                    wait_some()
            except KeyboardInterrupt:
                executor.abort()


def run_campaign(
    campaign_file: str | Path,
    out_dir: str | Path,
    *,
    jobs: int | None = None,
    executor: str = "local",
    ray_address: str | None = None,
    console: Console | None = None,
    show_progress: bool = True,
    only: Callable[[FlightSpec], bool] | None = None,
) -> CampaignRun:
    """Fly the campaign into ``out_dir``; flights already finished there are kept, not flown again.

    ``only`` flies the flights it accepts (the others stay as they are, pending or done).
    """
    t0 = time.perf_counter()
    if jobs is not None and jobs < 1:
        raise ConfigError(f"--jobs {jobs}: must be at least 1")
    campaign = load_campaign(campaign_file)
    if campaign.spec.backend == "px4-sitl" and (executor != "local" or (jobs or 1) > 1):
        raise ConfigError(
            f"{campaign_file}: backend px4-sitl flies one flight at a time on the local executor (each "
            "runs PX4, its simulator bridge and the app in lockstep: ~2 cores): leave --jobs and "
            "--executor out"
        )
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder")
    (out / logs.FLIGHTS_DIR).mkdir(parents=True, exist_ok=True)
    console = console or Console(stderr=True)
    for group, fault, why in campaign.skipped:
        console.print(f"[dim]not flown: {fault} for {group}: {why}[/]")
    with _locked(out):
        _check_same_campaign(out, campaign)
        statuses = [_prepare_flight(out, f) for f in campaign.flights]
        run = CampaignRun(out, campaign, statuses, executor=executor)
        run.already_done = sum(s.status == "done" for s in statuses)
        todo = [s for s in statuses if s.status != "done" and (only is None or only(s.spec))]
        history = _previous_runs(out)
        this_run: dict[str, Any] = {
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            "executor": executor,
            "already_done": run.already_done,
            "to_fly": len(todo),
        }
        history.append(this_run)
        status_file = _StatusFile(out, run, history)
        status_file.write(force=True)
        try:
            if todo:
                workers = (
                    1 if campaign.spec.backend == "px4-sitl" else min(jobs or os.cpu_count() or 1, len(todo))
                )
                ex = make_executor(executor, jobs=workers, address=ray_address)
                with ex:
                    run.workers = ex.workers
                    this_run["workers"] = ex.workers
                    _fly(run, todo, ex, status_file, console, show_progress)
        finally:  # whatever happened, campaign.json says what is done
            if run.interrupted:  # the workers have stopped: what finished meanwhile is on disk
                _reconcile(out, todo)
            run.wall_time_s = time.perf_counter() - t0
            this_run.update(
                finished_utc=datetime.now(UTC).isoformat(timespec="seconds"),
                flown=run.flown,
                wall_time_s=round(run.wall_time_s, 3),
                state=run.state,
            )
            status_file.write(force=True)
    return run
