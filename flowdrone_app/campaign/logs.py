"""The layout of a campaign folder and how its flight logs are found and judged.

    DIR/campaign.json            the spec, the resolved flight list, each flight's status, the runs
    DIR/flights/<id>/flight.json the flight as the campaign resolved it (written before it is flown)
    DIR/flights/<id>/*.csv|.json|.daq.npy   its flight log (``flowdrone fly``'s format)
    DIR/flights/<id>/incomplete/ earlier partial or aborted logs of that flight, kept aside
    DIR/report/                  what ``flowdrone report DIR`` writes

A log is *finished* when its sidecar holds the flight's ``result`` (written when the flight ends) and is
not marked ``aborted``; anything else is *partial* (the process died mid-flight), *aborted* (the flight
failed) or *corrupt* (the sidecar is not readable JSON).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CAMPAIGN_JSON = "campaign.json"
FLIGHTS_DIR = "flights"
FLIGHT_JSON = "flight.json"
INCOMPLETE_DIR = "incomplete"
REPORT_DIR = "report"


@dataclass(frozen=True)
class FoundLog:
    csv: Path
    sidecar: Path | None
    state: str  # "finished", "aborted", "partial", "corrupt"
    meta: dict[str, Any] | None = None
    why: str = ""

    @property
    def finished(self) -> bool:
        return self.state == "finished"

    @property
    def path(self) -> Path:
        """The file to name in a message: the sidecar when it is what is broken, else the CSV."""
        if self.state == "corrupt" and self.meta is None and self.sidecar is not None:
            return self.sidecar
        return self.csv

    def files(self) -> list[Path]:
        """Every file of this log that exists (CSV, sidecar, DAQ recording, a half-written sidecar)."""
        stem = self.csv.with_suffix("")
        names = [
            self.csv,
            stem.with_suffix(".json"),
            stem.with_suffix(".daq.npy"),
            stem.with_suffix(".json.tmp"),
        ]
        if self.sidecar is not None:
            names.append(self.sidecar)
        out: list[Path] = []
        for p in names:
            if p.exists() and p not in out:
                out.append(p)
        return out


def _judge(sidecar: Path) -> FoundLog:
    csv = sidecar.with_suffix(".csv")
    try:
        meta = json.loads(sidecar.read_text(encoding="utf-8"))
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError, RecursionError) as exc:
        return FoundLog(csv, sidecar, "corrupt", None, f"sidecar not readable: {exc}")
    csv = sidecar.parent / str(meta.get("csv", csv.name))
    result = meta.get("result")
    if meta.get("aborted") or (isinstance(result, dict) and result.get("aborted")):
        # the flight log writes an aborted flight's ending as its result: {"aborted": true, "error": ...}
        why = meta.get("error") or (result.get("error") if isinstance(result, dict) else None)
        return FoundLog(csv, sidecar, "aborted", meta, str(why or "aborted"))
    if "result" not in meta:
        return FoundLog(csv, sidecar, "partial", meta, "no result in the sidecar: the flight did not end")
    if not csv.is_file():
        return FoundLog(csv, sidecar, "corrupt", meta, f"its CSV {csv.name} is missing")
    return FoundLog(csv, sidecar, "finished", meta)


def find_logs(flight_dir: Path) -> list[FoundLog]:
    """The flight logs directly in ``flight_dir`` (not those kept aside), sorted by name."""
    if not flight_dir.is_dir():
        return []
    found: list[FoundLog] = []
    claimed: set[Path] = set()
    for sidecar in sorted(flight_dir.glob("*.json")):
        if sidecar.name == FLIGHT_JSON:
            continue
        log = _judge(sidecar)
        found.append(log)
        claimed.add(log.csv)
    for csv in sorted(flight_dir.glob("*.csv")):
        if csv not in claimed:
            found.append(FoundLog(csv, None, "partial", None, "no sidecar"))
    return found


def finished_log(flight_dir: Path) -> FoundLog | None:
    """The flight's finished log (the first by name, should there be several), or None."""
    for log in find_logs(flight_dir):
        if log.finished:
            return log
    return None


def _free_name(folder: Path, name: str) -> Path:
    target = folder / name
    n = 1
    while target.exists():
        target = folder / f"{n}-{name}"
        n += 1
    return target


def set_aside(flight_dir: Path, paths: list[Path]) -> list[Path]:
    """Move ``paths`` into ``flight_dir/incomplete/`` without overwriting anything there."""
    aside = flight_dir / INCOMPLETE_DIR
    aside.mkdir(exist_ok=True)
    moved = []
    for p in paths:
        target = _free_name(aside, p.name)
        shutil.move(str(p), str(target))
        moved.append(target)
    return moved


def write_json_atomic(path: Path, data: Any) -> None:
    """A temp file renamed over ``path``; a failed write (a full disk) raises, leaves no temp file behind
    and the old ``path`` as it was."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("w", encoding="utf-8") as fh:
            fh.write(json.dumps(data, indent=2, default=str) + "\n")
        tmp.replace(path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def read_json(path: Path) -> Any | None:
    """The JSON in ``path``, or None when it is missing or not readable."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
