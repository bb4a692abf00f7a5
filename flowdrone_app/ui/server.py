"""Live telemetry over HTTP, read-only: nothing served here can change the flight.

* ``GET /`` a self-contained page (inline JS, no CDN) with live canvas plots of the position error and
  the wind speed (raw, filtered, true) and the operator's key numbers, fed by the WebSocket;
* ``GET /api/status`` the latest snapshot (``TelemetrySnapshot.as_dict()``) with the schema version,
  the flight's description and the hub's counters; 503 with the reason before the first snapshot;
* ``GET /api/stream`` a WebSocket that sends every published snapshot as JSON (40 Hz with the
  default loop), or the newest at most ``stream_rate_hz`` times a second (>= 20 Hz) when throttled.
  Its messages are ``as_dict(history=False)``: without the ``hist_*`` sparkline buffers, which a
  streaming client keeps itself (a third of the encoding time and of the link's bandwidth).

Only GET (and HEAD) routes exist; any other method gets 405. A client that goes away mid-stream
costs its subscription and nothing else: the send loop ends quietly, the subscriber is removed, the
hub and the control loop never see it. Build the app with :func:`make_app` (tests use it with the
``aiohttp_client`` fixture); :func:`serve` runs it on a TCP port for the length of an ``async with``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from typing import Any

from aiohttp import WSCloseCode, WSMsgType, web

from flowdrone_app.runtime.telemetry import SCHEMA_VERSION, Subscription, TelemetryHub

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
STREAM_MIN_HZ = 20.0
WS_HEARTBEAT_S = 10.0

HUB_KEY = web.AppKey("flowdrone_hub", TelemetryHub)
INFO_KEY = web.AppKey("flowdrone_flight_info", dict)
SOCKETS_KEY = web.AppKey("flowdrone_sockets", set)
PERIOD_KEY = web.AppKey("flowdrone_stream_period_s", float)
STATS_KEY = web.AppKey("flowdrone_server_stats", dict)


def parse_host_port(value: str | None) -> tuple[str, int]:
    """``"HOST:PORT"``, ``"PORT"``, ``":PORT"``, ``"[IPv6]:PORT"`` or None/"" -> (host, port).

    The defaults are 127.0.0.1 and 8080; port 0 picks a free port. A ValueError names the bad value.
    """
    if value is None or not value.strip():
        return DEFAULT_HOST, DEFAULT_PORT
    text = value.strip()
    if text.isdigit():
        host, port_text = DEFAULT_HOST, text
    else:
        host, sep, port_text = text.rpartition(":")
        if not sep or not port_text.isdigit():
            raise ValueError(f"--serve: expected HOST:PORT or PORT, got {value!r}")
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        if ":" in host and not text.startswith("["):
            raise ValueError(f"--serve: write an IPv6 address in brackets, [ADDR]:PORT, got {value!r}")
        host = host or DEFAULT_HOST
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise ValueError(f"--serve: port must be 0..65535 (0: any free port), got {port} in {value!r}")
    return host, port


# --- handlers -----------------------------------------------------------------------------------
async def _index(request: web.Request) -> web.Response:
    return web.Response(text=INDEX_HTML, content_type="text/html", headers={"Cache-Control": "no-store"})


async def _status(request: web.Request) -> web.Response:
    app = request.app
    hub = app[HUB_KEY]
    head = {
        "schema_version": SCHEMA_VERSION,
        "flight": app[INFO_KEY],
        "hub": {
            "published": hub.published,
            "subscribers": hub.subscriber_count,
            "dropped": hub.dropped,
            "closed": hub.closed,
        },
    }
    snap = hub.latest
    headers = {"Cache-Control": "no-store"}
    if snap is None:
        head["error"] = "no telemetry yet"
        head["reason"] = "the flight has not published a snapshot yet (not started, or still taking off)"
        return web.json_response(head, status=503, headers=headers)
    age = hub.latest_age_s
    head["snapshot_age_s"] = round(age, 4)
    text = json.dumps(head, allow_nan=False)
    # splice the snapshot's cached JSON in rather than encoding it once more
    body = f'{text[:-1]},"snapshot":{snap.to_json()}}}'
    return web.Response(text=body, content_type="application/json", headers=headers)


async def _send_loop(ws: web.WebSocketResponse, sub: Subscription, period_s: float, stats: dict) -> None:
    """Send snapshots until the hub closes or the client goes; never raises (but cancellation)."""
    loop = asyncio.get_running_loop()
    try:
        while True:
            if period_s > 0.0:
                snap = await sub.get_latest()
                t0 = loop.time()
                await ws.send_str(snap.to_json(history=False))
                await asyncio.sleep(max(0.0, period_s - (loop.time() - t0)))
            else:
                snap = await sub.get()
                await ws.send_str(snap.to_json(history=False))
            stats["messages"] += 1
    except StopAsyncIteration:
        with contextlib.suppress(Exception):
            await ws.close(code=WSCloseCode.GOING_AWAY, message=b"flight over")
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # the client went away mid-send: its loss, never the flight's
        stats["send_errors"] += 1
        log.debug("telemetry stream to a client ended: %s: %s", type(exc).__name__, exc)
        with contextlib.suppress(Exception):
            await ws.close(code=WSCloseCode.GOING_AWAY)


async def _stream(request: web.Request) -> web.WebSocketResponse:
    app = request.app
    hub = app[HUB_KEY]
    ws = web.WebSocketResponse(heartbeat=WS_HEARTBEAT_S)
    await ws.prepare(request)
    sockets: set[web.WebSocketResponse] = app[SOCKETS_KEY]
    sockets.add(ws)
    app[STATS_KEY]["clients"] += 1
    sub = hub.subscribe(with_latest=True)  # start with what there is, not with the next tick
    sender = asyncio.create_task(_send_loop(ws, sub, app[PERIOD_KEY], app[STATS_KEY]))
    try:
        async for msg in ws:  # nothing a client says is acted on; this notices when it goes
            if msg.type == WSMsgType.ERROR:
                break
    finally:
        # the bookkeeping first, synchronously: aiohttp may cancel this handler again while it awaits
        sender.cancel()
        sub.close()
        sockets.discard(ws)
        await asyncio.gather(sender, return_exceptions=True)
        if not ws.closed:
            with contextlib.suppress(Exception):
                await ws.close()
    return ws


async def _close_sockets(app: web.Application) -> None:
    for ws in list(app[SOCKETS_KEY]):
        with contextlib.suppress(Exception):
            await ws.close(code=WSCloseCode.GOING_AWAY, message=b"server shutdown")


def make_app(
    hub: TelemetryHub, flight_info: Mapping[str, Any] | None = None, *, stream_rate_hz: float | None = None
) -> web.Application:
    """The read-only telemetry app over ``hub``.

    ``flight_info``: what the page and ``/api/status`` say about the flight (mission, controller,
    backend, seed, log path...); anything not JSON becomes its ``str``. ``stream_rate_hz``: None
    sends every snapshot; a number (>= 20) sends the newest at most that often.
    """
    if stream_rate_hz is not None and not stream_rate_hz >= STREAM_MIN_HZ:
        raise ValueError(
            f"stream_rate_hz must be >= {STREAM_MIN_HZ:g} Hz (or None: every snapshot), got {stream_rate_hz}"
        )
    app = web.Application()
    app[HUB_KEY] = hub
    app[INFO_KEY] = json.loads(json.dumps(dict(flight_info or {}), default=str))
    app[SOCKETS_KEY] = set()
    app[PERIOD_KEY] = 0.0 if stream_rate_hz is None else 1.0 / stream_rate_hz
    app[STATS_KEY] = {"clients": 0, "messages": 0, "send_errors": 0}
    app.router.add_get("/", _index)
    app.router.add_get("/api/status", _status)
    app.router.add_get("/api/stream", _stream)
    app.on_shutdown.append(_close_sockets)
    return app


@dataclass(frozen=True)
class TelemetryServer:
    """A running server: where it listens and its app."""

    host: str
    port: int  # the bound port (the one picked when asked for 0)
    app: web.Application

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"


@contextlib.asynccontextmanager
async def serve(
    hub: TelemetryHub,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    flight_info: Mapping[str, Any] | None = None,
    *,
    stream_rate_hz: float | None = None,
    shutdown_timeout_s: float = 2.0,
) -> AsyncIterator[TelemetryServer]:
    """Serve ``hub`` on ``host:port`` for the body of the ``async with``; yields the bound address.

    Binding fails at once (OSError: port in use, bad address) before anything flies, if entered first.
    """
    app = make_app(hub, flight_info, stream_rate_hz=stream_rate_hz)
    runner = web.AppRunner(app, handle_signals=False, access_log=None, shutdown_timeout=shutdown_timeout_s)
    await runner.setup()
    try:
        site = web.TCPSite(runner, host, port)
        await site.start()
        bound = runner.addresses[0]
        yield TelemetryServer(host=host, port=int(bound[1]), app=app)
    finally:
        await runner.cleanup()


INDEX_HTML = r"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>FlowDrone live telemetry</title>
<style>
  :root { color-scheme: dark; }
  body { margin: 0; font: 14px/1.4 system-ui, sans-serif; background: #111418; color: #dde3ea; }
  header { display: flex; flex-wrap: wrap; gap: 1.5em; align-items: baseline; padding: .6em 1em;
           background: #1b2027; border-bottom: 1px solid #2c333d; }
  header h1 { font-size: 1.1em; margin: 0; }
  .phase { padding: .1em .6em; border-radius: .3em; font-weight: bold; background: #2a6f97; color: #fff; }
  .phase.gust { background: #c9a227; color: #111; }
  #envelope, #fallback { display: none; margin: .6em 1em; padding: .5em 1em; background: #a4161a; color: #fff;
              font-weight: bold; border-radius: .3em; }
  #conn.ok { color: #70e000; } #conn.bad { color: #ff595e; }
  main { display: grid; grid-template-columns: minmax(0, 3fr) minmax(16em, 1fr); gap: 1em; padding: 1em; }
  .plot { background: #161a20; border: 1px solid #2c333d; border-radius: .3em; margin-bottom: 1em; }
  .plot h2, aside h2 { font-size: .95em; margin: .4em .8em; color: #9fb3c8; }
  canvas { display: block; width: 100%; height: 220px; }
  aside { background: #161a20; border: 1px solid #2c333d; border-radius: .3em; padding-bottom: .5em; }
  dl { display: grid; grid-template-columns: auto 1fr; gap: .2em .8em; margin: 0 .8em; }
  dt { color: #8899aa; } dd { margin: 0; font-variant-numeric: tabular-nums; text-align: right; }
  .ok { color: #70e000; } .warn { color: #ffca3a; } .bad { color: #ff595e; } .na { color: #667; }
  footer { padding: 0 1em 1em; color: #667; font-size: .85em; }
</style>
</head>
<body>
<header>
  <h1>FlowDrone <span id="mission">—</span></h1>
  <span id="phase" class="phase">—</span>
  <span>t <b id="last-t">—</b> s, T-<b id="remaining">—</b> s</span>
  <span>in charge: <b id="in-charge">—</b> <small>(requested <span id="requested">—</span>)</small></span>
  <span>stream: <b id="conn" class="bad">connecting</b>, <span id="msg-count">0</span> msgs</span>
</header>
<div id="envelope"></div>
<div id="fallback"></div>
<main>
  <section>
    <div class="plot"><h2>Position error |p − p<sub>sp</sub>| (m) and along the gust axis, last 30 s</h2>
      <canvas id="plot-err"></canvas></div>
    <div class="plot"><h2>Horizontal wind speed (m/s): filtered, raw, true, last 30 s</h2>
      <canvas id="plot-wind"></canvas></div>
  </section>
  <aside>
    <h2>Now</h2>
    <dl>
      <dt>|error|</dt><dd id="pos-err">—</dd>
      <dt>error x, y, z</dt><dd id="pos-err-vec">—</dd>
      <dt>wind filtered</dt><dd id="wind-speed">—</dd>
      <dt>wind raw</dt><dd id="wind-raw">—</dd>
      <dt>wind true</dt><dd id="wind-true">—</dd>
      <dt>wind toward</dt><dd id="wind-dir">—</dd>
      <dt>wind</dt><dd id="wind-state">—</dd>
      <dt>hot-wires V</dt><dd id="volts">—</dd>
      <dt>loop</dt><dd id="loop">—</dd>
      <dt>jitter p99</dt><dd id="jitter">—</dd>
      <dt>overruns</dt><dd id="overruns">—</dd>
      <dt>link</dt><dd id="link">—</dd>
      <dt>DAQ</dt><dd id="daq">—</dd>
    </dl>
    <h2>Metrics so far (<span id="metrics-axis">—</span>)</h2>
    <dl>
      <dt>max error</dt><dd id="m-max">—</dd>
      <dt>MSE</dt><dd id="m-mse">—</dd>
      <dt>range</dt><dd id="m-range">—</dd>
    </dl>
  </aside>
</main>
<footer>Read-only view. Plots redrawn <span id="draw-count">0</span> times. Schema <span id="schema">—</span>.
  <span id="flight-info"></span></footer>
<script>
"use strict";
const WINDOW_S = 30;
const $ = (id) => document.getElementById(id);
const num = (v, d = 2, unit = "") => (typeof v === "number" && isFinite(v)) ? v.toFixed(d) + unit : "—";
const series = { t: [], err: [], along: [], wind: [], raw: [], truth: [] };
let msgCount = 0, drawCount = 0, dirty = false, lastSeq = -1;
const STATE_CLASS = { ok: "ok", stale: "warn", degraded: "warn", lost: "bad", down: "bad" };

function setText(id, text, cls) {
  const el = $(id);
  el.textContent = text;
  if (cls !== undefined) el.className = cls;
}

function push(s) {
  if (s.seq <= lastSeq) for (const k in series) series[k].length = 0;  // a new flight began
  lastSeq = s.seq;
  series.t.push(s.t_s); series.err.push(s.pos_err_m); series.along.push(s.pos_err_axis_m);
  series.wind.push(s.wind_speed_m_s); series.raw.push(s.wind_raw_speed_m_s);
  series.truth.push(s.wind_true_speed_m_s);
  while (series.t.length && series.t[0] < s.t_s - WINDOW_S) for (const k in series) series[k].shift();
  dirty = true;
}

function show(s) {
  setText("mission", s.mission + " · " + s.backend);
  setText("phase", s.phase.toUpperCase(), "phase " + s.phase);
  setText("last-t", num(s.t_s, 2));
  setText("remaining", num(s.remaining_s, 1));
  setText("in-charge", s.controller_in_charge, s.fallback_reason ? "bad" : "ok");
  setText("requested", s.controller_requested);
  const env = $("envelope");
  if (s.envelope_state) {
    env.textContent = "FLIGHT ENVELOPE: " + s.envelope_state;
    env.style.display = "block";
  } else env.style.display = "none";
  const fb = $("fallback");
  if (s.fallback_reason) {
    fb.textContent = "FALLBACK: " + s.controller_in_charge + " in charge instead of " +
      s.controller_requested + " (" + s.fallback_reason + ")";
    fb.style.display = "block";
  } else fb.style.display = "none";
  setText("pos-err", num(s.pos_err_m, 3, " m"));
  setText("pos-err-vec", (s.pos_err_enu_m || []).map((v) => num(v, 3)).join(", "));
  setText("wind-speed", num(s.wind_speed_m_s, 2, " m/s"));
  setText("wind-raw", num(s.wind_raw_speed_m_s, 2, " m/s"));
  setText("wind-true", s.wind_true_enu_m_s ? num(s.wind_true_speed_m_s, 2, " m/s") : "n/a");
  setText("wind-dir", num(s.wind_dir_deg, 0, "°"));
  if (s.wind_valid) setText("wind-state", "valid (" + s.wind_source + ")", "ok");
  else if (s.wind_source === "none") setText("wind-state", "n/a: " + (s.wind_reason || "no estimate"), "na");
  else setText("wind-state", "INVALID: " + (s.wind_reason || "no reason given"), "bad");
  if (s.hotwire_v) setText("volts", s.hotwire_v.map((v) => num(v, 2)).join(" "), "");
  else setText("volts", "n/a: no DAQ", "na");
  setText("loop", num(s.loop_rate_hz, 1, " Hz") + " / " + num(s.loop_nominal_hz, 0));
  setText("jitter", num(s.loop_jitter_p99_ms, 2, " ms"));
  setText("overruns", String(s.loop_overruns), s.loop_overruns ? "warn" : "ok");
  setText("link", s.link_state + " (" + num(s.link_age_s, 3, " s") + ")", STATE_CLASS[s.link_state] || "na");
  setText("daq", s.daq_present ? s.daq_state + ", " + num(s.daq_samples_per_s, 0, "/s") + ", invalid " +
          s.daq_invalid_ticks + (s.daq_last_reason ? ": " + s.daq_last_reason : "") : "n/a: no DAQ",
          STATE_CLASS[s.daq_state] || "na");
  setText("metrics-axis", s.metrics_axis);
  setText("m-max", num(s.metrics_max_error_m, 3, " m"));
  setText("m-mse", num(s.metrics_mse_m2, 4, " m²"));
  setText("m-range", num(s.metrics_range_m, 3, " m"));
  setText("schema", String(s.schema_version));
}

function plot(canvas, t, lines, yMinSpan) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth || 600, h = canvas.clientHeight || 220;
  if (canvas.width !== Math.round(w * dpr)) {
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
  }
  const g = canvas.getContext("2d");
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  g.fillStyle = "#161a20"; g.fillRect(0, 0, w, h);
  const L = 48, R = 10, T = 10, B = 24, pw = w - L - R, ph = h - T - B;
  const tEnd = t.length ? t[t.length - 1] : 0;
  const t0 = Math.max(0, tEnd - WINDOW_S), t1 = Math.max(t0 + WINDOW_S, tEnd);
  let lo = Infinity, hi = -Infinity;
  for (const ln of lines) {
    for (const v of ln.y) if (v !== null && isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  }
  if (!isFinite(lo)) { lo = 0; hi = yMinSpan; }
  lo = Math.min(lo, 0); if (hi - lo < yMinSpan) hi = lo + yMinSpan;
  const X = (x) => L + (x - t0) / (t1 - t0) * pw, Y = (y) => T + (1 - (y - lo) / (hi - lo)) * ph;
  g.strokeStyle = "#2c333d"; g.fillStyle = "#8899aa"; g.font = "11px system-ui, sans-serif"; g.lineWidth = 1;
  for (let i = 0; i <= 4; i++) {
    const y = lo + (hi - lo) * i / 4;
    g.beginPath(); g.moveTo(L, Y(y)); g.lineTo(L + pw, Y(y)); g.stroke();
    g.fillText(y.toFixed(2), 4, Y(y) + 4);
  }
  for (let s = Math.ceil(t0 / 5) * 5; s <= t1; s += 5) g.fillText(s.toFixed(0) + " s", X(s) - 8, h - 6);
  for (const ln of lines) {
    g.strokeStyle = ln.color; g.lineWidth = 1.6; g.beginPath();
    let pen = false;
    for (let i = 0; i < t.length; i++) {
      const v = ln.y[i];
      if (v === null || !isFinite(v)) { pen = false; continue; }  // a gap where the value is missing
      if (pen) g.lineTo(X(t[i]), Y(v)); else { g.moveTo(X(t[i]), Y(v)); pen = true; }
    }
    g.stroke();
  }
  const widths = lines.map((ln) => g.measureText(ln.label).width + 22);
  let lx = L + pw - widths.reduce((a, b) => a + b, 0) - 4;
  g.fillStyle = "rgba(22, 26, 32, 0.85)"; g.fillRect(lx - 4, T, L + pw - lx + 4, 18);
  lines.forEach((ln, i) => {
    g.fillStyle = ln.color; g.fillRect(lx, T + 8, 12, 3);
    g.fillText(ln.label, lx + 16, T + 13); lx += widths[i];
  });
}

function draw() {
  if (!dirty) return;
  dirty = false;
  plot($("plot-err"), series.t, [
    { y: series.err, color: "#4cc9f0", label: "|error|" },
    { y: series.along, color: "#f72585", label: "along gust axis" },
  ], 0.1);
  plot($("plot-wind"), series.t, [
    { y: series.raw, color: "#b5179e", label: "raw" },
    { y: series.wind, color: "#4cc9f0", label: "filtered" },
    { y: series.truth, color: "#90be6d", label: "true" },
  ], 1.0);
  drawCount += 1;
  setText("draw-count", String(drawCount));
}

function connect() {
  const proto = location.protocol === "https:" ? "wss://" : "ws://";
  const ws = new WebSocket(proto + location.host + "/api/stream");
  ws.onopen = () => setText("conn", "live", "ok");
  ws.onmessage = (ev) => {
    const s = JSON.parse(ev.data);
    msgCount += 1;
    setText("msg-count", String(msgCount));
    push(s); show(s);
  };
  ws.onclose = (ev) => {
    setText("conn", "disconnected" + (ev.reason ? " (" + ev.reason + ")" : "") + ", retrying", "bad");
    setTimeout(connect, 1000);
  };
}

fetch("/api/status").then((r) => r.json()).then((j) => {
  if (j.flight) setText("flight-info", Object.entries(j.flight).map(([k, v]) => k + ": " + v).join(" · "));
}).catch(() => {});
setInterval(draw, 100);
connect();
</script>
</body>
</html>
"""
