"""Live telemetry: the snapshot builder, the hub, and the read-only web server (in-process with
pytest-aiohttp, on loopback with a real server, and the page in a real headless Chromium)."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import html
import json
import math
import os
import shutil
import signal
import socket
import tempfile
import time
from pathlib import Path

import aiohttp
import numpy as np
import pytest
from aiohttp import WSMsgType

from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.metrics import axis_metrics
from flowdrone_app.core.px4_control import Px4Output
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate
from flowdrone_app.core.telemetry_snapshot import (
    SCHEMA_VERSION,
    SNAPSHOT_FIELDS,
    TelemetrySnapshot,
    horizontal_speed_dir,
)
from flowdrone_app.runtime.snapshot_builder import SnapshotBuilder
from flowdrone_app.runtime.telemetry_hub import TelemetryHub
from flowdrone_app.ui.demo import SyntheticFlight, publish_synthetic
from flowdrone_app.ui.server import (
    GUARD_KEY,
    PAGE_CSP,
    SOCKETS_KEY,
    STATS_KEY,
    make_app,
    parse_host_port,
    parse_origin,
    serve,
)

FLIGHT_INFO = {"mission": "hover-gust", "controller": "wind-aware", "backend": "synthetic", "seed": 7}


def snapshots(n: int, **kw) -> list[TelemetrySnapshot]:
    f = SyntheticFlight(**kw)
    return [f.snapshot(k) for k in range(n)]


@contextlib.asynccontextmanager
async def publishing(hub: TelemetryHub, rate_hz: float = 40.0):
    """A publisher task at ``rate_hz`` (the control loop's stand-in) for the body of the block."""
    task = asyncio.create_task(
        publish_synthetic(hub, SyntheticFlight(rate_hz=rate_hz), loop_forever=True, close=False)
    )
    try:
        yield task
    finally:
        assert not task.done(), f"the publisher died: {task.exception() if task.done() else ''}"
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


# --- parse_host_port ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (None, ("127.0.0.1", 8080)),
        ("", ("127.0.0.1", 8080)),
        ("9000", ("127.0.0.1", 9000)),
        ("0", ("127.0.0.1", 0)),
        (":9001", ("127.0.0.1", 9001)),
        ("0.0.0.0:8081", ("0.0.0.0", 8081)),
        ("localhost:80", ("localhost", 80)),
        ("[::1]:8082", ("::1", 8082)),
    ],
)
def test_parse_host_port(value, expected):
    assert parse_host_port(value) == expected


@pytest.mark.parametrize("bad", ["localhost", "host:port", "1.2.3.4:", "70000", "h:-1", "::1:80", "a:b:c"])
def test_parse_host_port_names_the_bad_value(bad):
    with pytest.raises(ValueError, match="--serve") as err:
        parse_host_port(bad)
    assert bad in str(err.value) or bad.split(":")[-1] in str(err.value)


# --- the snapshot and its builder -----------------------------------------------------------------
def test_snapshot_is_plain_and_strict_json():
    s = snapshots(30)[-1]
    d = s.as_dict()
    assert tuple(d) == SNAPSHOT_FIELDS and d["schema_version"] == SCHEMA_VERSION
    text = json.dumps(d, allow_nan=False)  # no NaN, no numpy
    assert json.loads(text) == json.loads(s.to_json())
    assert all(not isinstance(v, np.generic | np.ndarray) for v in d.values())
    assert "hist_pos_err_m" not in s.as_dict(history=False)
    nan_snap = snapshots(1, with_daq=False)[0]  # the first tick: no rate yet, no DAQ
    assert math.isnan(nan_snap.loop_rate_hz) and nan_snap.as_dict()["loop_rate_hz"] is None
    assert nan_snap.as_dict()["hotwire_v"] is None


def test_builder_keeps_the_papers_metrics_incrementally():
    f = SyntheticFlight(duration_s=20.0)
    positions = []
    s = None
    for k in range(f.n_ticks):
        s = f.snapshot(k)
        positions.append(s.pos_enu_m)
    ref = axis_metrics(np.array(positions), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert s.metrics_ticks == f.n_ticks
    assert s.metrics_max_error_m == pytest.approx(ref.max_error_m, rel=1e-12)
    assert s.metrics_mse_m2 == pytest.approx(ref.mse_m2, rel=1e-9)
    assert s.metrics_range_m == pytest.approx(ref.range_m, rel=1e-12)
    assert s.pos_err_axis_m == pytest.approx(positions[-1][0])
    assert len(s.hist_pos_err_m) == 40 and s.hist_pos_err_m[-1] == s.pos_err_m


def test_builder_fields_from_real_types():
    b = SnapshotBuilder(
        mission="m",
        controller="wind-aware",
        backend="sim",
        duration_s=30.0,
        rate_hz=40.0,
        jitter_every_n=1,
        clock=iter([0.0, 0.025, 0.051, 0.075]).__next__,
    )
    state = VehicleState(
        1.0, np.array([1.0, 2.0, 3.0]), np.array([0.5, 0, 0]), np.array([1.0, 0, 0, 0]), np.zeros(3)
    )
    sp = PositionSetpoint(np.array([1.0, 2.0, 1.0]))
    cmd = RateThrustCommand(np.array([0.1, 0.2, 0.3]), 12.0)
    px4 = Px4Output(np.zeros(3), 12.0, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), 0.5)
    out = ControlOutput(cmd, px4, np.zeros(3), 0.0, "baseline", "policy error: boom")
    wind = WindEstimate(
        1.0, np.array([0.0, 3.0, 0.0]), np.zeros(3), True, "sensor", "", np.array([-3.0, 0.0, 0.0])
    )
    truth = WindEstimate(1.0, np.array([0.0, 2.9, 0.0]), np.zeros(3), True, "truth")

    class Loop:
        def __init__(self) -> None:
            self.overruns = 2
            self.compute_us = [800.0, 950.0]

    class Daq:
        samples, invalid_ticks, daq_errors = 0, 0, 0

    daq = Daq()
    for k in range(4):
        daq.samples += 25
        s = b.update(
            1.0 + k * 0.025, "gust", state, sp, out, cmd, wind, truth, np.ones((25, 5)) * k, Loop(), 0.5, daq
        )
    assert s.seq == 3 and s.phase == "gust" and s.remaining_s == pytest.approx(28.925)
    assert s.pos_err_enu_m == (0.0, 0.0, 2.0) and s.pos_err_m == 2.0
    assert s.controller_in_charge == "baseline" and s.fallback_reason == "policy error: boom"
    assert s.wind_speed_m_s == pytest.approx(3.0) and s.wind_dir_deg == pytest.approx(90.0)  # toward North
    assert s.wind_raw_dir_deg == pytest.approx(180.0) and s.wind_true_speed_m_s == pytest.approx(2.9)
    assert s.hotwire_v == (3.0,) * 5  # the block's last row
    assert s.loop_overruns == 2 and s.loop_compute_us == 950.0
    assert s.loop_rate_hz == pytest.approx(3 / 0.075)
    assert s.loop_jitter_p99_ms == pytest.approx(1.0, abs=1e-6)  # the 26 ms interval
    assert s.link_state == "stale" and s.link_age_s == 0.5
    assert s.daq_samples_per_s == pytest.approx(1000.0) and s.daq_state == "ok"
    assert s.cmd_rate_flu_rad_s == (0.1, 0.2, 0.3) and s.cmd_thrust_n == 12.0


@pytest.mark.parametrize(
    ("age", "state"),
    [(None, "n/a"), (math.nan, "n/a"), (0.01, "ok"), (0.5, "stale"), (3.0, "lost"), (math.inf, "lost")],
)
def test_link_state(age, state):
    b = SnapshotBuilder(mission="m", controller="c", backend="b", duration_s=1.0, rate_hz=40.0)
    assert b._link(age)[1] == state


def test_horizontal_speed_dir():
    assert horizontal_speed_dir((1.0, 1.0, 9.0)) == (pytest.approx(math.sqrt(2)), pytest.approx(45.0))
    assert horizontal_speed_dir((0.0, -2.0, 0.0))[1] == pytest.approx(270.0)
    assert math.isnan(horizontal_speed_dir((0.01, 0.0, 0.0))[1])  # calm: no direction
    assert all(math.isnan(v) for v in horizontal_speed_dir((math.nan, 0.0, 0.0)))


def test_builder_cost_per_tick_is_small():
    """update() + publish() well under 1 % of the 25 ms tick (the lead measures the whole budget)."""
    f = SyntheticFlight(duration_s=10.0)
    hub = TelemetryHub()
    sub = hub.subscribe()
    cost = []
    for k in range(f.n_ticks):
        t_s = k / f.rate_hz
        state = f._state(t_s)
        est, truth, volts = f._wind(t_s, state)
        out = f._output(est)
        t0 = time.perf_counter()
        hub.publish(
            f.builder.update(
                t_s, "gust", state, f.setpoint, out, out.command, est, truth, volts, f.loop, 0.0, f.daq
            )
        )
        cost.append(time.perf_counter() - t0)
        sub._buf.clear()
    assert np.percentile(cost, 50) < 250e-6, f"p50 {np.percentile(cost, 50) * 1e6:.0f} us"


# --- the hub ----------------------------------------------------------------------------------------
@pytest.mark.asyncio
async def test_hub_drops_the_oldest_for_a_slow_subscriber():
    hub = TelemetryHub(queue_size=4)
    snaps = snapshots(10)
    async with hub.subscribe() as slow, hub.subscribe(maxsize=1, conflate=True) as latest:
        for s in snaps:
            hub.publish(s)  # nobody reads: publish never blocks
        assert hub.latest is snaps[-1] and hub.published == 10
        assert slow.dropped == 6 and [(await slow.get()).seq for _ in range(4)] == [6, 7, 8, 9]
        assert latest.dropped == 0 and latest.skipped == 9 and (await latest.get()).seq == 9
        assert hub.dropped == 6
    assert hub.subscriber_count == 0 and hub.dropped == 6


@pytest.mark.asyncio
async def test_hub_subscriber_removed_on_cancel_and_close():
    hub = TelemetryHub()
    got: list[int] = []

    async def consumer():
        async with hub.subscribe() as sub:
            async for s in sub:
                got.append(s.seq)

    task = asyncio.create_task(consumer())
    await asyncio.sleep(0)
    assert hub.subscriber_count == 1
    snaps = snapshots(3)
    hub.publish(snaps[0])
    await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert got == [0] and hub.subscriber_count == 0
    hub.publish(snaps[1])  # fine with nobody listening

    task = asyncio.create_task(consumer())
    await asyncio.sleep(0)
    hub.publish(snaps[2])
    hub.close()  # the flight is over: the buffered one, then the end
    await asyncio.wait_for(task, 1.0)
    assert got == [0, 2] and hub.subscriber_count == 0


def test_publish_never_raises():
    hub = TelemetryHub()
    sub = hub.subscribe()
    sub._buf = None  # a broken subscriber
    hub.publish(snapshots(1)[0])
    assert hub.publish_errors == 1 and hub.latest is not None


# --- the server, in-process ---------------------------------------------------------------------------
@pytest.mark.asyncio
async def test_status_503_before_the_first_snapshot(aiohttp_client):
    client = await aiohttp_client(make_app(TelemetryHub(), FLIGHT_INFO))
    resp = await client.get("/api/status")
    assert resp.status == 503
    body = await resp.json()
    assert body["error"] == "no telemetry yet" and "not published" in body["reason"]
    assert body["schema_version"] == SCHEMA_VERSION and body["flight"] == FLIGHT_INFO


@pytest.mark.asyncio
async def test_status_schema(aiohttp_client):
    hub = TelemetryHub()
    for s in snapshots(80):
        hub.publish(s)
    client = await aiohttp_client(make_app(hub, {**FLIGHT_INFO, "log": Path("/tmp/x.csv")}))
    resp = await client.get("/api/status")
    assert resp.status == 200 and resp.content_type == "application/json"
    body = json.loads(await resp.text())  # strict JSON
    assert body["schema_version"] == SCHEMA_VERSION
    assert body["flight"] == {**FLIGHT_INFO, "log": "/tmp/x.csv"}
    assert body["hub"]["published"] == 80 and body["snapshot_age_s"] >= 0.0
    snap = body["snapshot"]
    assert tuple(snap) == SNAPSHOT_FIELDS
    assert snap["seq"] == 79 and snap["schema_version"] == SCHEMA_VERSION
    for key in (
        "mission",
        "phase",
        "controller_requested",
        "controller_in_charge",
        "fallback_reason",
        "backend",
    ):
        assert isinstance(snap[key], str), key
    for key in ("t_s", "remaining_s", "pos_err_m", "wind_speed_m_s", "loop_rate_hz", "metrics_mse_m2"):
        assert isinstance(snap[key], float), key
    for key in (
        "pos_enu_m",
        "setpoint_enu_m",
        "pos_err_enu_m",
        "vel_enu_m_s",
        "wind_enu_m_s",
        "wind_true_enu_m_s",
    ):
        assert isinstance(snap[key], list) and len(snap[key]) == 3, key
    assert isinstance(snap["wind_valid"], bool) and isinstance(snap["loop_overruns"], int)
    assert len(snap["hotwire_v"]) == 5 and len(snap["hist_wind_speed_m_s"]) == 40


@pytest.mark.asyncio
async def test_page_is_self_contained(aiohttp_client):
    client = await aiohttp_client(make_app(TelemetryHub(), FLIGHT_INFO))
    resp = await client.get("/")
    assert resp.status == 200 and resp.content_type == "text/html"
    text = await resp.text()
    assert "/api/stream" in text and "<canvas" in text and 'id="msg-count"' in text
    assert "http://" not in text and "https://" not in text and "<script src" not in text  # no CDN


@pytest.mark.asyncio
@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH"])
async def test_only_get(aiohttp_client, method):
    hub = TelemetryHub()
    client = await aiohttp_client(make_app(hub, FLIGHT_INFO))
    for path in ("/", "/api/status", "/api/stream"):
        resp = await client.request(method, path, data=b"{}")
        assert resp.status == 405, (method, path)
    assert hub.published == 0


async def _count_messages(ws, seconds: float) -> list[dict]:
    got = []
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while (left := end - loop.time()) > 0:
        try:
            msg = await ws.receive(timeout=left)
        except TimeoutError:
            break
        if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED):
            break
        assert msg.type == WSMsgType.TEXT, msg
        got.append(json.loads(msg.data))
    return got


@pytest.mark.asyncio
@pytest.mark.parametrize(("rate_hz", "lo", "hi"), [(None, 30, 45), (25.0, 20, 27)])
async def test_stream_rate(aiohttp_client, rate_hz, lo, hi):
    hub = TelemetryHub()
    client = await aiohttp_client(make_app(hub, FLIGHT_INFO, stream_rate_hz=rate_hz))
    async with publishing(hub, 40.0):
        ws = await client.ws_connect("/api/stream")
        await ws.receive(timeout=2.0)  # the first one, then count over one second
        got = await _count_messages(ws, 1.0)
        await ws.close()
    assert lo <= len(got) <= hi, f"{len(got)} messages in 1 s"
    seqs = [m["seq"] for m in got]
    assert seqs == sorted(seqs)
    assert set(got[0]) == set(SNAPSHOT_FIELDS) - {k for k in SNAPSHOT_FIELDS if k.startswith("hist_")}


def test_stream_rate_below_20_hz_is_refused():
    with pytest.raises(ValueError, match="20"):
        make_app(TelemetryHub(), stream_rate_hz=10.0)


@pytest.mark.asyncio
@pytest.mark.parametrize("how", ["close", "abort"])
async def test_client_leaving_mid_stream_harms_nothing(aiohttp_client, how):
    hub = TelemetryHub()
    app = make_app(hub, FLIGHT_INFO)
    client = await aiohttp_client(app)
    async with publishing(hub, 40.0) as publisher:
        if how == "close":
            ws = await client.ws_connect("/api/stream")
            await _count_messages(ws, 0.2)
            await ws.close()
        else:  # the browser tab is killed: the TCP connection just goes, no close frame
            session = aiohttp.ClientSession()
            ws = await session.ws_connect(client.make_url("/api/stream"))
            await _count_messages(ws, 0.2)
            ws._response.connection.transport.abort()
            await session.close()
        for _ in range(100):
            if hub.subscriber_count == 0:
                break
            await asyncio.sleep(0.02)
        assert hub.subscriber_count == 0
        before = hub.published
        await asyncio.sleep(0.2)
        assert hub.published > before and not publisher.done() and hub.publish_errors == 0
        ws2 = await client.ws_connect("/api/stream")  # and the next client is served
        assert len(await _count_messages(ws2, 0.3)) >= 5
        await ws2.close()
        for _ in range(50):
            if not app[SOCKETS_KEY]:
                break
            await asyncio.sleep(0.02)
        assert not app[SOCKETS_KEY]


@pytest.mark.asyncio
async def test_stream_ends_when_the_flight_ends(aiohttp_client):
    hub = TelemetryHub()
    client = await aiohttp_client(make_app(hub, FLIGHT_INFO))
    ws = await client.ws_connect("/api/stream")
    for s in snapshots(5):
        hub.publish(s)
    hub.close()
    got = await _count_messages(ws, 1.0)
    assert [m["seq"] for m in got] == [0, 1, 2, 3, 4] and ws.closed and ws.close_code == 1001


@pytest.mark.asyncio
async def test_serve_on_a_free_port():
    hub = TelemetryHub()
    hub.publish(snapshots(1)[0])
    async with aiohttp.ClientSession() as session:
        async with serve(hub, "127.0.0.1", 0, FLIGHT_INFO) as server:
            assert server.port > 0 and server.url == f"http://127.0.0.1:{server.port}/"
            async with session.get(server.url + "api/status") as resp:
                assert resp.status == 200 and (await resp.json())["snapshot"]["seq"] == 0
            ws = await session.ws_connect(server.url + "api/stream")
            assert json.loads((await ws.receive(timeout=2.0)).data)["seq"] == 0  # the latest, at once
        # the server stopped with the client still connected: it said goodbye and let go
        msg = await ws.receive(timeout=2.0)
        assert msg.type == WSMsgType.CLOSE and msg.data == 1001 and msg.extra == "server shutdown"
        await ws.close()
        assert hub.subscriber_count == 0
        with pytest.raises(aiohttp.ClientConnectionError):
            await session.get(server.url + "api/status")


@pytest.mark.asyncio
async def test_serve_port_in_use_fails_at_once():
    hub = TelemetryHub()
    async with serve(hub, "127.0.0.1", 0) as first:
        with pytest.raises(OSError):
            async with serve(hub, "127.0.0.1", first.port):
                pass


# --- the page in a real browser -----------------------------------------------------------------------
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


class DevTools:
    """Just enough of the Chrome DevTools protocol: evaluate an expression in the page."""

    def __init__(self, ws: aiohttp.ClientWebSocketResponse) -> None:
        self.ws = ws
        self.next_id = 0

    async def evaluate(self, expression: str):
        self.next_id += 1
        await self.ws.send_json(
            {
                "id": self.next_id,
                "method": "Runtime.evaluate",
                "params": {"expression": expression, "returnByValue": True},
            }
        )
        while True:
            msg = json.loads((await self.ws.receive(timeout=10.0)).data)
            if msg.get("id") == self.next_id:
                return msg["result"]["result"].get("value")


async def _wait_for(path: Path, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().strip():
            return path.read_text()
        await asyncio.sleep(0.1)
    raise TimeoutError(f"{path} did not appear in {timeout_s} s")


READ_PAGE = """JSON.stringify({
  count: Number(document.getElementById("msg-count").textContent),
  draws: Number(document.getElementById("draw-count").textContent),
  t: Number(document.getElementById("last-t").textContent),
  conn: document.getElementById("conn").textContent,
  phase: document.getElementById("phase").textContent,
  inCharge: document.getElementById("in-charge").textContent,
  wind: document.getElementById("wind-speed").textContent,
  mastLink: document.getElementById("mast-link").textContent,
  plot: document.getElementById("plot-wind").toDataURL().length + ":" +
        document.getElementById("plot-wind").toDataURL().slice(-64),
  exposed: document.getElementById("exposed").style.display === "block" ?
           document.getElementById("exposed").textContent : "",
})"""


class Browser:
    """A headless Chromium driven over its DevTools HTTP endpoint and protocol."""

    def __init__(self, session: aiohttp.ClientSession, port: int) -> None:
        self.session = session
        self.port = port

    async def targets(self) -> list[dict]:
        async with self.session.get(f"http://127.0.0.1:{self.port}/json/list") as resp:
            return await resp.json(content_type=None)

    async def open(self, url: str) -> dict:
        """A new tab at ``url`` (headless Chromium takes one URL on its command line)."""
        async with self.session.put(f"http://127.0.0.1:{self.port}/json/new?{url}") as resp:
            return await resp.json(content_type=None)

    async def page(self, url_prefix: str) -> dict:
        return next(
            t for t in await self.targets() if t.get("type") == "page" and t["url"].startswith(url_prefix)
        )

    @contextlib.asynccontextmanager
    async def devtools(self, target: dict):
        async with self.session.ws_connect(target["webSocketDebuggerUrl"], max_msg_size=0) as ws:
            yield DevTools(ws)


@contextlib.asynccontextmanager
async def chromium(url: str = "about:blank", *extra_args: str):
    """Headless Chromium on ``url`` for the body of the block; yields a :class:`Browser`."""
    with tempfile.TemporaryDirectory(prefix="flowdrone-chromium-") as profile:
        proc = await asyncio.create_subprocess_exec(
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--disable-dev-shm-usage",
            f"--user-data-dir={profile}",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            "--window-size=1200,900",
            *extra_args,
            url,
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.DEVNULL,
            start_new_session=True,  # its own process group: its helpers go with it
        )
        try:
            port = int((await _wait_for(Path(profile) / "DevToolsActivePort", 20.0)).split()[0])
            async with aiohttp.ClientSession() as session:
                yield Browser(session, port)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.wait(), 5.0)
            except TimeoutError:
                os.killpg(proc.pid, signal.SIGKILL)
                await proc.wait()


needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (Debian: apt-get install -y chromium)"
)


@pytest.mark.asyncio
@needs_chromium
async def test_page_plots_update_in_headless_chromium():
    hub = TelemetryHub()
    async with serve(hub, "127.0.0.1", 0, FLIGHT_INFO) as server, publishing(hub, 40.0):
        async with chromium(server.url) as browser:
            async with browser.devtools(await browser.page(server.url)) as cdp:
                first = None
                deadline = time.monotonic() + 15.0
                while time.monotonic() < deadline:
                    value = await cdp.evaluate(READ_PAGE)  # None until the page has loaded
                    first = json.loads(value) if value else None
                    if first and first["count"] >= 5 and first["draws"] >= 1:
                        break
                    await asyncio.sleep(0.2)
                await asyncio.sleep(1.0)
                second = json.loads(await cdp.evaluate(READ_PAGE))
    assert first is not None and first["count"] >= 5, first
    assert first["conn"] == "live" and first["phase"] in ("CALM", "GUST") and first["inCharge"]
    assert first["mastLink"] == "n/a: no network DAQ"  # the synthetic flight's DAQ has no network link
    assert first["wind"].endswith("m/s") or first["wind"] == "—"
    assert second["count"] >= first["count"] + 20, (first, second)  # >= 20 messages/s reached the page
    assert second["t"] > first["t"] and second["draws"] > first["draws"]
    assert second["plot"] != first["plot"]  # the canvas itself changed
    assert not first["exposed"]  # served on loopback: no warning on the page


# --- who may ask: Host, Origin, security headers ------------------------------------------------------
# Unit tests with the aiohttp client (which sends no Origin unless told, and any Host it is given), a
# server bound beyond loopback, the command line's --allow-origin, and a real browser on three origins.


async def _ws_status(client, host: str | None = None, origin: str | None = None) -> int:
    """101 when the stream opened (and sent a snapshot), else the handshake's HTTP status."""
    headers = {"Host": host} if host is not None else {}
    try:
        ws = await client.ws_connect("/api/stream", headers=headers, origin=origin)
    except aiohttp.WSServerHandshakeError as exc:
        return exc.status
    try:
        msg = await ws.receive(timeout=2.0)
        assert msg.type == WSMsgType.TEXT and json.loads(msg.data)["seq"] >= 0
    finally:
        await ws.close()
    return 101


def _published_hub(n: int = 3) -> TelemetryHub:
    hub = TelemetryHub()
    for s in snapshots(n):
        hub.publish(s)
    return hub


@pytest.mark.asyncio
@pytest.mark.parametrize("name", ["127.0.0.1", "localhost", "LOCALHOST", "[::1]", "127.0.0.2"])
async def test_loopback_names_with_the_right_port_are_served(aiohttp_client, name):
    client = await aiohttp_client(make_app(_published_hub(), FLIGHT_INFO))
    host = f"{name}:{client.server.port}"
    for path in ("/", "/api/status"):
        resp = await client.get(path, headers={"Host": host})
        assert resp.status == 200, (path, host, await resp.text())
    assert await _ws_status(client, host) == 101  # no Origin: a tool, not a browser page
    assert await _ws_status(client, host, origin=f"http://{host}") == 101  # the page's own origin


@pytest.mark.asyncio
@pytest.mark.parametrize(
    "host",
    [
        "evil.example:{port}",  # DNS rebinding: the attacker's name, now resolving to 127.0.0.1
        "evil.example",
        "localhost",  # no port: 80, not this one
        "127.0.0.1:{other}",
        "localhost.:{port}",
        "10.11.12.13:{port}",  # not this server's address
        "{name}:{port}",  # this machine's name, but the server is bound to loopback only
        "",
        "a b:{port}",
        "127.0.0.1:{port}:1",
    ],
)
async def test_a_wrong_host_is_refused_on_every_route(aiohttp_client, host):
    hub = _published_hub()
    app = make_app(hub, FLIGHT_INFO)
    client = await aiohttp_client(app)
    port = client.server.port
    host = host.format(port=port, other=port + 1 if port < 65535 else port - 1, name=socket.gethostname())
    for method, path in [("GET", "/"), ("GET", "/api/status"), ("GET", "/nowhere"), ("POST", "/")]:
        resp = await client.request(method, path, headers={"Host": host})
        body = await resp.text()
        assert resp.status == 421, (method, path, host, resp.status)
        assert body.startswith("421 Misdirected Request: ") and "DNS rebinding" in body, body
        assert resp.content_type == "text/plain" and resp.headers["X-Content-Type-Options"] == "nosniff"
    assert await _ws_status(client, host) == 421
    assert await _ws_status(client, host, origin=f"http://{host}") == 421  # a rebound page's own origin
    assert hub.subscriber_count == 0 and app[STATS_KEY]["clients"] == 0
    assert app[GUARD_KEY].refused["host"] == 6


@pytest.mark.asyncio
async def test_the_refusal_names_the_host_and_what_the_server_answers_to(aiohttp_client):
    client = await aiohttp_client(make_app(TelemetryHub()))
    port = client.server.port
    resp = await client.get("/", headers={"Host": f"evil.example:{port}"})
    body = await resp.text()
    assert f"'evil.example:{port}'" in body and f"127.0.0.1:{port}" in body and f"localhost:{port}" in body


@pytest.mark.asyncio
@pytest.mark.parametrize(
    ("origin", "status"),
    [
        (None, 101),  # curl, websocat, a script: allowed with the right Host
        ("http://127.0.0.1:{port}", 101),  # the page's own
        ("http://localhost:{port}", 101),  # the page opened as localhost, the stream as 127.0.0.1
        ("HTTP://LocalHost:{port}", 101),
        ("http://127.0.0.1:{other}", 403),  # another server on this machine: another origin
        ("http://evil.example:{port}", 403),
        ("http://evil.example", 403),
        ("https://evil.example", 403),
        ("null", 403),  # a sandboxed frame or a file: page
        ("file://", 403),
        ("http://127.0.0.1:{port}/path", 403),  # not an origin
        ("garbage", 403),
    ],
)
async def test_websocket_origin(aiohttp_client, origin, status):
    hub = _published_hub()
    app = make_app(hub, FLIGHT_INFO)
    client = await aiohttp_client(app)
    port = client.server.port
    origin = origin and origin.format(port=port, other=port + 1 if port < 65535 else port - 1)
    assert await _ws_status(client, origin=origin) == status
    if status == 403:
        assert hub.subscriber_count == 0 and app[STATS_KEY]["clients"] == 0  # refused before the upgrade
        resp = await client.get("/api/status", headers={"Origin": origin})  # and on the other routes
        body = await resp.text()
        assert resp.status == 403 and body.startswith("403 Forbidden: ") and repr(origin) in body
        assert "--allow-origin" in body and "Access-Control-Allow-Origin" not in resp.headers
        assert app[GUARD_KEY].refused == {"host": 0, "origin": 2}


@pytest.mark.asyncio
async def test_two_origin_headers_are_refused_even_when_the_first_is_its_own(aiohttp_client):
    from multidict import CIMultiDict

    app = make_app(_published_hub(), FLIGHT_INFO)
    client = await aiohttp_client(app)
    own = f"http://127.0.0.1:{client.server.port}"
    for pair in ((own, "http://evil.example"), (own, own)):
        headers = CIMultiDict([("Origin", pair[0]), ("Origin", pair[1])])
        resp = await client.get("/api/status", headers=headers)
        assert resp.status == 403 and "at most one Origin header" in await resp.text()
    assert (await client.get("/api/status", headers={"Origin": own})).status == 200


@pytest.mark.asyncio
async def test_an_allowed_origin_may_read_the_stream(aiohttp_client):
    hub = _published_hub()
    app = make_app(
        hub, allowed_origins=["http://gcs.example:3000", "HTTPS://Dash.Example/", "http://lab:9000"]
    )
    client = await aiohttp_client(app)
    assert await _ws_status(client, origin="http://gcs.example:3000") == 101
    assert await _ws_status(client, origin="https://dash.example:443") == 101  # the default port, spelled
    assert await _ws_status(client, origin="http://gcs.example:3001") == 403
    assert await _ws_status(client, origin="https://gcs.example:3000") == 403  # another scheme
    assert await _ws_status(client, origin="http://dash.example") == 403
    # an allowed origin's HOST:PORT is a name this server answers to: a DNS name or a port forward of it
    assert await _ws_status(client, host="lab:9000", origin="http://lab:9000") == 101
    assert (await client.get("/", headers={"Host": "lab:9000"})).status == 200
    resp = await client.get("/", headers={"Host": "gcs.example:3001"})
    assert resp.status == 421
    resp = await client.get("/api/status", headers={"Origin": "http://evil.example"})
    assert "http://gcs.example:3000" in await resp.text()  # the refusal lists what is allowed


@pytest.mark.parametrize(
    ("value", "normalized"),
    [
        ("http://gcs.example:3000", "http://gcs.example:3000"),
        ("https://GCS.example:443/", "https://gcs.example"),
        ("http://192.168.1.20", "http://192.168.1.20"),
        ("http://[fe80::1]:8080", "http://[fe80::1]:8080"),
        ("http://localhost:80", "http://localhost"),
    ],
)
def test_parse_origin(value, normalized):
    assert parse_origin(value) == normalized


@pytest.mark.parametrize(
    "bad",
    [
        "gcs.example:3000",
        "ftp://gcs.example",
        "ws://gcs.example",
        "http://",
        "http://:80",
        "http://gcs.example/dash",
        "http://gcs.example?x=1",
        "http://gcs.example#top",
        "http://user@gcs.example",
        "http://gcs.example:0",
        "http://gcs.example:70000",
        "http://gcs.example:port",
        "http://evil example",
        "*",
        "null",
        "",
    ],
)
def test_parse_origin_names_the_bad_value(bad):
    with pytest.raises(ValueError) as err:
        parse_origin(bad)
    assert repr(bad) in str(err.value)
    with pytest.raises(ValueError):
        make_app(TelemetryHub(), allowed_origins=[bad])


@pytest.mark.asyncio
async def test_security_headers(aiohttp_client):
    client = await aiohttp_client(make_app(_published_hub()))
    page = await client.get("/")
    csp = page.headers["Content-Security-Policy"]
    assert csp == PAGE_CSP
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["connect-src"] == "'self'" and directives["frame-ancestors"] == "'none'"
    assert directives["default-src"] == "'none'" and "unsafe-inline" not in csp
    text = await page.text()
    script = text.split("<script>", 1)[1].split("</script>", 1)[0]
    digest = base64.b64encode(hashlib.sha256(script.encode()).digest()).decode()
    assert directives["script-src"] == f"'sha256-{digest}'"  # the page's own script, and only it, runs
    for resp in (page, await client.get("/api/status"), await client.get("/", headers={"Host": "x:1"})):
        assert resp.headers["X-Content-Type-Options"] == "nosniff"
        assert resp.headers["X-Frame-Options"] == "DENY"
        assert "frame-ancestors 'none'" in resp.headers["Content-Security-Policy"]
        assert resp.headers["Cross-Origin-Resource-Policy"] == "same-origin"
        assert resp.headers["Referrer-Policy"] == "no-referrer"


@pytest.mark.asyncio
async def test_loopback_serve_says_nothing_and_the_status_says_so(capsys):
    async with aiohttp.ClientSession() as session, serve(_published_hub(), "127.0.0.1", 0) as server:
        async with session.get(server.url + "api/status") as resp:
            exposure = (await resp.json())["exposure"]
    assert exposure == {"beyond_loopback": False, "bound": [f"127.0.0.1:{server.port}"], "warning": None}
    assert capsys.readouterr().err == ""


@pytest.mark.asyncio
async def test_serving_beyond_loopback_warns_and_answers_to_the_machines_names(capsys):
    name = socket.gethostname().lower()
    async with aiohttp.ClientSession() as session, serve(_published_hub(), "0.0.0.0", 0) as server:
        port = server.port
        err = capsys.readouterr().err
        assert "WARNING" in err and "beyond loopback" in err and "every interface" in err
        assert "anyone on that network can read it" in err and "127.0.0.1" in err and str(port) in err
        url = f"http://127.0.0.1:{port}/"
        for host, status in [
            (f"127.0.0.1:{port}", 200),
            (f"localhost:{port}", 200),
            (f"0.0.0.0:{port}", 200),  # the bound address itself
            (f"{name}:{port}", 200),
            (f"{name.split('.')[0]}.local:{port}", 200),  # mDNS, as a Pi is often reached
            (f"evil.example:{port}", 421),
            (f"{name}:{port + 1}", 421),
        ]:
            async with session.get(url + "api/status", headers={"Host": host}) as resp:
                assert resp.status == status, host
                if status == 200:
                    exposure = (await resp.json())["exposure"]
                    assert exposure["beyond_loopback"] and exposure["bound"] == [f"0.0.0.0:{port}"]
                    assert exposure["warning"] in err
        ws = await session.ws_connect(url + "api/stream", origin=f"http://{name}:{port}")
        assert (await ws.receive(timeout=2.0)).type == WSMsgType.TEXT
        await ws.close()
        with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
            await session.ws_connect(url + "api/stream", origin=f"http://evil.example:{port}")
        assert refused.value.status == 403


def _lan_address() -> str | None:
    """This machine's address on its default route (nothing is sent), or None without one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # TEST-NET-1: only picks the route
        except OSError:
            return None
        ip = s.getsockname()[0]
    return None if ip.startswith("127.") or ip == "0.0.0.0" else ip


@pytest.mark.asyncio
async def test_serving_on_an_interface_address_answers_to_it_and_warns(capsys):
    ip = _lan_address()
    if ip is None:
        pytest.skip("no non-loopback IPv4 address on this machine")
    async with aiohttp.ClientSession() as session, serve(_published_hub(), ip, 0) as server:
        port = server.port
        err = capsys.readouterr().err
        assert f"beyond loopback ({ip}:{port}, port {port})" in err
        for host, status in [
            (f"{ip}:{port}", 200),
            (f"127.0.0.1:{port}", 421),
            (f"evil.example:{port}", 421),
        ]:
            async with session.get(f"http://{ip}:{port}/", headers={"Host": host}) as resp:
                assert resp.status == status, host


def test_allow_origin_on_the_command_line(tmp_path, capsys):
    from flowdrone_app.cli import _allowed_origins, main

    base = ["fly", "--log-dir", str(tmp_path), "--no-dashboard", "--daq", "none"]
    for bad in ("ftp://gcs.example", "http://gcs.example/dash", "gcs.example:3000"):
        assert main([*base, "--serve", "127.0.0.1:0", "--allow-origin", bad]) == 2
        err = capsys.readouterr().err
        assert f"--allow-origin {bad!r}" in err, err
    assert main([*base, "--allow-origin", "http://gcs.example"]) == 2  # nothing served
    assert "only with --serve" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing flown, nothing written
    assert _allowed_origins("127.0.0.1:0", ["HTTP://GCS.example:3000"]) == ("http://gcs.example:3000",)


def test_a_flight_serves_the_origins_it_was_told_to_allow(tmp_path):
    """TelemetryOptions.allow_origins reaches the flight's server: a 1 s real-time flight, watched from an
    allowed origin (streams) and from another (refused before the upgrade)."""
    from flowdrone_app.app import FlightRequest, TelemetryOptions, fly
    from flowdrone_app.config import load_config

    cfg = load_config(overrides=["mission.calm_time_s=0.5", "mission.gust_time_s=1.0"])
    urls: list[str] = []
    telemetry = TelemetryOptions(
        serve=("127.0.0.1", 0), allow_origins=("http://gcs.example:3000",), on_serving=urls.append
    )

    async def watch() -> tuple[int, int]:
        while not urls:
            await asyncio.sleep(0.01)
        codes = []
        async with aiohttp.ClientSession() as session:
            for origin in ("http://gcs.example:3000", "http://evil.example:3000"):
                try:
                    ws = await session.ws_connect(urls[0] + "api/stream", origin=origin)
                    msg = await ws.receive(timeout=2.0)
                    assert msg.type == WSMsgType.TEXT
                    await ws.close()
                    codes.append(101)
                except aiohttp.WSServerHandshakeError as exc:
                    codes.append(exc.status)
        return codes[0], codes[1]

    async def both() -> tuple[int, int]:
        req = FlightRequest(log_dir=tmp_path, daq="none", realtime=True)
        _, codes = await asyncio.gather(fly(req, cfg, telemetry), watch())
        return codes

    assert asyncio.run(both()) == (101, 403)


# The same probe script on two origins: it opens the telemetry stream and reports, in its title and by
# a POST to the server it came from, what it received.
PROBE_HTML = """<!doctype html><html><head><meta charset="utf-8"><title>probing</title></head><body><script>
const out = { messages: 0, opened: false, closed: null, first: null };
let reported = false;
function report() {
  if (reported) return;
  reported = true;
  document.title = "probe:" + JSON.stringify(out);
  fetch("/report", { method: "POST", body: JSON.stringify(out) }).catch(() => {});
}
const ws = new WebSocket("TARGET");
ws.onopen = () => { out.opened = true; };
ws.onmessage = (ev) => {
  out.messages += 1;
  if (out.first === null) out.first = ev.data.slice(0, 60);
  if (out.messages >= 3) { report(); ws.close(); }
};
ws.onclose = (ev) => { out.closed = ev.code; report(); };
</script></body></html>"""


def _probe_routes(app: aiohttp.web.Application, target: dict[str, str], reports: list[dict]) -> None:
    """``/probe`` (the script, streaming from ``target["url"]``, set once the port is known) and
    ``/report``, where the script says what it received."""

    async def probe(request):
        return aiohttp.web.Response(
            text=PROBE_HTML.replace("TARGET", target["url"]),
            content_type="text/html",
            headers={"Content-Security-Policy": "script-src 'unsafe-inline'; connect-src *"},
        )

    async def report(request):
        reports.append(json.loads(await request.text()))
        return aiohttp.web.Response(text="thanks")

    app.router.add_get("/probe", probe)
    app.router.add_post("/report", report)


@contextlib.asynccontextmanager
async def _running(app: aiohttp.web.Application, host: str = "127.0.0.1"):
    runner = aiohttp.web.AppRunner(app, handle_signals=False, access_log=None)
    await runner.setup()
    try:
        site = aiohttp.web.TCPSite(runner, host, 0)
        await site.start()
        yield runner.addresses[0][1]
    finally:
        await runner.cleanup()


async def _title(browser: Browser, url: str, prefix: str, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        # /json/list escapes the title as HTML
        title = html.unescape(next((t["title"] for t in await browser.targets() if t["url"] == url), ""))
        if title.startswith(prefix):
            return title
        await asyncio.sleep(0.1)
    raise TimeoutError(f"{url}: no title {prefix!r} in {timeout_s} s")


@pytest.mark.asyncio
@needs_chromium
async def test_in_chromium_a_page_from_another_origin_reads_nothing():
    """The same script: served by the telemetry server it streams; served by another server on another
    port (another origin) it is refused before the upgrade, and its server learns nothing; a page under a
    rebound name (evil.example -> 127.0.0.1) gets 421; a server bound beyond loopback says so on its page."""
    hub = TelemetryHub()
    telemetry = make_app(hub, FLIGHT_INFO)
    evil = aiohttp.web.Application()
    own_reports: list[dict] = []
    evil_reports: list[dict] = []
    target: dict[str, str] = {}
    _probe_routes(telemetry, target, own_reports)  # a test route on the server's own origin
    _probe_routes(evil, target, evil_reports)
    async with (
        publishing(hub, 40.0),
        _running(telemetry) as port,
        _running(evil) as evil_port,
        serve(_published_hub(), "0.0.0.0", 0) as exposed,
    ):
        target["url"] = f"ws://127.0.0.1:{port}/api/stream"
        own_url = f"http://127.0.0.1:{port}/probe"
        evil_url = f"http://127.0.0.1:{evil_port}/probe"
        rebound_url = f"http://evil.example:{port}/"
        exposed_url = f"http://127.0.0.1:{exposed.port}/"
        async with chromium(own_url, "--host-resolver-rules=MAP evil.example 127.0.0.1") as browser:
            for url in (evil_url, rebound_url, exposed_url):
                await browser.open(url)
            own = json.loads((await _title(browser, own_url, "probe:", 15.0)).removeprefix("probe:"))
            other = json.loads((await _title(browser, evil_url, "probe:", 15.0)).removeprefix("probe:"))
            async with browser.devtools(await browser.page(rebound_url)) as cdp:
                rebound = await cdp.evaluate("document.body ? document.body.innerText : ''")
            async with browser.devtools(await browser.page(exposed_url)) as cdp:
                banner = ""
                deadline = time.monotonic() + 10.0
                while not banner and time.monotonic() < deadline:
                    banner = await cdp.evaluate(
                        "(e => e && e.style.display === 'block' ? e.textContent : '')"
                        "(document.getElementById('exposed'))"
                    )
                    await asyncio.sleep(0.1)
            for _ in range(50):  # the POSTs back may land just after the titles
                if own_reports and evil_reports:
                    break
                await asyncio.sleep(0.05)
    assert own["opened"] and own["messages"] >= 3 and '"mission":"hover-gust"' in own["first"], own
    assert other == {"messages": 0, "opened": False, "closed": 1006, "first": None}, other
    assert evil_reports == [other] and own_reports == [own]  # the other origin's server learned nothing
    assert rebound.startswith("421 Misdirected Request") and "DNS rebinding" in rebound, rebound
    guard = telemetry[GUARD_KEY]
    assert guard.refused["origin"] >= 1 and guard.refused["host"] >= 1
    assert telemetry[STATS_KEY]["clients"] == 1  # only the page on the server's own origin was streamed to
    assert "anyone on that network can read it" in banner, banner
