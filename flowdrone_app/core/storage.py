"""What reached the disk of a file written as the flight goes: the bookkeeping the flight log and the
DAQ recording share, so that a full disk is reported alike for both. Pure: the writers do the I/O and
tell this record what happened.
"""

from __future__ import annotations

import errno
from dataclasses import dataclass
from typing import Any


@dataclass
class DiskRecord:
    what: str  # "flight log", "DAQ recording"
    path: str
    last_t: float | None = None  # mission time of the last row in the file
    stop_t: float | None = None  # mission time of the first row that did not reach it
    stopped: bool = False  # set once: from then on rows are only counted
    reason: str | None = None
    errno_name: str | None = None

    def stop(self, exc: OSError, prefix: str = "", suffix: str = "") -> str:
        """Writing stopped because of ``exc``; the line to log."""
        self.stopped = True
        self.reason = prefix + (exc.strerror or str(exc)) + suffix
        self.errno_name = errno.errorcode.get(exc.errno or 0)
        at = self.stopped_at_t
        when = "?" if at is None else f"{at:.2f}"
        return f"{self.what} {self.path}: stopped at t = {when} s: {self.reason}; the flight goes on"

    @property
    def stopped_at_t(self) -> float | None:
        """Mission time of the first row lost (the last row written when none was lost yet); None while
        writing goes on."""
        if not self.stopped:
            return None
        return self.stop_t if self.stop_t is not None else self.last_t

    def status(self, rows_written: int, rows_lost: int) -> dict[str, Any]:
        """``ok``, ``reason``, ``errno``, ``logging_stopped_at_t_s``, ``last_logged_t_s``, ``rows_written``,
        ``rows_lost``: what a flight's result says of the file."""
        return {
            "ok": not self.stopped,
            "reason": self.reason,
            "errno": self.errno_name,
            "logging_stopped_at_t_s": self.stopped_at_t,
            "last_logged_t_s": self.last_t,
            "rows_written": rows_written,
            "rows_lost": rows_lost,
        }
