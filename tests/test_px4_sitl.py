"""Against real PX4 firmware: PX4 v1.15 SITL with its built-in SIH quad-X (``--px4-physics sih``,
headless), wherever a build is found. The flights on FlowDrone's own simulator, through the PX4
simulator bridge, are in ``test_px4_bridge.py``.

The build is looked for as ``flowdrone fly --backend px4-sitl`` looks for it (``FLOWDRONE_PX4_BUILD``,
else ``~/PX4-Autopilot/build/px4_sitl_default``); without one every test here is skipped with the
reason. PX4 runs at ``PX4_SIM_SPEED_FACTOR`` 4 and the app follows its time, so a flight (boot, EKF2's
~35 s to health, takeoff, the 30 s mission, landing) takes ~25 s of wall time. A ground station on UDP
14550 (pymavlink) watches every flight: PX4's own heartbeats say which mode it was in, whatever the app
believes.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from px4_sitl_support import (
    ROOT,
    SPEED,
    GroundStation,
    UdpRelay,
    fly_command,
    px4_build_or_reason,
    px4_console,
    rerun_once_if_sih_stalled,
    run_app,
)
from sim.px4_sitl.process import ONBOARD_REMOTE_PORT, Px4Sitl, instance_free

BUILD, WHY = px4_build_or_reason()
pytestmark = pytest.mark.skipif(BUILD is None, reason=WHY)

FLIGHT_TIMEOUT_S = 240.0


def _px4_args(*extra: str) -> list[str]:
    return ["--backend", "px4-sitl", "--px4-physics", "sih", "--px4-speed-factor", f"{SPEED:g}", *extra]


def _result(proc: subprocess.CompletedProcess[str]) -> dict:
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert lines, f"no JSON result (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
    return json.loads(lines[-1])


def _wait_offboard(gcs: GroundStation, proc: subprocess.Popen[str]) -> None:
    """Offboard reached, waited for; if it is not, the app is stopped and its story told."""
    try:
        gcs.wait_mode("OFFBOARD", 120.0, armed=True)
    except AssertionError as exc:
        proc.send_signal(signal.SIGINT)  # the app ends its flight, stops PX4 and keeps its logs
        try:
            _, err = proc.communicate(timeout=60.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        raise AssertionError(f"{exc}\napp stderr:\n{(err or '')[-3000:]}") from None


@pytest.fixture
def gcs():
    station = GroundStation(sysid=1)  # the tests run one PX4 at a time: instance 0 is MAV_SYS_ID 1
    try:
        yield station
    finally:
        station.close()


def test_px4_sitl_starts_in_a_fresh_folder_and_leaves_nothing_behind(tmp_path):
    async def run() -> tuple[Px4Sitl, Path]:
        px4 = Px4Sitl(BUILD, speed_factor=SPEED, keep_dir=tmp_path / "kept")
        async with px4:
            workdir = px4.workdir
            assert workdir is not None and workdir.is_dir() and px4.running
            assert not instance_free(px4.instance)  # its ports are bound
            assert px4.mavsdk_url == f"udpin://127.0.0.1:{14540 + px4.instance}"
            await asyncio.sleep(1.0)
        return px4, workdir

    px4, workdir = asyncio.run(run())
    assert not px4.running and px4.returncode is not None
    assert not workdir.exists()  # the working folder went ...
    kept = {p.name for p in (tmp_path / "kept").iterdir()}
    assert "px4_console.log" in kept and any(name.endswith(".ulg") for name in kept)  # ... its logs stayed
    assert "Startup script returned successfully" in (tmp_path / "kept" / "px4_console.log").read_text()
    assert instance_free(px4.instance)


@rerun_once_if_sih_stalled
def test_the_hover_mission_flies_through_px4_with_a_ground_station_beside_the_app(tmp_path, gcs):
    """``flowdrone fly --backend px4-sitl``: PX4 boots, EKF2 converges, the app arms, takes off, flies 30 s
    of offboard attitude rates, lands and disarms; exit 0, 1200 rows. Meanwhile a ground station on 14550
    gets PX4's heartbeats and reads a parameter, as QGroundControl would."""
    proc = subprocess.Popen(
        fly_command(tmp_path, *_px4_args("--controller", "baseline")),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_offboard(gcs, proc)
        of_loss_t = gcs.read_param("COM_OF_LOSS_T")
        out, err = proc.communicate(timeout=FLIGHT_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    res = _result(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
    assert (
        res["success"]
        and res["backend"] == "px4-sitl"
        and res["storage"]["flight_log"]["rows_written"] == 1200
    )
    assert of_loss_t == pytest.approx(0.5 * SPEED)  # PX4's rcS scales its failsafe times with the speed
    modes = gcs.mode_names()
    order = ["AUTO_TAKEOFF", "AUTO_LOITER", "OFFBOARD", "AUTO_LOITER", "AUTO_LAND"]
    idx = [modes.index(m, modes.index(order[0])) for m in order[:3]]
    assert idx == sorted(idx), modes
    assert "Disarmed by landing" in px4_console(tmp_path), modes
    kinds = [e["kind"] for e in res["vehicle_events"]]
    assert "anchor" in kinds and kinds[-1] == "px4-logs"
    progress = err.splitlines()
    assert any("starting PX4 SITL" in line for line in progress)
    assert any("autopilot ready:" in line and "waiting" in line for line in progress)  # it said why it waits


@rerun_once_if_sih_stalled
def test_the_app_killed_mid_offboard_leaves_px4_to_its_offboard_loss_failsafe(tmp_path, gcs):
    """SIGKILL mid-flight: the setpoints stop, no goodbye. PX4 leaves OFFBOARD after COM_OF_LOSS_T for
    COM_OBL_RC_ACT's mode (PX4 v1.15's default, 0: Position), and with no pilot on the sticks brings the
    vehicle down and disarms by itself."""

    async def run() -> tuple[float, float]:
        async with Px4Sitl(BUILD, speed_factor=SPEED, instance=0, keep_dir=tmp_path / "px4") as px4:
            app = subprocess.Popen(
                fly_command(
                    tmp_path,
                    "--backend",
                    "mavsdk",
                    "--url",
                    px4.mavsdk_url,
                    "--daq",
                    "none",
                    "--set",
                    "link.follow_autopilot_time=true",
                ),
                cwd=ROOT,
                stdout=subprocess.DEVNULL,
                stderr=(tmp_path / "app.err").open("w"),
            )
            try:
                try:
                    await asyncio.to_thread(gcs.wait_mode, "OFFBOARD", 120.0, True)
                except AssertionError as exc:
                    raise AssertionError(f"{exc}\n{(tmp_path / 'app.err').read_text()[-3000:]}") from None
                await asyncio.sleep(1.0)
                app.send_signal(signal.SIGKILL)
                app.wait(10)
                t_kill = time.monotonic()
                after = len(gcs.modes)
                left = await asyncio.to_thread(gcs.wait_change, 10.0, after)
                await asyncio.to_thread(gcs.wait_disarmed, 60.0)  # PX4 brought it down by itself
                return t_kill, left
            finally:
                if app.poll() is None:
                    app.kill()

    t_kill, left = asyncio.run(run())
    t_left = left.t_mono
    assert left.mode != "OFFBOARD" and left.armed, gcs.mode_names()
    # COM_OF_LOSS_T is 0.5 s of wall time at any speed factor (rcS sets 0.5 x the factor): well within 3 s
    assert 0.2 < t_left - t_kill < 3.0, gcs.mode_names()


@rerun_once_if_sih_stalled
def test_a_ground_station_holding_the_vehicle_is_left_in_charge(tmp_path, gcs):
    """Hold from the ground station mid-offboard: the app sees PX4 leave offboard, stops commanding,
    exits 1 naming the mode, and sends no Land: PX4 stays in Hold."""
    proc = subprocess.Popen(
        fly_command(tmp_path, *_px4_args("--controller", "baseline")),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_offboard(gcs, proc)
        time.sleep(0.5)
        after = len(gcs.modes)
        gcs.set_mode(4, 3)  # AUTO.LOITER: Hold
        gcs.wait_mode("AUTO_LOITER", 5.0, armed=True, after=after)
        out, err = proc.communicate(timeout=FLIGHT_TIMEOUT_S)
        modes_after = gcs.mode_names()[after:]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1
    res = _result(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
    assert "left offboard (now HOLD)" in res["outcome"]
    assert not any(m.startswith("AUTO_LAND") for m in modes_after), modes_after  # nobody landed it


@rerun_once_if_sih_stalled
def test_a_flight_the_envelope_ends_is_held_then_landed_by_px4(tmp_path, gcs):
    """A policy that flies away (the wind-unaware's roll output biased to saturation) is handed back to
    the baseline, which gets 0.5 s to be back inside: too little, so the app stops offboard (PX4 Hold),
    commands Land, waits for the ground, and exits 1."""
    from conftest import write_hostile_policy

    # the roll output held at its limit (one output: under the policy monitor's rules, the envelope's)
    hostile = write_hostile_policy(tmp_path / "hostile", "wind-unaware", roll=0.9999)
    proc = run_app(
        fly_command(
            tmp_path,
            *_px4_args("--controller", "wind-unaware", "--policy", str(hostile)),
            "--set",
            "envelope.FDE_RECOVER_T=0.5",
        ),
        FLIGHT_TIMEOUT_S,
    )
    assert proc.returncode == 1, proc.stderr[-3000:]
    res = _result(proc)
    assert res["envelope"]["terminated"].startswith("FDE_RECOVER_T"), res["envelope"]
    modes = gcs.mode_names()
    i = modes.index("OFFBOARD")
    # Hold (offboard stopped), then Land: the Hold lasts less than one heartbeat, PX4's may not show it
    after = [m for m in modes[i + 1 :] if m != "AUTO_LOITER"]
    assert after[0] == "AUTO_LAND", modes
    # the app ends when PX4 reports itself disarmed, and stops PX4 then: the ground station's link may
    # not have carried a disarmed heartbeat yet, PX4's console has the word
    assert "Disarmed by landing" in px4_console(tmp_path), modes
    kinds = [e["kind"] for e in res["vehicle_events"]]
    assert kinds.count("emergency-stop") == 1 and "landed" in kinds


@rerun_once_if_sih_stalled
def test_a_lost_link_ends_the_flight_and_px4s_failsafe_brings_the_vehicle_down(tmp_path, gcs):
    """The link between the app and PX4 is cut mid-offboard (both still running): the app sees its
    telemetry age past link.link_lost_s and ends the flight (exit 1, "link lost"); its Hold and Land
    cannot arrive, so PX4's own offboard-loss failsafe leaves offboard and the vehicle comes down."""
    import socket as _socket

    with _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        app_port = probe.getsockname()[1]

    async def run() -> tuple[subprocess.CompletedProcess[str], float]:
        async with Px4Sitl(BUILD, speed_factor=SPEED, instance=0, keep_dir=tmp_path / "px4") as px4:
            relay = UdpRelay(ONBOARD_REMOTE_PORT + px4.instance, app_port)
            try:
                cmd = fly_command(
                    tmp_path,
                    "--backend",
                    "mavsdk",
                    "--url",
                    f"udpin://127.0.0.1:{app_port}",
                    "--daq",
                    "none",
                    "--set",
                    "link.follow_autopilot_time=true",
                )
                app = await asyncio.create_subprocess_exec(
                    *cmd, cwd=ROOT, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
                )
                await asyncio.to_thread(gcs.wait_mode, "OFFBOARD", 120.0, True)
                await asyncio.sleep(1.0)
                after = len(gcs.modes)
                relay.cut()
                t_cut = time.monotonic()
                out, err = await asyncio.wait_for(app.communicate(), 120.0)
                left = await asyncio.to_thread(gcs.wait_change, 10.0, after)
                await asyncio.to_thread(gcs.wait_disarmed, 60.0)
                done = subprocess.CompletedProcess(cmd, app.returncode or 0, out.decode(), err.decode())
                return done, left.t_mono - t_cut
            finally:
                relay.close()

    proc, left_after_s = asyncio.run(run())
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "link lost" in _result(proc)["outcome"]
    assert left_after_s < 3.0, gcs.mode_names()
