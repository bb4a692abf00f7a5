"""Link faults on ``flowdrone sim-vehicle`` (``--inject-fault link:TYPE@T:S``): the option, the rules on
the setpoints, and flights through the real MAVSDK library with the app, each vehicle in a process of
its own (as in ``tests/test_mavsdk_vehicle.py``).

T is mission time: seconds since the vehicle's first OFFBOARD entry, the app's mission time 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from flowdrone_app.app import FlightError, FlightRequest, fly_sync
from flowdrone_app.config import load_config
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.core.faults import Fault
from sim.mavlink_commander import RateSetpoint
from sim.mavlink_protocol import LINK_DELAY_S, LinkFaults
from sim.mavlink_px4 import FlightMode
from sim.mavlink_vehicle import MavlinkSimVehicle, SimVehicleOptions, main

ROOT = Path(__file__).resolve().parents[1]
MISSION = [
    "mission.calm_time_s=3",
    "mission.gust_time_s=0",
    "link.ready_hold_s=0",
]  # 3 s of hover in calm air: 120 ticks
SP = RateSetpoint((0.0, 0.0, 0.0), 0.5)


# --- the option -----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("mast2:stuck@1:1", "--inject-fault 'mast2:stuck@1:1': the sim vehicle injects link faults only"),
        ("daq:off@1:1", "not daq faults"),
        ("link:stuck@1:1", "link fails as off, delayed, intermittent; not 'stuck'"),
        ("link:off@1", "expected TARGET:TYPE@T:S"),
        ("link:off", "expected TARGET:TYPE@T:S"),
        ("radio:off@1:1", "expected TARGET:TYPE@T:S"),
        ("link:off@-1:1", "T must be in"),
        ("link:off@1:0", "S in"),
    ],
)
def test_a_bad_inject_fault_exits_2_naming_the_option(spec, message, capsys):
    assert main(["--mast-url", "none", "--inject-fault", "link:off@1:1", "--inject-fault", spec]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sim-vehicle: error: --inject-fault") and message in err


def test_link_faults_are_options_and_documented(capsys):
    opts = SimVehicleOptions(faults=(Fault.parse("link:off@10:2"), Fault.parse("link:delayed@1:0.5")))
    assert opts.validated().faults[1] == Fault("link", "delayed", 1.0, 0.5)
    with pytest.raises(ConfigError, match="--inject-fault 'policy:off@1:1'"):
        SimVehicleOptions(faults=(Fault.parse("policy:off@1:1"),)).validated()
    assert SimVehicleOptions().faults == ()  # no fault unless asked for
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "--inject-fault link:TYPE@T:S" in out
    for kind in ("link:off", "link:delayed", "link:intermittent"):
        assert kind in out


# --- the rules, on their own ------------------------------------------------------------------------
def _faults(*specs: str) -> tuple[LinkFaults, list[tuple[float, str]]]:
    said: list[tuple[float, str]] = []
    return LinkFaults([Fault.parse(s) for s in specs], lambda t, text: said.append((t, text))), said


def test_off_and_intermittent_drop_only_inside_their_window_of_mission_time():
    lf, said = _faults("link:off@1:0.5", "link:intermittent@2:0.5")
    assert lf.admit(100.0) == 100.0  # before the first OFFBOARD entry: no mission time, no fault
    lf.t0_s = 10.0  # the first OFFBOARD entry, s since boot
    ts = [10.0 + k * 0.025 for k in range(120)]  # 3 s of a 40 Hz stream
    fates = [lf.admit(t) for t in ts]
    lost = [t - 10.0 for t, f in zip(ts, fates, strict=True) if f is None]
    off = [t for t in lost if t < 1.6]
    assert len(off) == 20 and min(off) == pytest.approx(1.0) and max(off) == pytest.approx(1.475)
    inter = [t for t in lost if t >= 2.0]
    assert len(inter) == 10 and inter == pytest.approx([2.0 + 0.05 * k for k in range(10)])
    assert all(f == t for t, f in zip(ts, fates, strict=True) if f is not None)  # the others: on time
    assert lf.dropped == 30 and [r.dropped for r in lf.records] == [20, 10]
    assert [r.seen for r in lf.records] == [20, 20]
    assert [t for t, _ in said] == pytest.approx([11.0, 11.5, 12.0, 12.5])
    assert said[0][1] == "Fault injection: link:off@1:0.5 started (every setpoint dropped for 0.5 s)"
    assert said[1][1] == "Fault injection: link:off@1:0.5 over: 20 of 20 setpoints dropped"
    assert said[3][1] == "Fault injection: link:intermittent@2:0.5 over: 10 of 20 setpoints dropped"


def test_delayed_setpoints_are_released_in_order_and_nothing_overtakes_them():
    lf, said = _faults("link:delayed@1:0.5")
    lf.t0_s = 0.0
    released: list[tuple[float, float]] = []  # (arrival, release)
    for k in range(3 * 240):  # 3 s of physics steps at 240 Hz, a setpoint every 6th (40 Hz)
        t = k / 240
        released += [(thrust, release_s) for release_s, _sp, thrust in lf.due(t)]  # arrival in thrust
        if k % 6 == 0:
            r = lf.admit(t)
            assert r is not None
            if r > t:
                lf.hold(r, SP, t)
            else:
                released.append((t, t))
    late = [(a, r) for a, r in released if r > a + 1e-9]
    assert [a for a, _ in released] == sorted(a for a, _ in released)  # in order
    assert lf.delayed == lf.records[0].delayed == 20 and lf.queued == 0
    in_window = [(a, r) for a, r in late if 1.0 <= a < 1.5]
    assert len(in_window) == 20 and all(r == pytest.approx(a + LINK_DELAY_S) for a, r in in_window)
    # after the window the latency drains: the next ones wait behind the last delayed one, no longer
    after = [(a, r) for a, r in late if a >= 1.5]
    assert len(after) == 11 and all(r == pytest.approx(1.475 + LINK_DELAY_S) for _, r in after)
    assert all(r == pytest.approx(a) for a, r in released if a > 1.475 + LINK_DELAY_S - 1e-9)
    assert said[1] == (
        pytest.approx(1.5),
        "Fault injection: link:delayed@1:0.5 over: 20 setpoints delayed 0.3 s",
    )


# --- the vehicle's protocol and rate loop, in process (on the ground, unarmed: no flight needed) ---
class _Sender:
    """A ground station that only talks: MAVLink 2 frames on a UDP socket to the vehicle's port."""

    def __init__(self, sock: socket.socket, port: int) -> None:
        self.sock, self.addr = sock, ("127.0.0.1", port)
        self.mav = mavlink2.MAVLink(self, srcSystem=255, srcComponent=190)

    def write(self, frame: bytes) -> None:
        self.sock.sendto(frame, self.addr)

    def rates(self, thrust: float) -> None:
        self.mav.set_attitude_target_send(0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, thrust)

    def offboard(self) -> None:
        self.mav.command_long_send(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)


async def _stream_into_offboard(cfg, fault: str, seconds: float, **kw):
    """A vehicle with ``fault``; 40 Hz rate setpoints (the k-th with thrust k / 1000), OFFBOARD after
    0.3 s, for ``seconds`` of mission time. Returns (vehicle, [(k, sent monotonic)], modes seen)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    opts = SimVehicleOptions(
        urls=(f"udpout://127.0.0.1:{sock.getsockname()[1]}",), mast_url=None, ready_after_s=0.0,
        estimator="ideal", faults=(Fault.parse(fault),), **kw,
    )  # fmt: skip
    sent: list[tuple[int, float]] = []
    modes: list[tuple[float, FlightMode]] = []
    try:
        async with MavlinkSimVehicle(cfg, opts) as v:
            gcs = _Sender(sock, v.local_ports[0])
            t_next = time.monotonic()
            for k in range(1, 1000):
                now = time.monotonic()
                if k == 13:
                    gcs.offboard()
                key = v.wind.key_s
                if key is not None and v.now_s() - key > seconds:
                    break
                gcs.rates(k / 1000)
                sent.append((k, now))
                t_next += 0.025
                while time.monotonic() < t_next:
                    modes.append((v.now_s(), v.mode))
                    await asyncio.sleep(0.002)
            assert v.wind.key_s is not None, "never entered OFFBOARD"
            return v, sent, modes
    finally:
        sock.close()


def test_a_delayed_setpoint_reaches_the_rate_loop_0_3_s_late_and_the_loss_timer_sees_it_then(cfg):
    """Through the real protocol and physics loop: each setpoint sent in the window is flown 0.3 s after
    it was sent; the others at once. With COM_OF_LOSS_T = 0.2 s < 0.3 s the first 0.3 s of the window
    bring no setpoint to the rate loop, so PX4's failsafe holds: the timer counts releases, not arrivals."""
    v, sent, _ = asyncio.run(_stream_into_offboard(cfg, "link:delayed@0.5:0.5", 1.6))
    arrivals = {
        round(th * 1000): a for th, a in zip(v.protocol.setpoint_thrusts, v.setpoint_arrivals, strict=True)
    }
    t0 = v.boot_monotonic_s + v.wind.key_s  # the first OFFBOARD entry, on the monotonic clock
    lat = {k: arrivals[k] - t for k, t in sent if k in arrivals}
    assert len(lat) == len(sent) - 1 or len(lat) == len(sent)  # the last one may still be on its way
    in_window = [lat[k] for k, t in sent if 0.52 <= t - t0 < 0.98 and k in lat]
    outside = [lat[k] for k, t in sent if (t - t0 < 0.48 or t - t0 > 1.35) and k in lat]
    assert len(in_window) >= 15 and np.allclose(in_window, LINK_DELAY_S, atol=0.05), in_window
    assert len(outside) >= 25 and max(outside) < 0.05  # before the window, and once it drained
    assert v.setpoints_delayed == v.link_faults[0].delayed and 18 <= v.setpoints_delayed <= 22
    assert v.setpoints_dropped == 0 and v.mode is FlightMode.OFFBOARD  # 0.3 s < COM_OF_LOSS_T = 1 s

    v, _, modes = asyncio.run(_stream_into_offboard(cfg, "link:delayed@0.5:0.5", 1.0, of_loss_timeout_s=0.2))
    held = next(t for t, m in modes if m is FlightMode.HOLD and t > v.wind.key_s)
    assert held - v.wind.key_s == pytest.approx(0.5 + 0.2, abs=0.08)


def test_link_off_starves_the_loss_timer_in_process(cfg):
    v, _, modes = asyncio.run(_stream_into_offboard(cfg, "link:off@0.3:2", 1.0, of_loss_timeout_s=0.3))
    held = next(t for t, m in modes if m is FlightMode.HOLD and t > v.wind.key_s)
    assert held - v.wind.key_s == pytest.approx(0.3 + 0.3, abs=0.08)
    assert v.setpoints_dropped == v.link_faults[0].dropped >= 15  # 0.7 s of it so far, at 40 Hz
    assert v.link_faults[0].started and not v.link_faults[0].ended


# --- flown through MAVSDK -------------------------------------------------------------------------
def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Vehicle:
    """``python -m sim.mavlink_vehicle`` in a subprocess (no MAST side channel); its lines collected."""

    def __init__(self, faults: list[str]) -> None:
        self.port = _free_udp_port()
        cmd = [
            sys.executable, "-m", "sim.mavlink_vehicle", "--url", f"udpout://127.0.0.1:{self.port}",
            "--mast-url", "none", "--ready-after-s", "0.5", "--estimator", "ideal", "--disarm-land-s", "0.3",
            *[a for o in MISSION for a in ("--set", o)],
            *[a for f in faults for a in ("--inject-fault", f)],
        ]  # fmt: skip
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.wait_for("ready", 30.0)

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def wait_for(self, text: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            for line in list(self.lines):
                if text in line:
                    return line
            if time.monotonic() >= deadline:
                break
            if self.proc.poll() is not None:
                raise AssertionError(f"vehicle exited ({self.proc.returncode}):\n" + "\n".join(self.lines))
            time.sleep(0.05)
        raise AssertionError(f"vehicle never said {text!r}:\n" + "\n".join(self.lines))

    def at_s(self, text: str) -> float:
        """The vehicle time (s since boot) of its first line that holds ``text``."""
        m = re.search(r"\[\s*([\d.]+) s\]", self.wait_for(text, 0.0))
        assert m is not None
        return float(m[1])

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._reader.join(5)
        return "\n".join(self.lines)

    def request(self, log_dir: Path) -> FlightRequest:
        return FlightRequest(
            backend="mavsdk", url=f"udpin://127.0.0.1:{self.port}", daq="none", log_dir=log_dir
        )


@contextlib.contextmanager
def vehicle(*faults: str):
    v = Vehicle(list(faults))
    try:
        yield v
    finally:
        v.stop()


def _max_error_m(res) -> float:
    """The largest distance from the hover point over the flight, from its log (all three axes)."""
    log = np.genfromtxt(res.log_path, delimiter=",", names=True)
    err = [log[f"pos_enu_{a}_m"] - log[f"sp_pos_enu_{a}_m"] for a in "xyz"]
    return float(np.max(np.sqrt(sum(e * e for e in err))))


def _counts(line: str) -> tuple[int, int]:
    m = re.search(r"over: (\d+) of (\d+) setpoints dropped", line)
    assert m is not None, line
    return int(m[1]), int(m[2])


def test_a_link_off_shorter_than_the_loss_timeout_is_ridden_out_in_offboard(tmp_path):
    """link:off for 0.5 s (COM_OF_LOSS_T is 1 s): every setpoint in the window is lost, PX4 stays in
    OFFBOARD, the flight completes."""
    with vehicle("link:off@1:0.5") as v:
        res = fly_sync(v.request(tmp_path), load_config([], MISSION))
        v.wait_for("Disarmed", 20.0)
        assert res.success and res.loop["ticks"] == 120
        start, over = v.at_s("link:off@1:0.5 started"), v.at_s("link:off@1:0.5 over")
        assert start - v.at_s("Wind time 0") == pytest.approx(1.0, abs=0.01)
        assert over - start == pytest.approx(0.5, abs=0.01)
        dropped, seen = _counts(v.wait_for("link:off@1:0.5 over", 0.0))
        assert dropped == seen and 18 <= dropped <= 22, dropped  # 0.5 s of the app's 40 Hz
        assert not any("Failsafe" in line for line in v.lines)
        # it left OFFBOARD only when the app's flight was over (its Hold before landing)
        assert v.at_s("OFFBOARD -> AUTO_LOITER") > over + 1.0
    kinds = [e["kind"] for e in res.vehicle_events]
    assert "left-offboard" not in kinds and "landed" in kinds


def test_a_link_off_longer_than_the_loss_timeout_triggers_px4s_failsafe_and_the_app_hands_over(tmp_path):
    """link:off for 3 s: after COM_OF_LOSS_T = 1 s PX4's failsafe holds (AUTO_LOITER); the app sees a
    mode it did not ask for, ends the flight as handed over and sends no Land; the vehicle holds."""
    with vehicle("link:off@1:3") as v:
        with pytest.raises(FlightError, match="left offboard \\(now HOLD\\)") as err:
            fly_sync(
                v.request(tmp_path),
                load_config([], ["mission.calm_time_s=5", "mission.gust_time_s=0", "link.ready_hold_s=0"]),
            )
        fs = v.wait_for("OFFBOARD -> AUTO_LOITER", 2.0)
        assert "offboard loss failsafe" in fs
        assert v.at_s("Failsafe: offboard lost for 1 s, holding") - v.at_s("link:off@1:3 started") == (
            pytest.approx(1.0, abs=0.1)
        )
        v.wait_for("link:off@1:3 over", 5.0)  # still holding when the link comes back: nobody lands it
        time.sleep(0.5)
        assert not any("AUTO_LAND" in line or "Landing detected" in line for line in v.lines)
    side = json.loads(err.value.log_path.with_suffix(".json").read_text())
    kinds = [e["kind"] for e in side["result"]["vehicle_events"]]
    assert "handed-over" in kinds and "action" not in kinds[kinds.index("left-offboard") :]


def test_a_delayed_link_degrades_control_but_the_flight_completes(tmp_path):
    with vehicle("link:delayed@0.5:2") as v:
        res = fly_sync(v.request(tmp_path), load_config([], MISSION))
        v.wait_for("Disarmed", 20.0)
        over = v.wait_for("link:delayed@0.5:2 over", 0.0)
        m = re.search(r"over: (\d+) setpoints delayed 0.3 s", over)
        assert m is not None and 75 <= int(m[1]) <= 85, over  # 2 s of the app's 40 Hz
        assert not any("Failsafe" in line for line in v.lines)
    assert res.success and res.loop["ticks"] == 120
    assert _max_error_m(res) < 1.0  # calm air: the 0.3 s latency costs accuracy, not the vehicle


def test_an_intermittent_link_loses_every_other_setpoint_and_the_flight_completes(tmp_path):
    with vehicle("link:intermittent@0.5:2") as v:
        res = fly_sync(v.request(tmp_path), load_config([], MISSION))
        v.wait_for("Disarmed", 20.0)
        dropped, seen = _counts(v.wait_for("link:intermittent@0.5:2 over", 0.0))
        assert seen >= 70 and abs(2 * dropped - seen) <= 1, (dropped, seen)
        assert not any("Failsafe" in line for line in v.lines)
    assert res.success and res.loop["ticks"] == 120
    assert _max_error_m(res) < 0.5
