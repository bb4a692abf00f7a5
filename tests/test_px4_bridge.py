"""Through real PX4 on FlowDrone's simulator: PX4 v1.15 SITL flown by the PX4 simulator bridge
(``--backend px4-sitl``, the default physics), wherever a build is found.

The bridge steps FlowDrone's pybullet X500 (drag, the mission's gust, the MAST) in lockstep with PX4 over
``simulator_mavlink``; PX4's EKF2 estimates from the bridge's sensors, its rate controller and control
allocator drive the motors. Without a build every test is skipped with the reason. At 4x real time a
flight (boot, ~17 s of readiness, takeoff, the 30 s mission, landing) takes ~20 s of wall time.
"""

from __future__ import annotations

import contextlib
import json
import os
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from px4_sitl_support import ROOT, SPEED, GroundStation, fly_command, px4_build_or_reason, run_app
from sim.px4_sitl.bridge import PHYSICS_RATE_HZ, RECORD_EVERY
from sim.px4_sitl.sensors import MAG_STRENGTH_GAUSS, isa_pressure_pa

BUILD, WHY = px4_build_or_reason()
pytestmark = pytest.mark.skipif(BUILD is None, reason=WHY)

FLIGHT_TIMEOUT_S = 240.0
# The controller flights at half the other tests' speed: at 4x the app's own stall watchdog (100 ms of
# PX4's time, 25 ms of wall time at 4x) ends about 2 flights in 100 on a loaded 2-core machine
# (docs/BENCHMARKS.md), and this file flies seven of them; at 2x the margin is twice the wall time.
FLIGHT_SPEED = min(SPEED, 2.0)
CONTROLLERS = (
    "baseline",
    "wind-feedforward",
    "disturbance-observer",
    "wind-model-observer",
    "wind-unaware",
    "wind-aware",
)


def _fly(tmp_path: Path, controller: str, *extra: str) -> tuple[dict, Path]:
    proc = run_app(
        fly_command(
            tmp_path,
            "--backend",
            "px4-sitl",
            "--px4-speed-factor",
            f"{FLIGHT_SPEED:g}",
            "--controller",
            controller,
            *extra,
        ),
        FLIGHT_TIMEOUT_S,
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0 and lines, f"exit {proc.returncode}:\n{proc.stderr[-3000:]}"
    result = json.loads(lines[-1])
    return result, Path(result["log_path"]).with_suffix(".px4")


@pytest.fixture(scope="module")
def baseline_flight(tmp_path_factory):
    return _fly(tmp_path_factory.mktemp("baseline"), "baseline")


def test_the_bridge_runs_in_lockstep_no_step_lost_or_doubled(baseline_flight):
    result, kept = baseline_flight
    with np.load(kept / "truth.npz") as z:
        rows, columns, key_s = z["rows"], [str(c) for c in z["columns"]], float(z["wind_key_s"])
    t = rows[:, columns.index("t_s")]
    step = RECORD_EVERY / PHYSICS_RATE_HZ
    np.testing.assert_allclose(np.diff(t), step, atol=1e-9)  # every step, once, on PX4's clock
    console = (kept / "bridge_console.log").read_text()
    steps, answers = (
        int(v) for v in re.search(r"after (\d+) steps, (\d+) actuator messages", console).groups()
    )
    first = float(re.search(r"lockstep from t ([\d.]+) s", console).group(1))
    assert steps - round(first * PHYSICS_RATE_HZ) - 2 <= answers <= steps  # one answer per step from then
    # the wind started at the mission's start: the offboard start, as PX4's clock saw it
    assert math.isfinite(key_s) and "wind keyed" in console
    wind = rows[:, columns.index("wind_x_enu_m_s")]
    assert np.all(wind[t < key_s] == 0.0) and wind.max() > 3.0  # calm before, the gust after
    assert result["truth"]["samples"] == 1200


def test_px4_reads_the_bridges_sensors_in_its_units_and_frames(baseline_flight):
    """What PX4 logged (its ULog) against the bridge's truth: IMU at 250 Hz, GPS at 10 Hz, the
    magnetometer's field strength that PX4's model expects, the barometer's ISA pressure at home, and
    EKF2's heading and position following the truth."""
    pyulog = pytest.importorskip("pyulog")
    result, kept = baseline_flight
    ulog = pyulog.ULog(str(next(kept.glob("*.ulg"))))
    data = {d.name: d.data for d in ulog.data_list if d.multi_id == 0}

    def rate(topic: str) -> float:
        ts = data[topic]["timestamp"] * 1e-6
        return (len(ts) - 1) / (ts[-1] - ts[0])

    # (PX4's logger keeps its raw sensor topics at 1 Hz: the rates are read where it keeps every sample)
    assert rate("ekf2_timestamps") == pytest.approx(250.0, rel=0.05)  # EKF2 ran on every IMU sample
    assert rate("vehicle_gps_position") == pytest.approx(10.0, rel=0.05)
    mag = data["vehicle_magnetometer"]
    strength = np.sqrt(sum(mag[f"magnetometer_ga[{i}]"] ** 2 for i in range(3)))
    assert np.median(strength) == pytest.approx(MAG_STRENGTH_GAUSS, rel=0.05)
    baro = data["vehicle_air_data"]["baro_pressure_pa"]
    assert np.median(baro[:50]) == pytest.approx(isa_pressure_pa(488.0), abs=20.0)  # on the ground, Pa
    accel_z = data["sensor_combined"]["accelerometer_m_s2[2]"][:400]  # at rest: gravity up, FRD -z
    assert np.median(accel_z) == pytest.approx(-9.81, abs=0.3)
    # EKF2 against the truth: heading (the truth faces East, ENU yaw 0 = NED yaw 90 deg)
    att = data["vehicle_attitude"]
    q0, q1, q2, q3 = (att[f"q[{i}]"] for i in range(4))
    yaw_deg = np.degrees(np.arctan2(2 * (q0 * q3 + q1 * q2), 1 - 2 * (q2 * q2 + q3 * q3)))
    assert np.median(yaw_deg) == pytest.approx(90.0, abs=5.0)
    rms = result["truth"]["estimate_error_rms_enu_m"]
    assert rms[0] < 0.1 and rms[1] < 0.1 and rms[2] < 0.3, rms  # EKF2's position, anchored at arming


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_controller_flies_the_gust_through_px4_inside_its_envelope(
    tmp_path, controller, baseline_flight
):
    result, kept = baseline_flight if controller == "baseline" else _fly(tmp_path, controller)
    assert result["success"] and result["outcome"] == "ok", result["outcome"]
    assert result["storage"]["flight_log"]["rows_written"] == 1200
    link = result["sensing"]["link"]
    assert link["received"] > 5000 and link["lost"] == 0  # the MAST side channel, from the same air
    truth = result["truth"]
    assert truth["source"].startswith("PX4 SITL simulator bridge")
    assert truth["metrics"]["max_error_m"] < 1.0  # the gust's 5 m/s through PX4, on the truth
    events = [e["kind"] for e in result["vehicle_events"]]
    assert "anchor" in events and "px4-bridge" in events and events[-1] == "px4-logs"
    assert (kept / "truth.npz").is_file() and any(kept.glob("*.ulg"))


def test_a_heavier_vehicle_is_handed_over_from_px4s_hold_without_falling(tmp_path):
    """Mass x1.2: PX4's Hold flew it on its hover-thrust estimate, the app's first setpoints carry the
    nominal hover thrust. With the controller taking over only once the telemetry showed OFFBOARD (~0.5 s
    of PX4 time after the switch) this flight fell below FDE_MIN_ALT within 0.3 s; it takes over at the
    acknowledgement now."""
    result, _ = _fly(tmp_path, "wind-aware", "--seed", "0", "--set", "sim.mass_scale=1.2")
    assert result["success"], result["outcome"]
    assert result["truth"]["metrics"]["max_error_m"] < 0.1


def test_px4s_own_hold_flies_the_gust_as_the_reference_without_offboard(tmp_path):
    """``--controller px4-hold``: at the hover point the mission starts with PX4's own position
    controller holding it (Hold): no offboard, nothing commanded, the gust keyed all the same."""
    result, _ = _fly(tmp_path, "px4-hold")
    assert result["success"] and result["controller"] == "px4-hold"
    kinds = [e["kind"] for e in result["vehicle_events"]]
    assert "hold" in kinds and "offboard" not in kinds, kinds
    assert any(e["kind"] == "px4-bridge" and "wind keyed" in e["text"] for e in result["vehicle_events"])
    assert 0.05 < result["truth"]["metrics"]["max_error_m"] < 2.0  # PX4's Hold pushed by the 5 m/s gust


def test_flowdrone_px4_sitl_serves_any_client_and_keys_the_gust_at_its_first_offboard(tmp_path):
    """``flowdrone px4-sitl`` (PX4 and the bridge) for a client it does not know: ``flowdrone fly --backend
    mavsdk`` with the options it prints; the wind starts at PX4's first OFFBOARD, the MAST arrives."""
    server = subprocess.Popen(
        [sys.executable, "-m", "flowdrone_app.cli", "px4-sitl", "--px4-speed-factor", f"{SPEED:g}",
         "--duration-s", "200", "--keep-logs", str(tmp_path / "kept")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []
    try:
        assert server.stdout is not None
        for line in server.stdout:
            lines.append(line)
            if "running; Ctrl-C stops it" in line:
                break
        fly_options = re.search(r"\(fly: (.*)\)", lines[-1]).group(1).split()
        proc = run_app(
            fly_command(
                tmp_path, *fly_options, "--set", "link.follow_autopilot_time=true", "--controller", "baseline"
            ),
            FLIGHT_TIMEOUT_S,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        result = json.loads([x for x in proc.stdout.splitlines() if x.startswith("{")][-1])
        assert result["success"] and result["sensing"]["link"]["received"] > 5000
        assert result["metrics_source"] == "estimate"  # over MAVLink the app sees the autopilot's estimate
    finally:
        server.send_signal(signal.SIGINT)
        out, _ = server.communicate(timeout=60)
    text = "".join(lines) + out
    assert "wind keyed at t" in text, text[-3000:]
    assert server.returncode == 0 and "truth.npz" in text


def _leftovers() -> list[str]:
    """PX4 SITL processes started by FlowDrone (their working folders) and simulator bridges still running."""
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines() if "flowdrone-px4-i" in line or "sim.px4_sitl.bridge" in line]


def test_the_app_killed_mid_offboard_px4s_failsafe_lands_it_then_px4_and_the_bridge_stop(tmp_path):
    """SIGKILL mid-flight: the vehicle flies on (its physics are the bridge's), PX4's offboard-loss
    failsafe takes over and brings it down; once it has landed and disarmed, the bridge stops PX4 and
    ends: nothing is left running."""
    assert not _leftovers(), "another PX4 SITL runs: this test needs instance 0 and UDP 14550"
    gcs = GroundStation(sysid=1)
    app = subprocess.Popen(
        fly_command(tmp_path, "--backend", "px4-sitl", "--px4-speed-factor", f"{SPEED:g}"),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=(tmp_path / "app.err").open("w"),
    )
    try:
        try:
            gcs.wait_mode("OFFBOARD", 120.0, armed=True)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{(tmp_path / 'app.err').read_text()[-3000:]}") from None
        time.sleep(1.0)
        app.send_signal(signal.SIGKILL)
        app.wait(10)
        after = len(gcs.modes)
        left = gcs.wait_change(10.0, after)
        assert left.mode != "OFFBOARD", gcs.mode_names()
        gcs.wait_disarmed(90.0)  # PX4's failsafe brought it down, on FlowDrone's physics
        deadline = time.monotonic() + 30.0
        while _leftovers() and time.monotonic() < deadline:
            time.sleep(0.5)
        assert not _leftovers(), _leftovers()
    finally:
        gcs.close()
        if app.poll() is None:
            app.kill()
        for line in _leftovers():
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(line.split()[0]), signal.SIGKILL)
