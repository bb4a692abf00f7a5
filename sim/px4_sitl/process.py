"""``Px4Sitl``: one PX4 SITL process (SIH quad-X, headless), started, watched and always stopped.

``async with Px4Sitl(build) as px4:`` starts ``bin/px4 -d -i N -w WORKDIR etc`` in a fresh working
folder (PX4 writes its parameters, dataman and ULog there) with ``PX4_SIM_MODEL=sihsim_quadx``,
``PX4_SIMULATOR=sihsim``, ``HEADLESS=1`` and ``PX4_SIM_SPEED_FACTOR``, reads its console line by line,
and returns once PX4's startup script has finished (``Startup script returned successfully``). It is
not yet healthy then: EKF2 waits for GPS quality for ~35 s of PX4 time, which the MAVSDK backend waits
for (``link.ready_timeout_s``). On every way out, the process group is stopped (SIGTERM, the way PX4's
own shell stops it, then SIGKILL after ``stop_timeout_s``), the console log and the ULog are kept in
``keep_dir`` when one is given, and the working folder is removed.

Ports of instance N, as PX4's ``rcS`` opens them (PX4 binds 0.0.0.0 but sends to localhost only):
the onboard link from UDP 14580+N to 14540+N (MAVSDK listens there), the ground-station link from
18570+N to 14550. A free instance is picked when none is named, so two flights can run side by side.

Run as root, PX4 would give its work queues real-time priority (SCHED_FIFO), which can starve a
shared machine: the capability is dropped for its process (``setpriv``, util-linux) where it exists.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import fcntl
import logging
import math
import os
import re
import shutil
import signal
import socket
import tempfile
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from types import TracebackType
from typing import Self

from sim.px4_sitl.locate import Px4Build

log = logging.getLogger(__name__)

ONBOARD_REMOTE_PORT = 14540  # + instance: where PX4 sends its onboard (API) link; MAVSDK listens here
ONBOARD_LOCAL_PORT = 14580  # + instance: PX4's own end of it
GCS_LOCAL_PORT = 18570  # + instance: PX4's end of the ground-station link
GCS_REMOTE_PORT = 14550  # a ground station (QGroundControl) listens here, for every instance
MAX_INSTANCES = 10
SPEED_FACTOR_RANGE = (0.5, 10.0)  # PX4 SITL measured 9.4x real time at 10 with SIH
SIMULATORS = ("sih", "bridge")  # PX4's built-in SIH quad-X, or FlowDrone's vehicle (sim.px4_sitl.bridge)
BRIDGE_AIRFRAME = "none_iris"  # 10016: a generic quad-X for an external simulator (simulator_mavlink)
STARTED_LINE = "Startup script returned successfully"
READY_LINE = "Ready for takeoff!"


class Px4SitlError(RuntimeError):
    """PX4 SITL could not be started or died: the message carries its last console lines."""


def _udp_port_free(port: int, host: str = "0.0.0.0") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _instance_locked(instance: int) -> bool:
    """Whether a PX4 server of that instance runs on this machine (it holds /tmp/px4_lock-N)."""
    path = Path(f"/tmp/px4_lock-{instance}")
    if not path.exists():
        return False
    try:
        with path.open("a") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(f, fcntl.LOCK_UN)
    except OSError:
        return True
    return False


def instance_free(instance: int) -> bool:
    """No PX4 server of that instance, and its UDP ports (PX4's and the app's) are free."""
    ports = (ONBOARD_REMOTE_PORT + instance, ONBOARD_LOCAL_PORT + instance, GCS_LOCAL_PORT + instance)
    return not _instance_locked(instance) and all(_udp_port_free(p) for p in ports)


def _claim(instance: int) -> int | None:
    """A FlowDrone lock on ``instance`` (an open file descriptor holding flock), so that two flights
    started at once never pick the same one; None if another FlowDrone holds it."""
    fd = os.open(
        f"{tempfile.gettempdir()}/flowdrone-px4-instance-{instance}.lock", os.O_RDWR | os.O_CREAT, 0o666
    )
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def pick_instance() -> tuple[int, int]:
    """The lowest free instance and the FlowDrone lock held on it."""
    for i in range(MAX_INSTANCES):
        fd = _claim(i)
        if fd is None:
            continue
        if instance_free(i):
            return i, fd
        os.close(fd)
    raise Px4SitlError(
        f"no free PX4 SITL instance 0..{MAX_INSTANCES - 1}: each already runs a PX4, or its UDP ports "
        f"({ONBOARD_REMOTE_PORT}+N, {ONBOARD_LOCAL_PORT}+N, {GCS_LOCAL_PORT}+N) are in use"
    )


def check_speed_factor(speed_factor: float) -> float:
    lo, hi = SPEED_FACTOR_RANGE
    if not (math.isfinite(speed_factor) and lo <= speed_factor <= hi):
        raise ValueError(f"PX4 SITL speed factor {speed_factor}: must be within {lo:g} .. {hi:g}")
    return float(speed_factor)


_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")  # PX4's names: at most 16 characters


def check_params(params: dict[str, float]) -> dict[str, float]:
    """PX4 parameters to set at startup: names as PX4 spells them, finite numbers (or ValueError)."""
    out = {}
    for name, value in params.items():
        if not _PARAM_NAME.match(name):
            raise ValueError(f"PX4 parameter name {name!r}: expected PX4's spelling, e.g. EKF2_HGT_REF")
        if not math.isfinite(float(value)):
            raise ValueError(f"PX4 parameter {name}={value}: must be a finite number")
        out[name] = float(value)
    return out


class Px4Sitl:
    """One PX4 SITL process; see the module."""

    def __init__(
        self,
        build: Px4Build,
        speed_factor: float = 1.0,
        instance: int | None = None,
        keep_dir: Path | None = None,
        startup_timeout_s: float = 60.0,
        stop_timeout_s: float = 10.0,
        on_line: Callable[[str], None] | None = None,
        say: Callable[[str], None] | None = None,
        params: dict[str, float] | None = None,
        simulator: str = "sih",
        before_start: Callable[[int], Awaitable[None]] | None = None,
    ) -> None:
        """``before_start``: awaited with the instance once it is claimed, before PX4 starts (the
        bridge PX4 connects to is started there)."""
        if simulator not in SIMULATORS:
            raise ValueError(f"PX4 SITL simulator {simulator!r}: expected one of {', '.join(SIMULATORS)}")
        self.simulator = simulator
        self.before_start = before_start
        self.build = build
        self.params = check_params(params or {})
        self.speed_factor = check_speed_factor(speed_factor)
        if instance is not None and not 0 <= instance < MAX_INSTANCES:
            raise ValueError(f"PX4 SITL instance {instance}: must be 0..{MAX_INSTANCES - 1}")
        for name, value in (("startup_timeout_s", startup_timeout_s), ("stop_timeout_s", stop_timeout_s)):
            if not (math.isfinite(value) and 0 < value <= 600):
                raise ValueError(f"Px4Sitl {name} {value}: must be within 0 .. 600 s")
        self.requested_instance = instance
        self.instance = -1
        self.keep_dir = keep_dir
        self.startup_timeout_s = startup_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.on_line = on_line
        self.say = say or (lambda text: log.info("%s", text))
        self.workdir: Path | None = None
        self.lines: collections.deque[str] = collections.deque(maxlen=60)
        self.kept: list[Path] = []  # what was kept in keep_dir at the end
        self.started_monotonic_s = math.nan
        self.ready_for_takeoff_s = math.nan  # wall seconds from start to PX4's "Ready for takeoff!"
        self.returncode: int | None = None
        self._proc: asyncio.subprocess.Process | None = None
        self._reader: asyncio.Task[None] | None = None
        self._started = asyncio.Event()
        self._console: object = None
        self._lock_fd: int | None = None

    # --- what a client connects to ------------------------------------------------------------
    @property
    def mavsdk_url(self) -> str:
        """The onboard (API) link, as MAVSDK names it: PX4 sends there, from ONBOARD_LOCAL_PORT+N."""
        return f"udpin://127.0.0.1:{ONBOARD_REMOTE_PORT + self.instance}"

    @property
    def gcs_port(self) -> int:
        """PX4's end of the ground-station link (it sends to 127.0.0.1:14550 from here)."""
        return GCS_LOCAL_PORT + self.instance

    @property
    def pid(self) -> int | None:
        """PX4's process id (its process group's too: it runs in a session of its own)."""
        return None if self._proc is None else self._proc.pid

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.returncode is None

    # --- lifecycle ----------------------------------------------------------------------------
    def command(self) -> list[str]:
        cmd = [
            str(self.build.px4),
            "-d",
            "-i",
            str(self.instance),
            "-w",
            str(self.workdir),
            str(self.build.etc),
        ]
        setpriv = shutil.which("setpriv")
        if os.geteuid() == 0 and setpriv is not None:
            # no real-time priority for PX4's threads on a shared machine
            drop = "-sys_nice"
            cmd = [
                setpriv,
                f"--inh-caps={drop}",
                f"--ambient-caps={drop}",
                f"--bounding-set={drop}",
                "--",
                *cmd,
            ]
        return cmd

    def environment(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("PX4_", "HEADLESS"))}
        if self.params:  # rcS sources px4-rc.params from PATH ("user defined params for instances")
            assert self.workdir is not None
            env["PATH"] = f"{self.workdir / 'rc'}{os.pathsep}{env.get('PATH', '')}"
        if self.simulator == "sih":
            env.update(PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        else:  # simulator_mavlink: PX4 connects to TCP 4560+N, where sim.px4_sitl.bridge listens
            env.update(PX4_SIM_MODEL=BRIDGE_AIRFRAME)
        env.update(HEADLESS="1", PX4_SIM_SPEED_FACTOR=f"{self.speed_factor:g}")
        return env

    async def __aenter__(self) -> Self:
        if self.requested_instance is None:
            self.instance, self._lock_fd = pick_instance()
        else:
            self.instance = self.requested_instance
            self._lock_fd = _claim(self.instance)
        if self.requested_instance is not None and (
            self._lock_fd is None or not instance_free(self.instance)
        ):
            self._release()
            raise Px4SitlError(
                f"PX4 SITL instance {self.instance} is taken: a PX4 runs with it, or UDP port "
                f"{ONBOARD_REMOTE_PORT + self.instance}/{ONBOARD_LOCAL_PORT + self.instance}/"
                f"{GCS_LOCAL_PORT + self.instance} is in use (leave the instance out to pick a free one)"
            )
        self.workdir = Path(tempfile.mkdtemp(prefix=f"flowdrone-px4-i{self.instance}-"))
        try:
            if self.before_start is not None:
                await self.before_start(self.instance)
            await self._start()
        except BaseException:
            await self._stop()
            raise
        return self

    async def _start(self) -> None:
        assert self.workdir is not None
        if self.params:
            (self.workdir / "rc").mkdir()
            lines = [f"param set {name} {value:.9g}" for name, value in self.params.items()]
            (self.workdir / "rc" / "px4-rc.params").write_text(
                "#!/bin/sh\n# FlowDrone: parameters asked for this PX4 SITL\n" + "\n".join(lines) + "\n"
            )
        self._console = (self.workdir / "px4_console.log").open("w", encoding="utf-8")
        physics = "SIH quad-X" if self.simulator == "sih" else f"{BRIDGE_AIRFRAME} on FlowDrone's simulator"
        self.say(
            f"starting PX4 SITL {self.build.version} ({physics}, headless, x{self.speed_factor:g} speed, "
            f"instance {self.instance}) from {self.build.root} in {self.workdir}"
        )
        self.started_monotonic_s = time.monotonic()
        self._proc = await asyncio.create_subprocess_exec(
            *self.command(),
            cwd=self.workdir,
            env=self.environment(),
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            start_new_session=True,  # its own process group: stopped as one, and no Ctrl-C reaches it
        )
        self._reader = asyncio.create_task(self._read(), name=f"px4-sitl-{self.instance}-console")
        waiter = asyncio.ensure_future(self._started.wait())
        try:
            done, _ = await asyncio.wait(
                [waiter, self._reader], timeout=self.startup_timeout_s, return_when=asyncio.FIRST_COMPLETED
            )
        finally:
            waiter.cancel()
        if not self._started.is_set():
            if self._proc.returncode is not None or self._reader in done:
                await self._proc.wait()
                raise Px4SitlError(
                    f"PX4 SITL exited during startup (status {self._proc.returncode}){self._tail()}"
                )
            within = f"within {self.startup_timeout_s:.0f} s"
            raise Px4SitlError(f"PX4 SITL did not finish its startup script {within}{self._tail()}")
        self.say(
            f"PX4 SITL started in {time.monotonic() - self.started_monotonic_s:.1f} s: "
            f"MAVLink API {self.mavsdk_url}, ground station 127.0.0.1:{GCS_REMOTE_PORT} "
            f"(from UDP {self.gcs_port})"
        )

    async def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        console = self._console
        while True:
            raw = await self._proc.stdout.readline()
            if not raw:
                return
            line = raw.decode("utf-8", errors="replace").rstrip("\r\n")
            if console is not None:
                console.write(line + "\n")  # type: ignore[attr-defined]
                console.flush()  # type: ignore[attr-defined]
            if not line.strip():
                continue
            self.lines.append(line)
            if STARTED_LINE in line:
                self._started.set()
            if READY_LINE in line and math.isnan(self.ready_for_takeoff_s):
                self.ready_for_takeoff_s = time.monotonic() - self.started_monotonic_s
            if self.on_line is not None:
                self.on_line(line)

    async def wait_exit(self) -> int:
        """Until the process ends by itself (its status)."""
        if self._proc is None:
            raise RuntimeError("Px4Sitl used outside 'async with'")
        return await self._proc.wait()

    def tail(self, n: int = 15) -> str:
        """PX4's last console lines, to append to a message."""
        return self._tail(n)

    def _tail(self, n: int = 15) -> str:
        lines = list(self.lines)[-n:]
        return (":\n  " + "\n  ".join(lines)) if lines else " (it printed nothing)"

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self._stop()

    async def _stop(self) -> None:
        proc = self._proc
        if proc is not None and proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                await asyncio.wait_for(asyncio.shield(proc.wait()), self.stop_timeout_s)
            except TimeoutError:
                self.say(f"PX4 SITL did not exit within {self.stop_timeout_s:.0f} s of SIGTERM: killed")
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # whatever of its group is left
            await proc.wait()
        if proc is not None:
            self.returncode = proc.returncode
        if self._reader is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(self._reader, 2.0)
            self._reader = None
        if self._console is not None:
            self._console.close()  # type: ignore[attr-defined]
            self._console = None
        if self.workdir is not None:
            self._keep()
            shutil.rmtree(self.workdir, ignore_errors=True)
            self.workdir = None
        if self.instance >= 0 and not _instance_locked(self.instance):
            # PX4's client socket would mislead px4-* clients; its lock file is harmless (flock)
            with contextlib.suppress(OSError):
                Path(f"/tmp/px4-sock-{self.instance}").unlink()
        self._release()

    def _release(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # releases the flock
            self._lock_fd = None

    def _keep(self) -> None:
        """The console log and every ULog into ``keep_dir`` (named by instance and start)."""
        if self.keep_dir is None or self.workdir is None:
            return
        try:
            self.keep_dir.mkdir(parents=True, exist_ok=True)
            console = self.workdir / "px4_console.log"
            if console.exists():
                target = self.keep_dir / "px4_console.log"
                shutil.copy2(console, target)
                self.kept.append(target)
            for ulog in (
                sorted((self.workdir / "log").rglob("*.ulg")) if (self.workdir / "log").exists() else []
            ):
                target = self.keep_dir / ulog.name
                shutil.copy2(ulog, target)
                self.kept.append(target)
        except OSError as exc:  # the flight's own log is already safe; say what was not kept
            self.say(f"PX4's logs could not be kept in {self.keep_dir}: {exc}")
