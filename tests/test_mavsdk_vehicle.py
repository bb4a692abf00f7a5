"""End to end through the real MAVSDK library against the MAVLink vehicle (``flowdrone sim-vehicle``),
on loopback UDP, each vehicle in a process of its own as PX4 SITL would be.

Short missions in the default suite (a few seconds of calm and gust); the full 30 s protocol is
marked slow (CI runs it too).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.app import FlightError, FlightRequest, fly, fly_sync
from flowdrone_app.config import load_config
from flowdrone_app.runtime.flight import LoopFault

ROOT = Path(__file__).resolve().parents[1]
# the sim vehicle's estimator has converged when it first reports healthy: no wait before arming
FAST_ARM = "link.ready_hold_s=0"
SHORT = ["mission.calm_time_s=1.5", "mission.gust_time_s=3.5", FAST_ARM]
LONG = ["mission.calm_time_s=20", "mission.gust_time_s=0", FAST_ARM]  # long enough to be interrupted


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class VehicleProcess:
    """``python -m sim.mavlink_vehicle`` in a subprocess; its output lines are collected."""

    def __init__(
        self, seed: int, overrides: list[str], extra: list[str] | None = None, fast: bool = True
    ) -> None:
        self.port, self.mast_port = _free_udp_port(), _free_udp_port()
        cmd = [
            sys.executable,
            "-m",
            "sim.mavlink_vehicle",
            "--url",
            f"udpout://127.0.0.1:{self.port}",
            "--mast-url",
            f"udp://127.0.0.1:{self.mast_port}",
            "--seed",
            str(seed),
            # fast: booted and converged at once, the truth in telemetry (the PX4-like defaults have their
            # own test, test_sim_vehicle_px4_like.py)
            *(["--ready-after-s", "1", "--estimator", "ideal"] if fast else []),
            *[a for o in overrides for a in ("--set", o)],
            *(extra or []),
        ]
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
        while time.monotonic() < deadline:
            for line in self.lines:
                if text in line:
                    return line
            if self.proc.poll() is not None:
                raise AssertionError(f"vehicle exited ({self.proc.returncode}):\n" + "\n".join(self.lines))
            time.sleep(0.05)
        raise AssertionError(f"vehicle never said {text!r}:\n" + "\n".join(self.lines))

    def after_lines(self, first: str) -> list[str]:
        """The lines after the first line that holds ``first`` (none if no line does)."""
        idx = next((i for i, line in enumerate(self.lines) if first in line), None)
        return [] if idx is None else self.lines[idx + 1 :]

    def after(self, first: str, then: str) -> bool:
        """``then`` appears in a line after the first line that holds ``first``."""
        return any(then in line for line in self.after_lines(first))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._reader.join(5)

    @property
    def app_url(self) -> str:
        return f"udpin://127.0.0.1:{self.port}"

    @property
    def daq(self) -> str:
        return f"udp:127.0.0.1:{self.mast_port}"


@contextlib.contextmanager
def vehicle_process(
    seed: int = 0, overrides: list[str] | None = None, extra: list[str] | None = None, fast: bool = True
):
    v = VehicleProcess(seed, overrides if overrides is not None else SHORT, extra, fast)
    try:
        yield v
    finally:
        v.stop()


def _app_command(v: VehicleProcess, log_dir: Path, overrides: list[str]) -> list[str]:
    """``flowdrone fly --backend mavsdk`` against ``v``, as a user types it (no MAST, no dashboard)."""
    sets = [a for o in overrides for a in ("--set", o)]
    return [
        sys.executable,
        "-m",
        "flowdrone_app.cli",
        "fly",
        "--backend",
        "mavsdk",
        "--url",
        v.app_url,
        "--daq",
        "none",
        "--no-dashboard",
        "--log-dir",
        str(log_dir),
        *sets,
    ]


def _request(v: VehicleProcess, tmp_path: Path, **kw) -> FlightRequest:
    kw.setdefault("daq", v.daq)
    return FlightRequest(backend="mavsdk", url=v.app_url, log_dir=tmp_path, **kw)


def _fly_and_meanwhile(v: VehicleProcess, tmp_path: Path, after_offboard_s: float, action) -> None:
    """Fly the LONG mission against ``v`` and, ``after_offboard_s`` into offboard, run ``action`` (in a
    thread: pymavlink and signals block, and the app's event loop must not wait for them)."""
    cfg = load_config([], LONG)

    async def run() -> None:
        async def meanwhile() -> None:
            while not any("-> OFFBOARD" in line for line in v.lines):
                await asyncio.sleep(0.05)
            await asyncio.sleep(after_offboard_s)
            await asyncio.to_thread(action)

        task = asyncio.create_task(meanwhile())
        try:
            await fly(_request(v, tmp_path, daq="none"), cfg)
        finally:
            task.cancel()

    asyncio.run(run())


def _ground_station_sets_mode(port: int, base: int, main: int, sub: int) -> None:
    """A second MAVLink client (a ground station, system 255) sends DO_SET_MODE to the vehicle."""
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    gcs.wait_heartbeat(timeout=5)
    gcs.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE, 0, base, main, sub, 0, 0, 0, 0)
    gcs.close()


def test_short_gust_flight_through_mavsdk_matches_the_sim_backend(tmp_path):
    """Arm, take off, offboard, the gust, land: the same seed flown on the sim backend gives the same
    metrics to within the start-state difference (takeoff vs placed in hover) and the wall clock."""
    cfg = load_config([], SHORT)
    with vehicle_process(seed=3) as v:
        res = fly_sync(_request(v, tmp_path, controller="baseline", seed=3), cfg)
        v.wait_for("Disarmed", 20.0)
        assert v.after("OFFBOARD", "AUTO_LOITER") and v.after("AUTO_LOITER", "AUTO_LAND")
    sim = fly_sync(FlightRequest(controller="baseline", seed=3, log_dir=tmp_path), cfg)
    assert res.loop["ticks"] == sim.loop["ticks"] == 200
    kinds = [e["kind"] for e in res.vehicle_events]
    assert kinds.index("offboard") < kinds.index("landed") and "emergency-stop" not in kinds
    # the 5 m/s gust pushes both the same way by the same amount
    assert res.metrics.max_error_m > 0.3
    # measured: within 0.3 % (seeds 3 and 5); the tolerance leaves room for a loaded machine
    assert res.metrics.max_error_m == pytest.approx(sim.metrics.max_error_m, rel=0.05)
    assert res.metrics.range_m == pytest.approx(sim.metrics.range_m, rel=0.1)
    # the MAST side channel carried the sensor, every tick valid once the link was synchronized
    assert res.sensing is not None and res.sensing["samples"] > 4500
    assert res.sensing["invalid_ticks"] <= 5
    assert res.loop["overruns"] <= 10


def test_offboard_is_refused_without_a_setpoint_stream_and_the_app_reports_it(tmp_path):
    with vehicle_process(extra=["--ignore-setpoints"]) as v:
        with pytest.raises(FlightError, match="offboard start refused by the autopilot: COMMAND_DENIED"):
            fly_sync(_request(v, tmp_path, daq="none"), load_config([], SHORT))
        v.wait_for("Disarmed", 20.0)  # and the app landed it from its takeoff hover
        assert not any("-> OFFBOARD" in line for line in v.lines)


def test_a_stalled_control_loop_stops_offboard_and_lands(tmp_path):
    with vehicle_process() as v:
        req = _request(v, tmp_path, daq="none", fault=LoopFault(at_s=1.0, for_s=1.0))
        with pytest.raises(FlightError, match="control loop stalled") as err:
            fly_sync(req, load_config([], SHORT))
        v.wait_for("Disarmed", 20.0)
        assert v.after("AUTO_LOITER -> OFFBOARD", "OFFBOARD -> AUTO_LOITER")  # Hold at once ...
        assert v.after("OFFBOARD -> AUTO_LOITER", "AUTO_LAND")  # ... then land
    side = json.loads(err.value.log_path.with_suffix(".json").read_text())
    events = [e["kind"] for e in side["result"]["vehicle_events"]]
    assert "emergency-stop" in events


def test_the_vehicle_holds_when_the_app_dies_mid_flight(tmp_path):
    with vehicle_process(overrides=LONG, extra=["--of-loss-timeout-s", "0.5"]) as v:
        app = subprocess.Popen(
            _app_command(v, tmp_path, LONG),
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            v.wait_for("-> OFFBOARD", 60.0)
            time.sleep(1.0)
            app.send_signal(signal.SIGKILL)  # no goodbye: the setpoints just stop
            app.wait(10)
            t_kill = time.monotonic()
            line = v.wait_for("OFFBOARD -> AUTO_LOITER", 5.0)
            assert time.monotonic() - t_kill < 3.0
            assert "loss" in line.lower() or any("offboard loss" in x.lower() for x in v.lines)
        finally:
            if app.poll() is None:
                app.kill()


def test_two_app_instances_fly_side_by_side_on_their_own_ports(tmp_path):
    cfg = load_config([], SHORT)

    async def both(a: VehicleProcess, b: VehicleProcess):
        return await asyncio.gather(
            fly(_request(a, tmp_path / "a", daq="none", seed=1), cfg),
            fly(_request(b, tmp_path / "b", daq="none", seed=2), cfg),
        )

    with vehicle_process(seed=1) as a, vehicle_process(seed=2) as b:
        ra, rb = asyncio.run(both(a, b))
    assert ra.loop["ticks"] == rb.loop["ticks"] == 200
    assert ra.log_path.parent != rb.log_path.parent
    assert ra.metrics.max_error_m > 0.3 and rb.metrics.max_error_m > 0.3
    assert ra.metrics.max_error_m != rb.metrics.max_error_m  # two seeds, two gusts


@pytest.mark.slow
def test_full_hover_gust_protocol_with_the_wind_aware_controller_over_mavsdk(tmp_path):
    """``flowdrone fly --backend mavsdk --controller wind-aware --mission hover-gust``: the 30 s protocol
    in real time, MAST over the side channel, the same table and log as the sim backend."""
    cfg = load_config()
    with vehicle_process(seed=0, overrides=[]) as v:
        res = fly_sync(_request(v, tmp_path, controller="wind-aware", seed=0), cfg)
    sim = fly_sync(FlightRequest(controller="wind-aware", seed=0, log_dir=tmp_path), cfg)
    assert res.loop["ticks"] == 1200 and res.sim_time_s == pytest.approx(30.0)
    assert res.loop["fallback_ticks"] <= 5  # the MAST estimate valid from the first ticks on
    assert res.metrics.max_error_m == pytest.approx(sim.metrics.max_error_m, rel=0.25, abs=0.05)
    assert res.metrics.max_error_m < 0.45  # wind-aware: well under the baseline's ~0.75 m
    log = np.genfromtxt(res.log_path, delimiter=",", names=True)
    # the estimate in the log every tick but the few the side channel may miss on a busy machine
    assert np.isfinite(log["wind_est_enu_x_m_s"]).sum() >= 1195, res.sensing["invalid_reasons"]


def test_mavsdk_reports_no_autopilot_by_name(tmp_path):
    cfg = load_config([], ["link.connect_timeout_s=1"])
    port = _free_udp_port()
    req = FlightRequest(backend="mavsdk", url=f"udpin://127.0.0.1:{port}", daq="none", log_dir=tmp_path)
    t0 = time.monotonic()
    with pytest.raises(FlightError, match=f"no autopilot heard at udpin://127.0.0.1:{port} within 1 s"):
        fly_sync(req, cfg)
    assert time.monotonic() - t0 < 5.0


def test_a_lost_link_is_detected_from_telemetry_age_and_ends_the_flight(tmp_path):
    with vehicle_process(overrides=LONG) as v:
        t0 = time.monotonic()
        with pytest.raises(FlightError, match="link lost: no telemetry") as err:
            # the vehicle (or the radio) is gone
            _fly_and_meanwhile(v, tmp_path, 0.5, lambda: v.proc.send_signal(signal.SIGKILL))
        assert time.monotonic() - t0 < 40.0
    side = json.loads(err.value.log_path.with_suffix(".json").read_text())
    kinds = [e["kind"] for e in side["result"]["vehicle_events"]]
    assert "link-lost" in kinds and "emergency-stop" in kinds  # logged, and Hold + land tried


def test_ctrl_c_stops_offboard_and_lands(tmp_path):
    with vehicle_process(overrides=LONG) as v:
        app = subprocess.Popen(
            _app_command(v, tmp_path, LONG),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            v.wait_for("-> OFFBOARD", 60.0)
            time.sleep(1.0)
            app.send_signal(signal.SIGINT)
            out, _ = app.communicate(timeout=40)
            assert app.returncode == 130, out
            assert "interrupted" in out
            v.wait_for("Disarmed", 20.0)
            assert v.after("OFFBOARD -> AUTO_LOITER", "AUTO_LAND")
        finally:
            if app.poll() is None:
                app.kill()


def test_a_ground_station_taking_the_vehicle_out_of_offboard_is_left_in_charge(tmp_path):
    """A second MAVLink client (a ground station) switches the vehicle to Hold mid-flight: the app sees
    it left offboard, stops commanding, says so, and sends no Land: the vehicle holds where it is."""
    gcs_port = _free_udp_port()
    hold = (129, 4, 3)  # PX4 Hold: DO_SET_MODE(custom, AUTO, LOITER)
    with vehicle_process(overrides=LONG, extra=["--url", f"udpout://127.0.0.1:{gcs_port}"]) as v:
        with pytest.raises(FlightError, match="left offboard \\(now HOLD\\)") as err:
            _fly_and_meanwhile(v, tmp_path, 1.0, lambda: _ground_station_sets_mode(gcs_port, *hold))
        v.wait_for("OFFBOARD -> AUTO_LOITER", 2.0)
        time.sleep(1.5)
        assert not any("AUTO_LAND" in line or "Landing detected" in line for line in v.lines)
    side = json.loads(err.value.log_path.with_suffix(".json").read_text())
    kinds = [e["kind"] for e in side["result"]["vehicle_events"]]
    assert "handed-over" in kinds and "action" not in kinds[kinds.index("left-offboard") :]


def test_a_return_from_the_ground_station_is_flown_home_not_overruled(tmp_path):
    """The ground station commands Return mid-flight: the vehicle lands at home in AUTO_RTL by itself;
    the app ends the flight and sends no Hold or Land over the Return."""
    gcs_port = _free_udp_port()
    rtl = (129, 4, 5)  # PX4 Return: DO_SET_MODE(custom, AUTO, RTL)
    with vehicle_process(overrides=LONG, extra=["--url", f"udpout://127.0.0.1:{gcs_port}"]) as v:
        with pytest.raises(FlightError, match="left offboard \\(now RETURN_TO_LAUNCH\\)"):
            _fly_and_meanwhile(v, tmp_path, 1.0, lambda: _ground_station_sets_mode(gcs_port, *rtl))
        v.wait_for("Disarmed by landing", 20.0)
        assert v.after("OFFBOARD -> AUTO_RTL", "Landing detected")
        assert not any("AUTO_LAND" in line or "AUTO_LOITER" in line for line in v.after_lines("AUTO_RTL"))


def test_a_pilot_taking_over_is_left_in_charge(tmp_path):
    """Position mode mid-flight (a pilot on the RC): the app stops commanding and sends no Hold or Land."""
    gcs_port = _free_udp_port()
    position = (1, 3, 0)  # DO_SET_MODE(custom, POSCTL)
    with vehicle_process(overrides=LONG, extra=["--url", f"udpout://127.0.0.1:{gcs_port}"]) as v:
        with pytest.raises(FlightError, match="left offboard \\(now POSCTL\\)") as err:
            _fly_and_meanwhile(v, tmp_path, 1.0, lambda: _ground_station_sets_mode(gcs_port, *position))
        v.wait_for("OFFBOARD -> POSCTL", 2.0)
        time.sleep(1.0)
        assert not any("AUTO_LAND" in line for line in v.lines)  # nobody but the pilot flies it now
    side = json.loads(err.value.log_path.with_suffix(".json").read_text())
    assert "pilot" in [e["kind"] for e in side["result"]["vehicle_events"]]


def test_a_flight_the_envelope_ends_is_held_then_landed(tmp_path):
    """A policy that flies away (the wind-unaware policy with its roll output biased to saturation) is
    handed back to the baseline, which here gets only FDE_RECOVER_T = 0.5 s to be back inside: too
    little, so the app puts the vehicle in Hold, then Land, waits for the ground, and reports the flight
    as not a success."""
    from conftest import write_hostile_policy

    hostile = write_hostile_policy(tmp_path / "hostile", "wind-unaware")
    mission = ["mission.calm_time_s=12", "mission.gust_time_s=0", FAST_ARM]
    app_cfg = load_config([], [*mission, "envelope.FDE_RECOVER_T=0.5"])
    with vehicle_process(overrides=mission) as v:
        req = _request(v, tmp_path, daq="none", controller="wind-unaware", policy=hostile)
        res = fly_sync(req, app_cfg)
        v.wait_for("Disarmed", 30.0)
        assert v.after("-> OFFBOARD", "OFFBOARD -> AUTO_LOITER")  # Hold ...
        assert v.after("OFFBOARD -> AUTO_LOITER", "AUTO_LAND")  # ... then land
    assert not res.success and res.envelope["terminated"].startswith("FDE_RECOVER_T")
    assert res.envelope["first_reason"].startswith("FDE_POS_ERR")
    kinds = [e["kind"] for e in res.vehicle_events]
    assert kinds.count("emergency-stop") == 1 and "landed" in kinds  # the app saw it down
    assert res.sim_time_s < 12.0
