"""What the tests against a real PX4 SITL build share: finding the build (or the reason to skip), a
ground station on UDP 14550 (pymavlink, as QGroundControl listens there), and ``flowdrone fly`` as a user
types it.
"""

from __future__ import annotations

import functools
import socket
import stat
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path


from sim.px4_sitl.locate import BRIDGE_AIRFRAME_FILE, SIH_AIRFRAME, Px4Build, Px4BuildError, find_build
from sim.px4_sitl.process import GCS_REMOTE_PORT

ROOT = Path(__file__).resolve().parents[1]
SPEED = 4.0  # PX4_SIM_SPEED_FACTOR for the tests: a 30 s mission in ~8 s of wall time


def px4_build_or_reason() -> tuple[Px4Build | None, str]:
    try:
        return find_build(), ""
    except Px4BuildError as exc:
        return None, f"no PX4 SITL build: {exc}"


# PX4's custom modes (px4_custom_mode.h): main mode << 16 | sub mode << 24
MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
AUTO_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET"}


def px4_mode(custom_mode: int) -> str:
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = MAIN_MODES.get(main, f"MAIN{main}")
    return f"AUTO_{AUTO_MODES.get(sub, sub)}" if main == 4 else name


@dataclass(frozen=True)
class Seen:
    t_mono: float
    mode: str
    armed: bool


class GroundStation:
    """A ground station (system 255) listening where PX4 SITL sends its ground-station link (UDP 14550):
    it records PX4's heartbeats (mode, armed) and status texts, and can read a parameter and set a mode,
    beside the app on PX4's API link."""

    def __init__(self, sysid: int, port: int = GCS_REMOTE_PORT) -> None:
        from pymavlink import mavutil

        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError as exc:
            raise RuntimeError(f"UDP {port} is taken (a ground station runs here?): {exc}") from None
        finally:
            probe.close()
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="common")
        self.modes: list[Seen] = []
        self.texts: list[str] = []
        self.params: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="test-gcs")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.2)
            if msg is None or msg.get_srcSystem() != self.sysid:
                continue
            kind = msg.get_type()
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                seen = Seen(time.monotonic(), px4_mode(msg.custom_mode), bool(msg.base_mode & 128))
                if not self.modes or (self.modes[-1].mode, self.modes[-1].armed) != (seen.mode, seen.armed):
                    self.modes.append(seen)
            elif kind == "STATUSTEXT":
                self.texts.append(msg.text)
            elif kind == "PARAM_VALUE":
                self.params[msg.param_id] = msg.param_value

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, active

    def read_param(self, name: str, timeout_s: float = 5.0) -> float:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.heartbeat()
            self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
            time.sleep(0.2)
            if name in self.params:
                return self.params[name]
        raise AssertionError(f"PX4 never answered PARAM_REQUEST_READ {name}")

    def set_mode(self, main: int, sub: int = 0) -> None:
        from pymavlink import mavutil

        self.heartbeat()
        self.conn.mav.command_long_send(
            self.sysid, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, 1, main, sub, 0, 0, 0, 0
        )

    def forget(self) -> None:
        """What was seen so far forgotten: a flight flown again starts a fresh record."""
        self.modes.clear()
        self.texts.clear()
        self.params.clear()

    def mode_names(self) -> list[str]:
        return [s.mode + ("" if s.armed else " (disarmed)") for s in self.modes]

    def story(self) -> str:
        """The modes seen and PX4's last status texts: what a failed wait shows."""
        return f"modes seen: {self.mode_names()}; PX4 said: {self.texts[-12:]}"

    def wait_mode(self, mode: str, timeout_s: float, armed: bool | None = None, after: int = 0) -> Seen:
        """The first heartbeat (from the ``after``-th change on) in ``mode``, waited for."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for s in self.modes[after:]:
                if s.mode == mode and (armed is None or s.armed == armed):
                    return s
            time.sleep(0.02)
        raise AssertionError(f"PX4 never reached {mode} (armed {armed}); {self.story()}")

    def wait_change(self, timeout_s: float, after: int) -> Seen:
        """The first change of mode or arming from the ``after``-th on, waited for."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if len(self.modes) > after:
                return self.modes[after]
            time.sleep(0.02)
        raise AssertionError(f"PX4's mode did not change; {self.story()}")

    def wait_disarmed(self, timeout_s: float) -> Seen:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.modes and not self.modes[-1].armed:
                return self.modes[-1]
            time.sleep(0.05)
        raise AssertionError(f"PX4 did not disarm; {self.story()}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


SIH_STALL_SIGN = "Preflight Fail: No valid data from Baro 0"


def sih_stalls(log_dir: Path) -> list[Path]:
    """The PX4 console logs under ``log_dir`` of SIH flights whose simulated sensors stopped after arming.

    PX4 v1.15's SIH, now and then, stops publishing baro, magnetometer, battery and its PWM outputs
    right after arming (the whole ``hp_default`` work queue goes quiet while the IMU and the clock go on:
    EKF2 loses position, PX4 blind-lands and locks down): 1 of 17 SIH flights kept on the test machine,
    none of 279 through FlowDrone's simulator bridge. It is PX4's simulator failing, not what a test
    here asks about."""
    stalled = []
    for log in sorted(log_dir.rglob("px4_console.log")):
        text = log.read_text(errors="replace")
        if "simulator_sih" not in text:
            continue
        armed_at = text.find("Armed by external command")
        if armed_at >= 0 and SIH_STALL_SIGN in text[armed_at:]:
            stalled.append(log)
    return stalled


def px4_console(log_dir: Path) -> str:
    """The console log PX4 left under ``log_dir`` (the one flight flown there)."""
    logs = sorted(log_dir.rglob("px4_console.log"))
    assert len(logs) == 1, f"one PX4 console log expected under {log_dir}, found {logs}"
    return logs[0].read_text(errors="replace")


def rerun_once_if_sih_stalled(test):
    """A flight test against SIH flown once more, in a fresh folder, when its first flight failed and
    PX4's console log shows SIH's sensor stall (``sih_stalls``); any other failure stands."""

    @functools.wraps(test)
    def run(tmp_path: Path, gcs: GroundStation):
        try:
            return test(tmp_path, gcs)
        except AssertionError:
            stalled = sih_stalls(tmp_path)
            if not stalled:
                raise
        warnings.warn(
            f"PX4's SIH stopped its simulated sensors after arming ({stalled[0]}): flown again", stacklevel=2
        )
        gcs.forget()
        again = tmp_path / "flown-again"
        again.mkdir()
        return test(again, gcs)

    return run


def fly_command(log_dir: Path, *args: str) -> list[str]:
    """``flowdrone fly`` as a user types it, without a dashboard, JSON on stdout."""
    return [
        sys.executable,
        "-m",
        "flowdrone_app.cli",
        "fly",
        "--no-dashboard",
        "--json",
        "--log-dir",
        str(log_dir),
        *args,
    ]


def run_app(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)


class UdpRelay:
    """A cable between PX4's API link and the app that can be cut: it listens where PX4 sends (its
    remote port) and forwards to the app's port, and the app's replies back to PX4. ``cut()`` drops
    everything from then on, both ways: a lost link, with both ends still running."""

    def __init__(self, listen_port: int, app_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", listen_port))
        self.sock.settimeout(0.1)
        self.app = ("127.0.0.1", app_port)
        self.px4: tuple[str, int] | None = None
        self.forwarded = 0
        self._cut = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="test-relay")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if self._cut.is_set():
                continue
            if addr == self.app:
                if self.px4 is not None:
                    self.sock.sendto(data, self.px4)
            else:
                self.px4 = addr
                self.sock.sendto(data, self.app)
            self.forwarded += 1

    def cut(self) -> None:
        self._cut.set()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def fake_build(root: Path, *, elf: bool = True, executable: bool = True, airframe: bool = True) -> Path:
    """A folder shaped like PX4's build/px4_sitl_default (what the finder checks; nothing runs it)."""
    (root / "bin").mkdir(parents=True)
    px4 = root / "bin" / "px4"
    px4.write_bytes((b"\x7fELF" if elf else b"#!/bin/sh") + b"\0" * 60)
    if executable:
        px4.chmod(px4.stat().st_mode | stat.S_IXUSR)
    (root / "bin" / "px4-shutdown").symlink_to("px4")
    (root / "etc" / "init.d-posix" / "airframes").mkdir(parents=True)
    (root / "etc" / "init.d-posix" / "rcS").write_text("#!/bin/sh\n")
    if airframe:
        for name in (SIH_AIRFRAME, BRIDGE_AIRFRAME_FILE):
            (root / "etc" / "init.d-posix" / "airframes" / name).write_text("#!/bin/sh\n")
    (root / "src" / "lib" / "version").mkdir(parents=True)
    (root / "src" / "lib" / "version" / "build_git_version.h").write_text(
        '#define PX4_GIT_TAG_STR "v1.15.2"\n'
    )
    return root
