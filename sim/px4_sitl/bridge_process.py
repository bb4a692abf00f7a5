"""``BridgeProcess``: the PX4 simulator bridge (:mod:`sim.px4_sitl.bridge`) in a process of its own.

The bridge steps the physics in lockstep with PX4 and must not share the app's event loop (nor its
core: on 2 cores PX4, the bridge and the app each get what they need), so it runs as
``python -m sim.px4_sitl.bridge``. ``async with BridgeProcess(...)`` starts it with the flight's
configuration (a JSON file in a temporary folder), returns once it listens on TCP 4560+N (start PX4
then), sends it ``key`` when the mission starts (:meth:`key_wind`), and on the way out waits for it to end
(it ends when PX4 closes the link), stops it otherwise (``stop``, SIGTERM, SIGKILL), and keeps its
console and its record of the true state (``truth.npz``) in ``keep_dir``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import shutil
import signal
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig
from sim.px4_sitl.bridge import BridgeOptions

log = logging.getLogger(__name__)

LISTENING = "listening for PX4's simulator_mavlink"


class BridgeProcessError(RuntimeError):
    """The bridge could not start or failed: the message carries its last lines."""


class BridgeProcess:
    def __init__(
        self,
        cfg: FlowdroneConfig,
        options: BridgeOptions,
        keep_dir: Path | None = None,
        say: Callable[[str], None] | None = None,
        startup_timeout_s: float = 30.0,
    ) -> None:
        self.cfg = cfg
        self.options = options.validated()
        self.keep_dir = keep_dir
        self.say = say or (lambda text: log.info("%s", text))
        self.startup_timeout_s = startup_timeout_s
        self.lines: collections.deque[str] = collections.deque(maxlen=200)
        self.kept: list[Path] = []
        self.returncode: int | None = None
        self.keyed = False
        self.truth: tuple[np.ndarray, list[str], float] | None = None  # (rows, columns, wind key s)
        self._dir: Path | None = None
        self._proc: asyncio.subprocess.Process | None = None
        self._reader: asyncio.Task[None] | None = None
        self._listening = asyncio.Event()

    @property
    def truth_path(self) -> Path | None:
        return None if self._dir is None else self._dir / "truth.npz"

    def tail(self, n: int = 12) -> str:
        lines = list(self.lines)[-n:]
        return ("\n  " + "\n  ".join(lines)) if lines else ""

    async def __aenter__(self) -> Self:
        self._dir = Path(tempfile.mkdtemp(prefix=f"flowdrone-bridge-i{self.options.instance}-"))
        try:
            await self._start()
        except BaseException:
            await self._stop()
            raise
        return self

    async def _start(self) -> None:
        assert self._dir is not None
        o = self.options
        config = self._dir / "config.json"
        config.write_text(self.cfg.model_dump_json(), encoding="utf-8")
        cmd = [
            sys.executable,
            "-m",
            "sim.px4_sitl.bridge",
            "--config-json",
            str(config),
            "--instance",
            str(o.instance),
            "--seed",
            str(o.seed),
            "--speed-factor",
            f"{o.speed_factor:g}",
            "--sensor-noise",
            f"{o.sensor_noise:g}",
            "--truth",
            str(self.truth_path),
        ]
        if o.gps_wander_m is not None:
            cmd += ["--gps-wander-m", f"{o.gps_wander_m:g}"]
        if o.mast_url is not None:
            cmd += ["--mast-url", o.mast_url]
        if not o.mast_truth:
            cmd.append("--no-mast-truth")
        root = Path(__file__).resolve().parents[2]  # the checkout: sim/ importable from there
        self._proc = await asyncio.create_subprocess_exec(
            *cmd,
            cwd=root,
            stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            start_new_session=True,  # Ctrl-C reaches the app, which stops the bridge in order
        )
        self._reader = asyncio.create_task(self._read(), name="px4-bridge-console")
        waiter = asyncio.ensure_future(self._listening.wait())
        try:
            await asyncio.wait(
                [waiter, self._reader], timeout=self.startup_timeout_s, return_when="FIRST_COMPLETED"
            )
        finally:
            waiter.cancel()
        if not self._listening.is_set():
            await self._stop()
            raise BridgeProcessError(
                f"the PX4 simulator bridge did not start listening within {self.startup_timeout_s:.0f} s"
                f"{self.tail()}"
            )

    async def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        log_file = (self._dir / "bridge_console.log").open("w", encoding="utf-8") if self._dir else None
        try:
            async for raw in self._proc.stdout:
                line = raw.decode("utf-8", "replace").rstrip()
                self.lines.append(line)
                if log_file is not None:
                    log_file.write(line + "\n")
                    log_file.flush()
                if LISTENING in line:
                    self._listening.set()
                if line.startswith("px4-bridge:"):
                    self.say(line)
        finally:
            if log_file is not None:
                log_file.close()

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.returncode is None

    def returncode_now(self) -> int | None:
        return None if self._proc is None else self._proc.returncode

    async def wait_ended(self) -> None:
        """Until the bridge's process has ended."""
        if self._proc is not None:
            await self._proc.wait()

    async def tell_px4(self, pgid: int) -> None:
        """PX4's process group: the bridge stops it should the app die (after PX4's failsafe landed)."""
        await self._send(f"px4-pgid {pgid}")

    async def key_wind(self) -> None:
        """Start the mission's wind now (the controller has taken over: mission time 0)."""
        await self._send("key")
        self.keyed = True

    async def _send(self, line: str) -> None:
        if self._proc is None or self._proc.stdin is None or not self.running:
            raise BridgeProcessError(f"the PX4 simulator bridge is not running{self.tail()}")
        self._proc.stdin.write((line + "\n").encode())
        with contextlib.suppress(ConnectionError):
            await self._proc.stdin.drain()

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self._stop()

    async def _stop(self, wait_s: float = 5.0) -> None:
        proc = self._proc
        if proc is not None:
            if proc.returncode is None:  # PX4 gone, it ends by itself; else ask, then insist
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(proc.wait(), wait_s)
            for how in ("stop", signal.SIGTERM, signal.SIGKILL):
                if proc.returncode is not None:
                    break
                if how == "stop":
                    with contextlib.suppress(Exception):
                        assert proc.stdin is not None
                        proc.stdin.write(b"stop\n")
                        await proc.stdin.drain()
                else:
                    with contextlib.suppress(ProcessLookupError):
                        proc.send_signal(how)  # type: ignore[arg-type]
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(proc.wait(), wait_s)
            self.returncode = proc.returncode
            if proc.stdin is not None:
                proc.stdin.close()
        if self._reader is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._reader, 2.0)
        self._keep()
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None

    def _load_truth(self) -> None:
        path = self.truth_path
        if path is None or not path.exists():
            return
        try:
            with np.load(path) as z:
                self.truth = (np.array(z["rows"]), [str(c) for c in z["columns"]], float(z["wind_key_s"]))
        except (OSError, ValueError, KeyError) as exc:
            log.warning("the bridge's truth record %s could not be read: %s", path, exc)

    def _keep(self) -> None:
        self._load_truth()
        if self.keep_dir is None or self._dir is None:
            return
        self.keep_dir.mkdir(parents=True, exist_ok=True)
        for name in ("truth.npz", "bridge_console.log"):
            src = self._dir / name
            if src.exists():
                dst = self.keep_dir / name
                shutil.copy2(src, dst)
                self.kept.append(dst)
