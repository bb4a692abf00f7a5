"""The operator's terminal dashboard: render() is a pure function of the snapshot; it is checked as
text, and once on a real terminal (tmux) running the synthetic flight."""

from __future__ import annotations

import asyncio
import contextlib
import io
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.px4_control import Px4Output
from flowdrone_app.core.types import (
    NO_WIND_ESTIMATE,
    PositionSetpoint,
    RateThrustCommand,
    VehicleState,
    WindEstimate,
)
from flowdrone_app.core.telemetry_snapshot import TelemetrySnapshot
from flowdrone_app.runtime.snapshot_builder import SnapshotBuilder
from flowdrone_app.runtime.telemetry_hub import TelemetryHub
from flowdrone_app.ui.dashboard import compass_point, render, run_dashboard, should_show, sparkline
from flowdrone_app.ui.demo import FROZEN_REASON, SyntheticFlight, publish_synthetic

REPO = Path(__file__).resolve().parents[1]


def text_of(snapshot: TelemetrySnapshot | None, width: int = 100) -> str:
    console = Console(record=True, width=width, color_system=None, file=io.StringIO())
    console.print(render(snapshot))
    return console.export_text()


@pytest.fixture(scope="module")
def flight_snapshots() -> list[TelemetrySnapshot]:
    """A synthetic hover-gust flight: calm to 12 s, gust, MAST dropout (fallback) from 20 to 21 s."""
    f = SyntheticFlight()
    return [f.snapshot(k) for k in range(f.n_ticks)]


def _one_tick(wind: WindEstimate | None, *, volts=None, daq=None, in_charge="wind-aware", reason=""):
    b = SnapshotBuilder(
        mission="hover-gust", controller="wind-aware", backend="sim", duration_s=30.0, rate_hz=40.0
    )
    state = VehicleState(3.0, np.array([0.1, 0.0, 1.05]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    cmd = RateThrustCommand(np.zeros(3), 14.7)
    px4 = Px4Output(np.zeros(3), 14.7, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), 0.5)
    out = ControlOutput(cmd, px4, np.zeros(3), 0.0, in_charge, reason)
    return b.update(3.0, "calm", state, sp, out, cmd, wind, None, volts, None, 0.01, daq)


def test_full_snapshot_shows_what_the_operator_needs(flight_snapshots):
    s = flight_snapshots[15 * 40]  # 15 s: in the gust, the sensor valid
    assert s.phase == "gust" and s.wind_valid and not s.fallback_reason
    out = text_of(s)
    for needle in (
        "GUST",
        "t 15.0 / 30.0 s",
        "T-15.0 s",
        "controller in charge: wind-aware",
        "hover-gust",
        f"{s.wind_speed_m_s:.2f} m/s",
        f"{s.wind_raw_speed_m_s:.2f} m/s",
        "toward E",
        "valid · source sensor",
        "true      5.00 m/s",
        f"{s.pos_err_m:.3f} m",
        f"{s.pos_enu_m[0]:+.3f}",
        "Metrics so far (x)",
        f"{s.metrics_max_error_m:.3f} m",
        f"{s.metrics_mse_m2:.4f} m²",
        "jitter p99",
        "overruns",
        "link       ok",
        "DAQ        ok",
        "1000/s",
    ):
        assert needle in out, f"{needle!r} missing from\n{out}"
    for i, v in enumerate(s.hotwire_v or ()):
        assert f"v{i + 1}" in out and f"{v:.3f} V" in out
    assert "FALLBACK" not in out
    assert any(ch in out for ch in "▁▂▃▄▅▆▇█")  # the sparklines
    assert "nan" not in out.lower()


def test_no_snapshot_yet_is_a_waiting_screen():
    out = text_of(None)
    assert "waiting for telemetry" in out and "no snapshot yet" in out


def test_no_wind_estimate_at_all():
    out = text_of(_one_tick(None))
    assert "n/a: no wind estimate" in out
    assert "filtered         —" in out and "raw              —" in out
    assert "true             —  (not known)" in out


def test_no_wind_source():
    out = text_of(_one_tick(NO_WIND_ESTIMATE))
    assert "n/a: no wind source" in out


def test_invalid_wind_shows_the_reason(flight_snapshots):
    s = flight_snapshots[round(20.5 * 40)]
    assert not s.wind_valid
    out = text_of(s, width=140)
    assert "INVALID (sensor)" in out and FROZEN_REASON in out
    assert "filtered         —" in out  # an invalid estimate's values are not shown as if usable
    assert "degraded" in out  # the DAQ line


def test_fallback_banner_shows_the_reason(flight_snapshots):
    s = flight_snapshots[round(20.5 * 40)]
    assert s.fallback_reason
    out = text_of(s, width=140)
    assert "FALLBACK: wind-unaware in charge instead of wind-aware" in out
    assert f"reason: wind estimate invalid ({FROZEN_REASON})" in out
    assert "controller in charge: wind-unaware" in out and "(requested wind-aware)" in out


def test_nan_everywhere_renders_dashes(flight_snapshots):
    s = flight_snapshots[600]
    changes = {}
    for f in fields(s):
        v = getattr(s, f.name)
        if isinstance(v, float):
            changes[f.name] = math.nan
        elif isinstance(v, tuple) and v and isinstance(v[0], float):
            changes[f.name] = (math.nan,) * len(v)
    nan_snap = replace(s, **changes)
    out = text_of(nan_snap)
    assert "nan" not in out.lower()
    assert "pos             —       —       —" in out
    assert "filtered         —" in out and "loop       — / —" in out
    assert "max error          —" in out


def test_no_daq(flight_snapshots):
    s = _one_tick(
        WindEstimate(3.0, np.array([4.0, 1.0, 0.0]), np.zeros(3), True, "truth"), volts=None, daq=None
    )
    out = text_of(s)
    assert s.hotwire_v is None and not s.daq_present
    assert "n/a: no DAQ" in out and "DAQ        n/a      no DAQ" in out
    assert "4.12 m/s" in out and "valid · source truth" in out


def test_narrow_terminal_does_not_crash(flight_snapshots):
    for width in (40, 60, 200):
        assert "FlowDrone" in text_of(flight_snapshots[500], width=width)


@pytest.mark.parametrize(
    ("deg", "arrow", "name"),
    [(0, "→", "E"), (44, "↗", "NE"), (90, "↑", "N"), (180, "←", "W"), (350, "→", "E")],
)
def test_compass(deg, arrow, name):
    assert compass_point(deg) == (arrow, name)


def test_sparkline():
    assert sparkline([]) == "—"
    assert sparkline([math.nan, math.nan]) == "—"
    line = sparkline([0.0, 1.0, math.nan, 2.0])
    assert line[0] == "▁" and line[-1] == "█" and line[2] == " " and len(line) == 4
    assert set(sparkline([0.1, 0.1], min_span=2.0)) == {"▁"}  # calm air stays low


def test_should_show():
    assert not should_show(Console(file=io.StringIO()), False)  # not a terminal
    tty = Console(force_terminal=True, file=io.StringIO())
    assert should_show(tty, False)
    assert not should_show(tty, True)


@pytest.mark.asyncio
async def test_run_dashboard_draws_and_ends_with_the_hub():
    hub = TelemetryHub()
    console = Console(record=True, width=120, force_terminal=True, file=io.StringIO())
    flight = SyntheticFlight(duration_s=1.0, calm_time_s=0.5)
    dash = asyncio.create_task(run_dashboard(hub, console, refresh_hz=20.0))
    n = await publish_synthetic(hub, flight, realtime=True)  # closes the hub at the end
    await asyncio.wait_for(dash, 2.0)
    assert n == 40 and hub.subscriber_count == 0
    out = console.export_text()
    assert "CALM" in out and "GUST" in out  # drawn during the flight
    assert "T-0.0 s" in out  # and the last snapshot once more at the end


@pytest.mark.asyncio
async def test_run_dashboard_cancels_cleanly():
    hub = TelemetryHub()
    console = Console(width=100, force_terminal=True, file=io.StringIO())
    dash = asyncio.create_task(run_dashboard(hub, console))
    await asyncio.sleep(0.05)
    assert hub.subscriber_count == 1
    dash.cancel()
    with pytest.raises(asyncio.CancelledError):
        await dash
    assert hub.subscriber_count == 0
    hub.publish(SyntheticFlight().snapshot(0))  # the flight goes on


@contextlib.contextmanager
def tmux_screen(cmd: str, name: str, lines: int):
    """Run ``cmd`` in a detached tmux session of 120 x ``lines``; yields ``screen(until, timeout_s)``,
    which captures the pane until every string of ``until`` is on it (or the time is up)."""
    tmux = shutil.which("tmux")
    if tmux is None:
        pytest.skip("tmux is not installed (apt-get install -y tmux)")
    sock = f"flowdrone-{name}-{os.getpid()}"
    subprocess.run([tmux, "-L", sock, "new-session", "-d", "-x", "120", "-y", str(lines), cmd], check=True)

    def screen(until: tuple[str, ...], timeout_s: float) -> str:
        text = ""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = subprocess.run(
                [tmux, "-L", sock, "capture-pane", "-p"], capture_output=True, text=True, check=True
            ).stdout
            if all(u in text for u in until):
                break
            time.sleep(0.3)
        return text

    try:
        yield screen
    finally:
        subprocess.run([tmux, "-L", sock, "kill-server"], check=False, capture_output=True)


def test_dashboard_on_a_real_terminal_tmux(tmp_path):
    log = tmp_path / "demo.err"
    cmd = (
        f"cd {REPO} && {sys.executable} -m flowdrone_app.ui.demo --duration-s 20 --calm-time-s 1.5"
        f" 2>{log}; sleep 30"
    )
    with tmux_screen(cmd, "demo", 40) as screen_of:
        screen = screen_of(("GUST", "toward E"), 15.0)
        errors = log.read_text() if log.exists() else ""
        assert "GUST" in screen, f"screen:\n{screen}\nstderr:\n{errors}"
        assert "controller in charge: wind-aware" in screen
        assert "Wind (world, horizontal)" in screen and "toward E" in screen and "m/s" in screen
        assert "40.0 Hz" in screen or "39." in screen or "40.1 Hz" in screen  # the measured loop rate
        assert not errors.strip(), errors


def test_flowdrone_fly_shows_the_dashboard_on_a_terminal_tmux(tmp_path):
    """The real thing: `flowdrone fly --realtime` in a terminal draws the dashboard from the live loop."""
    cmd = (
        f"cd {REPO} && COLUMNS=120 LINES=60 {sys.executable} -m flowdrone_app.cli fly --realtime"
        " --controller wind-aware --set mission.calm_time_s=1.5 --set mission.gust_time_s=6"
        f" --log-dir {tmp_path}; sleep 30"
    )
    with tmux_screen(cmd, "fly", 60) as screen_of:
        screen = screen_of(("GUST", "toward E", "v5"), 25.0)
        assert "GUST" in screen, screen
        assert "controller in charge: wind-aware" in screen, screen
        assert "toward E" in screen and "MAST hot-wires" in screen and "v5" in screen, screen
        assert "DAQ" in screen and "ok" in screen, screen


def test_the_envelope_banner_says_what_happened(flight_snapshots):
    from dataclasses import replace

    s = flight_snapshots[600]
    assert not s.envelope_state and "FLIGHT ENVELOPE" not in text_of(s, width=140)
    out = text_of(replace(s, envelope_state="OUTSIDE: FDE_TILT: tilt 55 deg (limit 50 deg)"), width=140)
    assert "FLIGHT ENVELOPE: OUTSIDE: FDE_TILT: tilt 55 deg (limit 50 deg)" in out
    out = text_of(replace(s, envelope_state="ENDED: GF_MAX_HOR_DIST: 5.20 m from the hover point"), width=140)
    assert "ENDED: GF_MAX_HOR_DIST" in out and "Hold, then Land" in out


def test_the_snapshot_carries_the_envelope_state_from_the_flight(tmp_path, monkeypatch):
    """A flight the envelope sees leave: the telemetry (what the dashboard and the page show) says so."""
    from conftest import write_hostile_policy

    from flowdrone_app.app import FlightRequest, TelemetryOptions, fly_sync
    from flowdrone_app.config import load_config
    from flowdrone_app.runtime.telemetry_hub import TelemetryHub

    hostile = write_hostile_policy(tmp_path / "hostile", "wind-unaware")
    seen: list[str] = []
    real_publish = TelemetryHub.publish

    def publish(self, snap):
        seen.append(snap.envelope_state)
        return real_publish(self, snap)

    monkeypatch.setattr(TelemetryHub, "publish", publish)  # every snapshot the observers are sent
    cfg = load_config([], ["mission.calm_time_s=4", "mission.gust_time_s=0"])
    req = FlightRequest(controller="wind-unaware", policy=hostile, log_dir=tmp_path, daq="none")
    res = fly_sync(req, cfg, TelemetryOptions(serve=("127.0.0.1", 0)))
    assert not res.success
    assert seen[0] == "" and any(s.startswith("OUTSIDE: FDE_POS_ERR") for s in seen)
    assert seen[-1].startswith("left at t = ")
