"""``flowdrone sensor record``: a wind-tunnel calibration sweep of a MAST, from any DAQ, into a tunnel CSV.

The plan (``flowdrone_app.sensing.calibration_plan``) is every speed x every angle. Per station the
tunnel is set (the operator is asked, or with ``--yes`` a script sets it: ``--set-command``, or the
simulated tunnel of ``--daq sim``), the DAQ is drained for ``settle_s``, then ``record_s`` of 1 kHz
samples are taken and checked (saturated, frozen, noisy or non-finite channels, lost samples). A failed
station is recorded again: the operator is asked, or with ``--yes`` it is re-recorded up to
``max_rerecords`` times and then fails with its reasons (the sweep stops there, or with
``--skip-failed`` goes on). A reference reading (still air by default) comes first in every run and then
every ``reference_every`` stations; it gets the same checks, and one that moved more than ``drift_v``
since the last is a failed reading too.

Files: the CSV (``--out``, exactly the format ``flowdrone sensor train`` reads) and a journal next to it
(``<out>.state.jsonl``, one JSON object a line: the plan, then every reference and station as it is
kept). A station is kept by appending its rows to the CSV and fsyncing, then appending its journal line
(the CSV's committed length and SHA-256) and fsyncing; a station the journal does not name is cut off
the CSV when the sweep resumes. So Ctrl-C, a DAQ error or a crash loses at most the station being
recorded, and running the same command again continues at the next station. A resume is refused when
the plan (what the rows depend on: stations, settle and record times, rows, reference) or the DAQ
differs, or the CSV is not what the journal says.

Bad input (plan, paths, DAQ spec, a DAQ that does not start) raises :class:`RecordError` (a
``CalibrationError``: the command line exits 2) before anything is written; a sweep that stops after
it started raises :class:`SweepStopped` (exit 1), with what is kept named.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import math
import os
import re
import shlex
import shutil
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from flowdrone_app.backends.daq import DaqError, DaqSource
from flowdrone_app.core.clock import Clock
from flowdrone_app.sensing.calibration import CSV_HEADER, CalibrationError
from flowdrone_app.sensing.calibration_plan import (
    MAX_SPEED_M_S,
    SAMPLE_RATE_HZ,
    Problem,
    RecordPlan,
    Station,
    check_drift,
    check_samples,
    pick_rows,
)

STATE_SUFFIX = ".state.jsonl"
STATE_FORMAT = "flowdrone sensor record journal"
STATE_VERSION = 1
POLL_S = 0.025  # the DAQ is read every 25 ms, as the control loop does
DAQ_TIMEOUT_S = 2.0  # no sample for this long (clock time) is a DAQ error
SET_COMMAND_TIMEOUT_S = 600.0
RECORD_STREAM = 2  # seed stream of the simulated unit (sensor synth uses 0 and 1)

Ask = Callable[[str], str]


class RecordError(CalibrationError):
    """Input that cannot be recorded, or a sweep that cannot be resumed; nothing was written."""


class SweepStopped(RuntimeError):
    """The sweep stopped before its end (a failed station, a DAQ error, the operator); what was kept
    stays in the files and the same command continues it."""


def check_out_path(out: Path) -> None:
    """``--out`` names a file (``.`` or ``..`` name none; a folder or a missing one is refused by the
    sweep's files, naming it)."""
    if out.name in ("", ".", ".."):
        raise RecordError(f"--out {out}: a folder; --out names the sweep's CSV file (e.g. --out tunnel.csv)")


def state_path_of(csv_path: Path) -> Path:
    return csv_path.with_name(csv_path.name + STATE_SUFFIX)


def _utc() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def csv_rows(speed_m_s: float, angle_deg: float, volts: np.ndarray) -> bytes:
    """Rows of the tunnel CSV, formatted as ``write_calibration_csv`` formats them."""
    head = f"{speed_m_s:.6f},{angle_deg:.6f},"
    return "".join(head + ",".join(f"{x:.7f}" for x in row) + "\n" for row in volts.tolist()).encode()


CSV_HEADER_BYTES = (",".join(CSV_HEADER) + "\n").encode()


# -- the files ----------------------------------------------------------------------------------------
@dataclass
class Journal:
    """What the journal says: the plan and run it was started with, and what is kept."""

    start: dict[str, Any]
    done: dict[int, dict[str, Any]] = field(default_factory=dict)
    failed: dict[int, str] = field(default_factory=dict)
    last_reference_v: list[float] | None = None
    sessions: int = 0
    csv_bytes: int = len(CSV_HEADER_BYTES)
    csv_sha256: str = hashlib.sha256(CSV_HEADER_BYTES).hexdigest()
    journal_bytes: int = 0  # of complete lines
    complete: bool = False

    def apply(self, event: dict[str, Any]) -> None:
        kind = event.get("event")
        if kind == "session":
            self.sessions += 1
        elif kind == "reference":
            self.last_reference_v = event["mean_v"]
        elif kind == "station":
            self.done[int(event["index"])] = event
            self.failed.pop(int(event["index"]), None)
            self.csv_bytes, self.csv_sha256 = int(event["csv_bytes"]), str(event["csv_sha256"])
        elif kind == "failed":
            self.failed[int(event["index"])] = str(event["reason"])
        elif kind == "complete":
            self.complete = True

    @property
    def rows(self) -> int:
        return sum(int(e["rows"]) for e in self.done.values())


def _read_journal(path: Path) -> Journal:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RecordError(f"{path}: cannot read the sweep's journal: {exc.strerror or exc}") from None
    end = raw.rfind(b"\n") + 1  # a last line without its newline was being written: not kept
    journal: Journal | None = None
    for no, line in enumerate(raw[:end].splitlines(), start=1):
        try:
            event = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
            raise RecordError(f"{path}:{no}: not a JSON line; the journal is damaged") from None
        if journal is None:
            if not isinstance(event, dict) or event.get("format") != STATE_FORMAT:
                raise RecordError(f"{path}: not a journal of flowdrone sensor record")
            if event.get("version") != STATE_VERSION:
                raise RecordError(
                    f"{path}: journal version {event.get('version')!r}, this is {STATE_VERSION}"
                )
            journal = Journal(start=event)
            continue
        try:
            journal.apply(event)
        except (KeyError, TypeError, ValueError, AttributeError):
            raise RecordError(
                f"{path}:{no}: not a journal entry ({line[:60]!r}); the journal is damaged"
            ) from None
    if journal is None:
        raise RecordError(f"{path}: empty journal (no plan in it)")
    journal.journal_bytes = end
    return journal


def _plan_changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [k for k in keys if k != "checks" and old.get(k) != new.get(k)]


class SweepFiles:
    """The CSV and its journal: checked for a resume before anything is written, then written a whole
    station at a time."""

    def __init__(self, csv_path: Path, plan: RecordPlan, run: dict[str, Any]) -> None:
        self.csv_path = csv_path
        self.state_path = state_path_of(csv_path)
        self.plan = plan
        self.run = run
        self.journal: Journal | None = None  # None: a new sweep
        self._csv_fd: int | None = None
        self._state_fd: int | None = None
        self._hash = hashlib.sha256()
        self._csv_bytes = 0

    # checking (no writes)
    def check(self) -> SweepFiles:
        csv, state = self.csv_path, self.state_path
        if csv.is_dir():
            raise RecordError(f"--out {csv}: is a directory; give the CSV file to write")
        if not csv.parent.is_dir():
            raise RecordError(f"--out {csv}: the folder {csv.parent} does not exist")
        if not os.access(csv.parent, os.W_OK):
            raise RecordError(f"--out {csv}: the folder {csv.parent} is not writable")
        if not state.exists():
            if csv.exists() and not _holds_only_the_header(csv):
                raise RecordError(
                    f"--out {csv}: the file exists and is not a sweep this command recorded "
                    f"(no {state.name}); "
                    "nothing is overwritten: choose another --out or move the file away"
                )
            return self  # new (a CSV with only its header, from a run stopped at once, holds nothing)
        if not csv.is_file():
            if not _read_journal(state).done:
                return self  # nothing was recorded: start anew
            raise RecordError(
                f"{state}: the journal of a sweep whose CSV {csv.name} is gone; "
                f"delete {state.name} to start over"
            )
        journal = _read_journal(state)
        if not journal.done and _holds_only_the_header(csv):
            return self  # nothing was recorded: start anew, whatever the plan was
        self._check_same_sweep(journal)
        self._check_csv(journal)
        self.journal = journal
        return self

    def _check_same_sweep(self, journal: Journal) -> None:
        start, n = journal.start, len(journal.done)
        total = start.get("plan_stations")
        state = "complete" if n == total else "partial"
        what = f"{self.csv_path} is a {state} sweep ({n} of {total} stations recorded)"
        how = (
            f"run the command it was started with to continue, record to another --out, or delete "
            f"{self.csv_path.name} and {self.state_path.name} to start over"
        )
        if start.get("plan_fingerprint") != self.plan.fingerprint():
            changed = ", ".join(_plan_changes(start.get("plan", {}), self.plan.to_mapping())) or "?"
            raise RecordError(f"{what} of another plan (changed: {changed}); {how}")
        if start.get("run") != self.run:
            old, new = start.get("run", {}), self.run
            changed = ", ".join(
                f"{k} {old.get(k)!r} -> {new.get(k)!r}"
                for k in sorted(set(old) | set(new))
                if old.get(k) != new.get(k)
            )
            raise RecordError(f"{what} from another DAQ ({changed}); {how}")

    def _check_csv(self, journal: Journal) -> None:
        size = self.csv_path.stat().st_size
        if size < journal.csv_bytes:
            raise RecordError(
                f"{self.csv_path}: {size} bytes, its journal has {journal.csv_bytes} recorded: the CSV was "
                "cut or changed; it cannot be resumed"
            )
        h = hashlib.sha256()
        with self.csv_path.open("rb") as f:
            left = journal.csv_bytes
            while left:
                chunk = f.read(min(left, 1 << 20))
                if not chunk:
                    break
                h.update(chunk)
                left -= len(chunk)
        if h.hexdigest() != journal.csv_sha256:
            raise RecordError(
                f"{self.csv_path}: its recorded rows are not what the journal says (SHA-256 differs): the "
                "CSV was edited; it cannot be resumed"
            )
        self._hash = h

    # writing
    def open(self) -> int:
        """Open both files for appending (create them for a new sweep); returns the bytes dropped off the
        CSV's end (a station that was being written when the last run stopped)."""
        new = self.journal is None
        try:
            self._csv_fd = os.open(self.csv_path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(self._csv_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self.close()
                raise RecordError(f"{self.csv_path}: another flowdrone sensor record is writing it") from None
            if new and os.fstat(self._csv_fd).st_size and not _holds_only_the_header(self.csv_path):
                self.close()
                raise RecordError(f"--out {self.csv_path}: written by someone else while starting; kept")
            self._state_fd = os.open(
                self.state_path, os.O_RDWR | os.O_CREAT | (os.O_TRUNC if new else 0), 0o666
            )
        except OSError as exc:
            self.close()
            raise RecordError(
                f"{exc.filename or self.csv_path}: cannot write: {exc.strerror or exc}"
            ) from None
        if new:
            os.ftruncate(self._csv_fd, 0)
            self._hash = hashlib.sha256(CSV_HEADER_BYTES)
            os.pwrite(self._csv_fd, CSV_HEADER_BYTES, 0)
            self._csv_bytes = len(CSV_HEADER_BYTES)
            self.journal = Journal(start=self._start_event())
            self._append_event(self.journal.start)
            os.fsync(self._csv_fd)
            _fsync_dir(self.csv_path.parent)
            return 0
        assert self.journal is not None
        dropped = os.fstat(self._csv_fd).st_size - self.journal.csv_bytes
        os.ftruncate(self._csv_fd, self.journal.csv_bytes)
        os.ftruncate(self._state_fd, self.journal.journal_bytes)
        self._csv_bytes = self.journal.csv_bytes
        return dropped

    def _start_event(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "version": STATE_VERSION,
            "event": "start",
            "csv": self.csv_path.name,
            "plan": self.plan.to_mapping(),
            "plan_fingerprint": self.plan.fingerprint(),
            "plan_stations": self.plan.n_stations,
            "run": self.run,
            "t_utc": _utc(),
        }

    def _append_event(self, event: dict[str, Any]) -> None:
        assert self._state_fd is not None and self.journal is not None
        line = (json.dumps(event, separators=(",", ":")) + "\n").encode()
        _write_all(self._state_fd, line, self.journal.journal_bytes)
        os.fsync(self._state_fd)
        self.journal.journal_bytes += len(line)
        if event.get("event") != "start":
            self.journal.apply(event)

    def event(self, kind: str, **fields: Any) -> None:
        self._append_event({"event": kind, **fields, "t_utc": _utc()})

    def commit_station(
        self, station: Station, label_speed_m_s: float, volts: np.ndarray, **info: Any
    ) -> None:
        """Append the station's rows to the CSV and fsync; then the journal line that keeps them."""
        assert self._csv_fd is not None
        data = csv_rows(label_speed_m_s, station.angle_deg, volts)
        _write_all(self._csv_fd, data, self._csv_bytes)
        os.fsync(self._csv_fd)
        self._csv_bytes += len(data)
        self._hash.update(data)
        self.event(
            "station",
            index=station.index,
            speed_m_s=station.speed_m_s,
            angle_deg=station.angle_deg,
            label_speed_m_s=label_speed_m_s,
            rows=len(volts),
            csv_bytes=self._csv_bytes,
            csv_sha256=self._hash.hexdigest(),
            **info,
        )

    def close(self) -> None:
        for fd in (self._csv_fd, self._state_fd):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._csv_fd = self._state_fd = None


def _holds_only_the_header(path: Path) -> bool:
    try:
        return path.stat().st_size <= len(CSV_HEADER_BYTES) and path.read_bytes() in (b"", CSV_HEADER_BYTES)
    except OSError:
        return False


def _write_all(fd: int, data: bytes, offset: int) -> None:
    view, done = memoryview(data), 0
    while done < len(view):
        done += os.pwrite(fd, view[done:], offset + done)


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# -- setting the tunnel -------------------------------------------------------------------------------
class TunnelSetter(Protocol):
    async def set(self, station: Station, number: str) -> float | None:
        """Set the tunnel to ``station``; the speed it really reached when someone measured it."""


class Quit(Exception):
    """The operator asked to stop."""


async def ask_in_thread(ask: Ask, prompt: str) -> str:
    """``ask(prompt)`` in a daemon thread, so the event loop (and a DAQ's acquisition) runs on while the
    operator thinks, and Ctrl-C does not wait for the answer."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[str] = loop.create_future()

    def settle(result: str | None, exc: BaseException | None) -> None:
        if fut.done():
            return
        if exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(result or "")

    def run() -> None:
        try:
            answer = ask(prompt)
        except BaseException as exc:
            loop.call_soon_threadsafe(settle, None, exc)
        else:
            loop.call_soon_threadsafe(settle, answer, None)

    threading.Thread(target=run, name="operator-prompt", daemon=True).start()
    return await fut


def _tunnel_words(station: Station) -> str:
    if station.speed_m_s == 0:
        return "stop the tunnel (0 m/s)"
    return f"set the tunnel to {station.speed_m_s:g} m/s, turntable to {station.angle_deg:g} deg"


class OperatorPrompt:
    """Asks the operator to set the tunnel; Enter goes on, a number is the speed the tunnel's own
    reference measured (the CSV's label then), ``q`` stops."""

    def __init__(self, ask: Ask) -> None:
        self.ask = ask

    async def set(self, station: Station, number: str) -> float | None:
        measured = "" if station.is_reference else " (or type the measured speed, m/s)"
        prompt = f"{number}: {_tunnel_words(station)}, press Enter{measured}; q stops: "
        unconfirmed: float | None = None
        for _ in range(10):
            text = await self._answer(prompt)
            if not text or station.is_reference:
                return None
            value = _speed_of(text)
            if value is None:
                prompt = f"not a speed: {text!r}; {number}: press Enter, type the measured speed, or q: "
            elif not 0 <= value <= MAX_SPEED_M_S:
                prompt = f"{value:g} m/s is out of range (0-{MAX_SPEED_M_S:g}); press Enter, a speed, or q: "
            elif abs(value - station.speed_m_s) <= max(0.2 * station.speed_m_s, 0.2) or value == unconfirmed:
                return value
            else:  # a typo would label the station wrong: far from the plan, it is typed twice
                unconfirmed = value
                prompt = (
                    f"{value:g} m/s is far from the planned {station.speed_m_s:g} m/s: type it again to "
                    "keep it, or another speed: "
                )
        raise Quit("no usable answer at the prompt")

    async def _answer(self, prompt: str) -> str:
        try:
            text = (await ask_in_thread(self.ask, prompt)).strip()
        except EOFError:
            raise Quit("no answer at the prompt (end of input); answer it, or use --yes") from None
        if text.lower() in ("q", "quit"):
            raise Quit("stopped at the operator's request")
        return text


def _speed_of(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


class SimTunnelSetter:
    """The simulated tunnel's scripted turntable (``sim.tunnel.TunnelStand``)."""

    def __init__(self, stand: Any) -> None:
        self.stand = stand

    async def set(self, station: Station, number: str) -> float | None:
        self.stand.set(station.speed_m_s, station.angle_deg)
        return None


_PLACEHOLDER = re.compile(r"\{(speed|angle)(?::([0-9.+\- ]*[fgeFGE%]?))?\}")


def substitute(arg: str, speed: float, angle: float) -> str:
    """``arg`` with ``{speed}`` and ``{angle}`` (with an optional number format: ``{speed:.2f}``) filled
    in: by a pattern, not ``str.format``, so that no attribute or index of anything can be reached."""
    values = {"speed": speed, "angle": angle}
    return _PLACEHOLDER.sub(lambda m: format(values[m.group(1)], m.group(2) or ""), arg)


def check_set_command(template: str) -> list[str]:
    """The ``--set-command`` template split into arguments, checked: placeholders ``{speed}`` (m/s) and
    ``{angle}`` (deg), number formats allowed (``{speed:.2f}``), no other braces, the program found."""
    try:
        argv = shlex.split(template)
    except ValueError as exc:
        raise RecordError(f"--set-command {template!r}: {exc}") from None
    if not argv:
        raise RecordError("--set-command: empty")
    for arg in argv:
        rest = _PLACEHOLDER.sub("", arg)
        if "{" in rest or "}" in rest:
            raise RecordError(
                f"--set-command: {arg!r}: the placeholders are {{speed}} and {{angle}} only, with an "
                "optional number format ({speed:.2f}); no other braces"
            )
        try:
            substitute(arg, 1.0, 90.0)
        except ValueError as exc:
            raise RecordError(f"--set-command: {arg!r}: {exc}") from None
    if shutil.which(argv[0]) is None:
        raise RecordError(f"--set-command: no such program: {argv[0]!r}")
    return argv


class CommandSetter:
    """Runs ``--set-command`` for each station (a turntable and tunnel script); a failure stops the sweep."""

    def __init__(self, argv: list[str]) -> None:
        self.argv = argv

    async def set(self, station: Station, number: str) -> float | None:
        args = [substitute(a, station.speed_m_s, station.angle_deg) for a in self.argv]
        proc = await asyncio.create_subprocess_exec(
            *args, stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE
        )
        try:
            _, err = await asyncio.wait_for(proc.communicate(), SET_COMMAND_TIMEOUT_S)
        except TimeoutError:
            proc.kill()
            raise SweepStopped(f"--set-command for {number} ran over {SET_COMMAND_TIMEOUT_S:g} s") from None
        if proc.returncode != 0:
            tail = err.decode(errors="replace").strip().splitlines()[-3:]
            raise SweepStopped(
                f"--set-command for {number} ({shlex.join(args)}) exited {proc.returncode}"
                + (f": {' / '.join(tail)}" if tail else "")
            )
        return None


# -- recording ----------------------------------------------------------------------------------------
@dataclass
class Capture:
    volts: np.ndarray
    t_s: np.ndarray
    overrun: bool
    settled: tuple[np.ndarray, np.ndarray, int]  # min, max per channel and count of the settling samples


@dataclass
class SweepResult:
    recorded: int  # stations kept in this run
    done: int  # stations in the CSV
    total: int
    rows: int
    failed: dict[int, str]
    wall_s: float
    tunnel_s: float  # clock time spent settling and recording (simulated time for --daq sim)
    dropped_bytes: int
    complete: bool


class SweepRecorder:
    """Records ``plan`` from ``daq`` into ``files``; ``setters`` set the tunnel for each station (in
    order: the operator's prompt, a simulated tunnel, a script); ``ask`` is the operator (None with
    ``--yes``)."""

    def __init__(
        self,
        plan: RecordPlan,
        files: SweepFiles,
        daq: DaqSource,
        clock: Clock,
        setters: list[TunnelSetter],
        ask: Ask | None,
        *,
        skip_failed: bool = False,
        console: Console | None = None,
        progress: bool = True,
    ) -> None:
        self.plan, self.files, self.daq, self.clock = plan, files, daq, clock
        self.setters, self.ask, self.skip_failed = setters, ask, skip_failed
        self.console = console or Console(stderr=True, highlight=False)
        self._bar = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("stations"),
            TimeElapsedColumn(),
            console=self.console,
            disable=not progress,
        )
        self._task = self._bar.add_task("recording", total=plan.n_stations)
        self._tunnel_s = 0.0
        self._previous: Station | None = None  # the last reading of this run

    def _say(self, text: str) -> None:
        self._bar.console.print(text, markup=False, highlight=False)

    @contextlib.contextmanager
    def _paused(self) -> Iterator[None]:
        live = self._bar.live.is_started
        if live:
            self._bar.stop()
        try:
            yield
        finally:
            if live:
                self._bar.start()

    async def run(self) -> SweepResult:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        journal = self.files.journal
        assert journal is not None
        before = len(journal.done)
        self.files.event("session", n=journal.sessions + 1)
        self._bar.update(self._task, completed=len(journal.done))
        todo = [i for i in range(self.plan.n_stations) if i not in journal.done]
        with self._bar:
            for station in self.plan.readings(todo):
                if station.is_reference:
                    await self._reading(station, "reference reading")
                    continue
                await self._reading(station, f"station {station.index + 1}/{self.plan.n_stations}")
                self._bar.update(self._task, completed=len(journal.done))
        complete = len(journal.done) == self.plan.n_stations
        if complete and not journal.complete:
            self.files.event(
                "complete", stations=len(journal.done), rows=journal.rows, csv_sha256=journal.csv_sha256
            )
        return SweepResult(
            recorded=len(journal.done) - before,
            done=len(journal.done),
            total=self.plan.n_stations,
            rows=journal.rows,
            failed=dict(journal.failed),
            wall_s=loop.time() - t0,
            tunnel_s=self._tunnel_s,
            dropped_bytes=0,
            complete=complete,
        )

    async def _reading(self, station: Station, number: str) -> None:
        """One station (or reference) until it is kept, skipped or fails."""
        attempt = 0
        self._bar.update(
            self._task, description=f"{number}: {station.speed_m_s:g} m/s {station.angle_deg:g} deg"
        )
        while True:
            attempt += 1
            label = await self._set(station, number)
            try:
                cap = await self._capture(self.plan.settle_for(self._previous, station))
            except DaqError as exc:
                raise SweepStopped(f"DAQ error during {number}: {exc}") from None
            self._previous = station
            mean_v = cap.volts.mean(axis=0)
            problems = check_samples(cap.volts, cap.t_s, cap.overrun, self.plan.checks, cap.settled)
            if station.is_reference and not problems:
                assert self.files.journal is not None
                problems = check_drift(mean_v, self.files.journal.last_reference_v, self.plan.checks)
            if not problems:
                self._keep(station, label, cap, attempt, [])
                return
            decision = await self._decide(station, number, problems, attempt)
            if decision == "keep":
                self._keep(station, label, cap, attempt, [p.text for p in problems])
                return
            if decision == "skip":
                return

    def _keep(
        self, station: Station, label: float | None, cap: Capture, attempts: int, despite: list[str]
    ) -> None:
        mean_v = [round(float(x), 6) for x in cap.volts.mean(axis=0)]
        extra = {"kept_despite": despite} if despite else {}
        if station.is_reference:
            self.files.event("reference", mean_v=mean_v, attempts=attempts, **extra)
            return
        rows = cap.volts[pick_rows(len(cap.volts), self.plan.rows_per_station)]
        speed = station.speed_m_s if label is None else label
        self.files.commit_station(station, speed, rows, attempts=attempts, mean_v=mean_v, **extra)

    async def _set(self, station: Station, number: str) -> float | None:
        label = None
        for setter in self.setters:
            with self._paused() if isinstance(setter, OperatorPrompt) else contextlib.nullcontext():
                try:
                    got = await self._while_draining(setter.set(station, number), number)
                except Quit as exc:
                    raise SweepStopped(str(exc)) from None
            label = got if got is not None else label
        return label

    async def _while_draining(self, awaitable: Any, number: str) -> Any:
        """Await ``awaitable`` (a prompt, a script) while the DAQ is drained and its samples dropped, so
        that no buffer overruns while the tunnel is being set."""
        task = asyncio.ensure_future(awaitable)
        try:
            while not task.done():
                await asyncio.wait({task}, timeout=0.1)
                try:
                    await self.daq.read_new()
                except DaqError as exc:
                    raise SweepStopped(f"DAQ error while waiting to record {number}: {exc}") from None
            return task.result()
        finally:
            if not task.done():
                task.cancel()

    async def _capture(self, settle_s: float) -> Capture:
        """Drain the DAQ for ``settle_s``, then take ``record_s`` of samples."""
        clock, plan = self.clock, self.plan
        t_start = clock.now()
        last_sample = t_start
        lo, hi, n_settle = np.full(5, np.inf), np.full(5, -np.inf), 0
        while clock.now() < t_start + settle_s:
            await clock.sleep_until(min(clock.now() + POLL_S, t_start + settle_s))
            block = await self.daq.read_new()
            last_sample = self._check_alive(block.n, last_sample)
            if block.n:
                with np.errstate(invalid="ignore"):
                    lo = np.fmin(lo, np.min(block.volts, axis=0))
                    hi = np.fmax(hi, np.max(block.volts, axis=0))
                n_settle += block.n
        need = plan.samples_per_station
        volts, times, overrun, n = [], [], False, 0
        t_record = clock.now()
        due = t_record + need / SAMPLE_RATE_HZ  # the last sample's time: no need to poll past it
        while n < need:
            now = clock.now()
            await clock.sleep_until(due if now + 1e-6 < due < now + POLL_S else now + POLL_S)
            block = await self.daq.read_new()
            last_sample = self._check_alive(block.n, last_sample)
            if block.n:
                volts.append(np.asarray(block.volts, float))
                times.append(np.asarray(block.t_s, float))
                overrun |= bool(block.overrun)
                n += block.n
        self._tunnel_s += clock.now() - t_start
        return Capture(
            np.concatenate(volts)[:need], np.concatenate(times)[:need], overrun, (lo, hi, n_settle)
        )

    def _check_alive(self, n: int, last_sample: float) -> float:
        now = self.clock.now()
        if n:
            return now
        if now - last_sample > DAQ_TIMEOUT_S:
            raise DaqError(f"no samples from the DAQ ({self.daq.name}) for {now - last_sample:.1f} s")
        return last_sample

    async def _decide(self, station: Station, number: str, problems: list[Problem], attempt: int) -> str:
        """After a failed check: ``again``, ``keep`` or ``skip``; or the sweep stops."""
        reasons = "; ".join(p.text for p in problems)
        if self.ask is None:
            return self._decide_unattended(station, number, reasons, attempt)
        with self._paused():
            self._say(f"{number} {station.describe()} failed its checks: {reasons}")
            prompt = f"{number}: [r]ecord again (Enter), [k]eep anyway, [s]kip, [q]uit: "
            while True:
                try:
                    answer = await self._while_draining(ask_in_thread(self.ask, prompt), number)
                except EOFError:
                    raise SweepStopped("no answer at the re-record prompt (end of input)") from None
                text = answer.strip().lower()
                decision = {"": "again", "r": "again", "k": "keep", "s": "skip"}.get(text)
                if text == "q":
                    raise SweepStopped("stopped at the operator's request")
                if decision == "skip" and not station.is_reference:
                    self.files.event("failed", index=station.index, reason=reasons, attempts=attempt)
                if decision is not None:
                    return decision
                prompt = f"{text!r}? r, k, s or q: "

    def _decide_unattended(self, station: Station, number: str, reasons: str, attempt: int) -> str:
        limit = self.plan.checks.max_rerecords
        if attempt <= limit:
            self._say(f"{number} {station.describe()}: {reasons}; recording it again ({attempt}/{limit})")
            return "again"
        why = f"{station.describe()} failed its checks {attempt} times: {reasons}"
        if station.is_reference:
            raise SweepStopped(
                f"{why} (had the tunnel settled? speed_settle_s is {self.plan.speed_settle_s:g} s)"
            )
        self.files.event("failed", index=station.index, reason=reasons, attempts=attempt)
        if not self.skip_failed:
            raise SweepStopped(why)
        self._say(f"{number}: {why}; skipped (--skip-failed)")
        return "skip"


# -- the command --------------------------------------------------------------------------------------
def build_plan(plan_file: Path | None, overrides: dict[str, Any]) -> RecordPlan:
    """The plan of ``plan_file`` (TOML) with the command line's ``overrides`` (plan keys; ``checks``
    merged key by key); :class:`PlanError` names the file or the command line, the key and why."""
    from flowdrone_app.sensing.calibration_plan import parse_plan_toml, plan_from_mapping

    data: dict[str, Any] = {}
    source = "command line"
    if plan_file is not None:
        if not plan_file.is_file():
            what = "is a directory" if plan_file.is_dir() else "no such file"
            raise RecordError(f"--plan {plan_file}: {what}")
        try:
            text = plan_file.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise RecordError(f"--plan {plan_file}: cannot read: {exc}") from None
        data = parse_plan_toml(text, str(plan_file))
        source = str(plan_file) if not overrides else f"{plan_file} with the command line's values"
    overrides = dict(overrides)
    checks = overrides.pop("checks", {})
    data = {**data, **overrides}
    if checks:
        file_checks = data.get("checks", {})
        data["checks"] = {**file_checks, **checks} if isinstance(file_checks, dict) else file_checks
    if "speeds_m_s" not in data or "angles_deg" not in data:
        raise RecordError("no plan: give --plan PLAN.toml, or --speeds and --angles (docs/SENSOR.md)")
    return plan_from_mapping(data, source)


@dataclass(frozen=True)
class RecordOptions:
    out: Path
    daq: str
    plan: RecordPlan
    yes: bool = False
    set_command: str | None = None
    skip_failed: bool = False
    seed: int | None = None  # --daq sim only
    serial: int | None = None  # --daq sim only
    progress: bool = True


class _NoVehicle:
    """What ``make_daq`` is given for a DAQ that reads no simulator (mcc118, udp, replay)."""

    name = "none"


def _run_identity(opts: RecordOptions) -> tuple[str, str, dict[str, Any]]:
    """(kind, argument, what the rows depend on besides the plan) of ``--daq``, checked."""
    from flowdrone_app.backends.factory import check_daq_spec

    try:
        kind, arg = check_daq_spec(opts.daq, "sim" if opts.daq == "sim" else "none")
    except ValueError as exc:
        raise RecordError(
            str(exc) if str(exc).startswith("--daq") else f"--daq {opts.daq!r}: {exc}"
        ) from None
    if kind == "none":
        raise RecordError(
            "--daq none records nothing; give the MAST's DAQ: mcc118[:ADDRESS], udp[:HOST:PORT], sim"
        )
    if kind != "sim" and (opts.seed is not None or opts.serial is not None):
        raise RecordError("--seed and --serial are the simulated MAST's: only with --daq sim")
    run: dict[str, Any] = {"daq": kind}
    if kind == "sim":
        run.update(serial=opts.serial or 1, seed=opts.seed or 0)
    elif kind == "mcc118":
        run["address"] = int(arg) if arg else 0
    elif kind == "udp":
        run["url"] = f"udp://{arg}" if arg else "udp://127.0.0.1:14600"
    elif kind == "replay":
        path = Path(arg)
        if not path.is_file():
            raise RecordError(f"--daq replay:{arg}: no such file")
        run["file"] = str(path.resolve())
    return kind, arg, run


def record(opts: RecordOptions, ask: Ask, console: Console) -> tuple[SweepResult, SweepFiles]:
    """Check everything, then record (or resume) the sweep. Raises :class:`RecordError` before writing
    anything, :class:`SweepStopped` when the sweep stops after it started."""
    check_out_path(opts.out)
    kind, _, run = _run_identity(opts)
    argv = check_set_command(opts.set_command) if opts.set_command else None
    if opts.yes and kind != "sim" and argv is None:
        raise RecordError(
            "--yes with a real tunnel needs --set-command to set it for each station (nothing else would: "
            "every station would record the same condition); or leave --yes out and answer the prompts"
        )
    files = SweepFiles(opts.out, opts.plan, run).check()
    journal = files.journal
    if journal is not None and len(journal.done) == opts.plan.n_stations:
        extra = files.csv_path.stat().st_size - journal.csv_bytes
        if extra:  # the journal closed the sweep: nothing of this recorder's can follow it
            raise RecordError(
                f"{files.csv_path}: the sweep is complete in its first {journal.csv_bytes} bytes, but "
                f"{extra} more follow that its journal never recorded (written by something else): sensor "
                f"train and evaluate would refuse the file; cut it back (truncate -s {journal.csv_bytes} "
                f"{files.csv_path}) or record to another --out"
            )
        result = SweepResult(0, len(journal.done), opts.plan.n_stations, journal.rows, {}, 0.0, 0.0, 0, True)
        return result, files
    return asyncio.run(_record(opts, kind, files, argv, None if opts.yes else ask, console)), files


async def _record(
    opts: RecordOptions,
    kind: str,
    files: SweepFiles,
    argv: list[str] | None,
    ask: Ask | None,
    console: Console,
) -> SweepResult:
    from flowdrone_app.runtime.clock import VirtualClock, WallClock

    clock: Clock = VirtualClock() if kind in ("sim", "replay") else WallClock()
    session = files.journal.sessions if files.journal is not None else 0
    rng = np.random.default_rng(np.random.SeedSequence([opts.seed or 0, RECORD_STREAM, session]))
    setters: list[TunnelSetter] = [OperatorPrompt(ask)] if ask is not None else []
    if kind == "sim":
        from sim.daq import SimDaq
        from sim.tunnel import TunnelStand

        stand = TunnelStand(clock)
        daq: DaqSource = SimDaq(stand, rng, serial=opts.serial or 1)  # type: ignore[arg-type]
        setters.append(SimTunnelSetter(stand))
    else:
        from flowdrone_app.backends.factory import make_daq

        daq = make_daq(opts.daq, _NoVehicle(), clock, rng)  # type: ignore[arg-type]
    if argv is not None:
        setters.append(CommandSetter(argv))
    async with daq:
        daq.start()
        dropped = files.open()
        if dropped:
            console.print(
                f"dropped {dropped} bytes off {files.csv_path.name}: a station the last run did not finish"
            )
        try:
            recorder = SweepRecorder(
                opts.plan,
                files,
                daq,
                clock,
                setters,
                ask,
                skip_failed=opts.skip_failed,
                console=console,
                progress=opts.progress,
            )
            result = await recorder.run()
        finally:
            files.close()
    result.dropped_bytes = dropped
    return result


def kept(out: Path) -> str:
    """What the files hold, for a message after the sweep stopped."""
    state = state_path_of(out)
    try:
        journal = _read_journal(state)
    except RecordError:
        return f"nothing was recorded to {out}"
    return (
        f"{len(journal.done)} of {journal.start.get('plan_stations')} stations ({journal.rows} rows) "
        "are kept "
        f"in {out}; the same command continues at the next station"
    )
