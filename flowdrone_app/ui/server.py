"""Live telemetry over HTTP, read-only: nothing served here can change the flight.

* ``GET /`` a self-contained page (inline JS, no CDN) with live canvas plots of the position error and
  the wind speed (raw, filtered, true) and the operator's key numbers, fed by the WebSocket;
* ``GET /api/status`` the latest snapshot (``TelemetrySnapshot.as_dict()``) with the schema version,
  the flight's description, the hub's counters and ``exposure`` (bound beyond loopback, where, the
  warning); 503 with the reason before the first snapshot;
* ``GET /api/stream`` a WebSocket that sends every published snapshot as JSON (40 Hz with the
  default loop), or the newest at most ``stream_rate_hz`` times a second (>= 20 Hz) when throttled.
  Its messages are ``as_dict(history=False)``: without the ``hist_*`` sparkline buffers, which a
  streaming client keeps itself (a third of the encoding time and of the link's bandwidth).

Only GET (and HEAD) routes exist; any other method gets 405. A client that goes away mid-stream
costs its subscription and nothing else: the send loop ends quietly, the subscriber is removed, the
hub and the control loop never see it. Build the app with :func:`make_app` (tests use it with the
``aiohttp_client`` fixture); :func:`serve` runs it on a TCP port for the length of an ``async with``.

Who may ask (every route, checked before the handler runs, so a WebSocket is refused before the
upgrade):

* **Host** must name this server, or the request gets 421 with a plain-text reason: a web page that
  DNS-rebinds its own name (``evil.example``) onto this address still sends ``Host: evil.example:PORT``.
  The port must be the one the connection arrived on (no port: 80). Accepted names: the address the
  connection arrived on and the one bound (``0.0.0.0`` included); when that is loopback, ``localhost``
  and every loopback literal (``127.0.0.1``, ``[::1]``) alike; when bound beyond loopback (``0.0.0.0``,
  ``::`` or an interface's address), also this machine's host name (short, ``NAME.local``, the FQDN);
  a name given to ``--serve`` itself; and the ``HOST:PORT`` of every allowed origin (how a page opened
  under a DNS name or through a port forward is allowed). A missing or repeated Host is refused too.
* **Origin**, when present, must be this server's own (``http``/``https`` and a HOST:PORT that passes
  the Host check above) or one allowed with ``--allow-origin URL`` (``allowed_origins``); otherwise 403
  before anything is sent. Browsers send Origin with every WebSocket handshake and cross-origin fetch,
  so this is what stops a page on another origin from reading the stream; ``null`` (a sandboxed frame,
  a ``file:`` page) is refused.
* **No Origin** is allowed, with the right Host: that is a client that is not a browser page (curl,
  websocat, a script). Such a client is not held by the browser's same-origin rules, and could send any
  Origin it liked, so refusing it would protect nothing; what protects the telemetry from other machines
  is binding loopback (the default). Bound beyond loopback, :func:`serve` says so on stderr (and the page
  shows it, from ``/api/status``'s ``exposure``): anyone on that network can read the telemetry.

Every response carries ``X-Content-Type-Options: nosniff``, ``X-Frame-Options: DENY``, ``Referrer-Policy:
no-referrer``, ``Cross-Origin-Resource-Policy: same-origin`` and a Content-Security-Policy that loads
nothing and may not be framed (``frame-ancestors 'none'``); the page's own lets its inline script and style
run (by their SHA-256) and connect only to itself (``connect-src 'self'``). No CORS header is ever sent.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import ipaddress
import json
import logging
import re
import socket
import sys
from collections.abc import AsyncIterator, Iterable, Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSCloseCode, WSMsgType, web

from flowdrone_app.core.telemetry_snapshot import SCHEMA_VERSION
from flowdrone_app.runtime.telemetry_hub import Subscription, TelemetryHub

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


# --- who may ask: Host and Origin ---------------------------------------------------------------
_IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address
_NAME_RE = re.compile(r"[a-z0-9_]([a-z0-9_.-]*[a-z0-9_])?")
_DEFAULT_PORTS = {"http": 80, "https": 443}


def _ip(text: str) -> _IPAddress | None:
    """An IP literal (IPv4-mapped IPv6 as its IPv4, a zone dropped), or None for a name."""
    try:
        ip = ipaddress.ip_address(text.split("%", 1)[0])
    except ValueError:
        return None
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return ip.ipv4_mapped
    return ip


def _split_authority(text: str, default_port: int = 80) -> tuple[str, int] | None:
    """``host[:port]`` or ``[v6][:port]`` -> (host in lower case, without brackets; port), or None."""
    text = text.strip().lower()
    if text.startswith("["):
        host, sep, rest = text[1:].partition("]")
        if not sep or _ip(host) is None or (rest and not rest.startswith(":")):
            return None
        port_text = rest[1:] if rest else None
    else:
        host, sep, port_text = text.partition(":")
        port_text = port_text if sep else None
        if not (_NAME_RE.fullmatch(host) or _ip(host) is not None) or ":" in (port_text or ""):
            return None
    if port_text is None:
        return host, default_port
    if not (port_text.isdigit() and len(port_text) <= 5 and int(port_text) <= 65535):
        return None
    return host, int(port_text)


def parse_origin(value: str) -> str:
    """An origin, ``http[s]://HOST[:PORT]`` (a trailing ``/`` allowed), in its normalized form:
    lower case, the scheme's default port left out. A ValueError names the value and what is wrong."""
    text = value.strip()
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"{value!r}: not a URL ({exc})") from None
    scheme = parts.scheme.lower()
    if scheme not in _DEFAULT_PORTS:
        raise ValueError(f"{value!r}: the scheme must be http or https (an origin: http[s]://HOST[:PORT])")
    if not parts.hostname or parts.username is not None or parts.password is not None:
        raise ValueError(f"{value!r}: expected http[s]://HOST[:PORT], with a host and nothing else")
    if parts.path not in ("", "/") or parts.query or parts.fragment or text.endswith(("?", "#")):
        raise ValueError(f"{value!r}: an origin has no path, query or fragment (http[s]://HOST[:PORT])")
    if port == 0:
        raise ValueError(f"{value!r}: port 0 is no origin's port")
    host = parts.hostname.lower()
    if _split_authority(f"[{host}]" if ":" in host else host) is None:
        raise ValueError(f"{value!r}: {host!r} is not a host name or an IP address")
    shown = f"[{host}]" if ":" in host else host
    if port is not None and port != _DEFAULT_PORTS[scheme]:
        shown = f"{shown}:{port}"
    return f"{scheme}://{shown}"


def _show(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class _Guard:
    """What this server answers to (the module docstring has the rules) and what it refused."""

    def __init__(self, allowed_origins: Iterable[str] = ()) -> None:
        self.allowed_origins = frozenset(parse_origin(o) for o in allowed_origins)
        self.origin_authorities: frozenset[tuple[str, int]] = frozenset(
            a for o in self.allowed_origins if (a := self._origin_authority(o)) is not None
        )
        self.names: set[str] = set()  # host names accepted on the bound port (a --serve name, this machine's)
        self.bound_ips: set[_IPAddress] = set()  # what serve() bound (0.0.0.0 and :: included)
        self.beyond_loopback = False
        self.bound: list[str] = []
        self.warning: str | None = None
        self.refused = {"host": 0, "origin": 0}

    @staticmethod
    def _origin_authority(origin: str) -> tuple[str, int] | None:
        scheme, _, rest = origin.partition("://")
        return _split_authority(rest, _DEFAULT_PORTS.get(scheme, 80))

    def host_ok(
        self, host: str, port: int, local: tuple[_IPAddress, int], *, allowed_origins: bool = True
    ) -> bool:
        """Does ``host:port`` name this server, on a connection that arrived at ``local``? With
        ``allowed_origins``, the HOST:PORT of an allowed origin does too."""
        if allowed_origins and (host, port) in self.origin_authorities:
            return True
        local_ip, local_port = local
        if port != local_port:
            return False
        ip = _ip(host)
        if ip is None:
            return host in self.names or (host == "localhost" and local_ip.is_loopback)
        return ip == local_ip or ip in self.bound_ips or (ip.is_loopback and local_ip.is_loopback)

    def origin_ok(self, origin: str, local: tuple[_IPAddress, int]) -> bool:
        try:
            normalized = parse_origin(origin)
        except ValueError:  # "null", garbage
            return False
        if normalized in self.allowed_origins:
            return True
        authority = self._origin_authority(normalized)  # the server's own origin, any of its names
        return authority is not None and self.host_ok(*authority, local, allowed_origins=False)

    def refusal(self, request: web.Request) -> web.Response | None:
        """None when ``request`` may be served, else the 421 or 403 response that refuses it."""
        sockname = request.transport.get_extra_info("sockname") if request.transport else None
        local_ip = _ip(str(sockname[0])) if isinstance(sockname, tuple) and sockname else None
        hosts = request.headers.getall("Host", [])
        if local_ip is None or len(hosts) != 1:
            self.refused["host"] += 1
            return _refuse(421, "Misdirected Request", "a request needs exactly one Host header naming it.")
        local = (local_ip, int(sockname[1]))
        authority = _split_authority(hosts[0])
        if authority is None or not self.host_ok(*authority, local):
            self.refused["host"] += 1
            return _refuse(
                421,
                "Misdirected Request",
                f"this server does not answer to Host {hosts[0][:100]!r}; it answers to its own address "
                f"({self._local_names(local)}). Other names are refused so that a web page cannot "
                "reach it through DNS rebinding.",
            )
        origins = request.headers.getall("Origin", [])
        if len(origins) > 1:  # which would a browser have sent? Neither is trusted
            self.refused["origin"] += 1
            return _refuse(403, "Forbidden", "a request has at most one Origin header.")
        origin = origins[0] if origins else None
        if origin is not None and not self.origin_ok(origin, local):
            self.refused["origin"] += 1
            allowed = f" or {', '.join(sorted(self.allowed_origins))}" if self.allowed_origins else ""
            return _refuse(
                403,
                "Forbidden",
                f"a page from origin {origin[:100]!r} may not read this telemetry; only this server's own "
                f"pages{allowed} may (the operator allows another with --allow-origin URL).",
            )
        return None

    def _local_names(self, local: tuple[_IPAddress, int]) -> str:
        ip, port = local
        names = [_show(str(ip), port)]
        if ip.is_loopback:
            names.append(f"localhost:{port}")
        names += [_show(n, port) for n in sorted(self.names)]
        return ", ".join(dict.fromkeys(names))

    def exposure(self) -> dict[str, Any]:
        return {"beyond_loopback": self.beyond_loopback, "bound": list(self.bound), "warning": self.warning}


GUARD_KEY = web.AppKey("flowdrone_guard", _Guard)


def _refuse(status: int, reason: str, text: str) -> web.Response:
    return web.Response(
        status=status,
        text=f"{status} {reason}: {text}\n",
        content_type="text/plain",
        headers={"Cache-Control": "no-store"},
    )


@web.middleware
async def _guard_middleware(request: web.Request, handler: Any) -> web.StreamResponse:
    refusal = request.app[GUARD_KEY].refusal(request)
    if refusal is not None:
        return refusal
    return await handler(request)


BASE_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Resource-Policy": "same-origin",
}


async def _security_headers(request: web.Request, response: web.StreamResponse) -> None:
    for key, value in BASE_HEADERS.items():
        response.headers.setdefault(key, value)


# --- handlers -----------------------------------------------------------------------------------
async def _index(request: web.Request) -> web.Response:
    return web.Response(
        text=INDEX_HTML,
        content_type="text/html",
        headers={"Cache-Control": "no-store", "Content-Security-Policy": PAGE_CSP},
    )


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
        "exposure": app[GUARD_KEY].exposure(),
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
    except (ConnectionError, OSError, ValueError) as exc:  # a client reset mid-frame, a bad frame
        app[STATS_KEY]["send_errors"] += 1
        log.debug("telemetry stream from a client broke off: %s: %s", type(exc).__name__, exc)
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
    hub: TelemetryHub,
    flight_info: Mapping[str, Any] | None = None,
    *,
    stream_rate_hz: float | None = None,
    allowed_origins: Iterable[str] = (),
) -> web.Application:
    """The read-only telemetry app over ``hub``.

    ``flight_info``: what the page and ``/api/status`` say about the flight (mission, controller,
    backend, seed, log path...); anything not JSON becomes its ``str``. ``stream_rate_hz``: None
    sends every snapshot; a number (>= 20) sends the newest at most that often. ``allowed_origins``:
    origins (``http[s]://HOST[:PORT]``) whose pages may read it besides its own (ValueError on a bad one).
    """
    if stream_rate_hz is not None and not stream_rate_hz >= STREAM_MIN_HZ:
        raise ValueError(
            f"stream_rate_hz must be >= {STREAM_MIN_HZ:g} Hz (or None: every snapshot), got {stream_rate_hz}"
        )
    app = web.Application(middlewares=[_guard_middleware])
    app.on_response_prepare.append(_security_headers)
    app[HUB_KEY] = hub
    app[INFO_KEY] = json.loads(json.dumps(dict(flight_info or {}), default=str))
    app[SOCKETS_KEY] = set()
    app[PERIOD_KEY] = 0.0 if stream_rate_hz is None else 1.0 / stream_rate_hz
    app[STATS_KEY] = {"clients": 0, "messages": 0, "send_errors": 0}
    app[GUARD_KEY] = _Guard(allowed_origins)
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
    allowed_origins: Iterable[str] = (),
    shutdown_timeout_s: float = 2.0,
) -> AsyncIterator[TelemetryServer]:
    """Serve ``hub`` on ``host:port`` for the body of the ``async with``; yields the bound address.

    Binding fails at once (OSError: port in use, bad address) before anything flies, if entered first.
    ``allowed_origins``: as :func:`make_app`'s (``--allow-origin``, through ``app.TelemetryOptions``).
    Bound beyond loopback, it warns on stderr that anyone on the network can read
    the telemetry, and the page and ``/api/status`` say so too.
    """
    app = make_app(hub, flight_info, stream_rate_hz=stream_rate_hz, allowed_origins=allowed_origins)
    runner = web.AppRunner(app, handle_signals=False, access_log=None, shutdown_timeout=shutdown_timeout_s)
    await runner.setup()
    try:
        site = web.TCPSite(runner, host, port)
        await site.start()
        bound = runner.addresses[0]
        server = TelemetryServer(host=host, port=int(bound[1]), app=app)
        await _note_binding(app[GUARD_KEY], host, server.port, runner.addresses)
        yield server
    finally:
        await runner.cleanup()


async def _note_binding(guard: _Guard, host: str, port: int, addresses: list[Any]) -> None:
    """Tell the guard what was bound and, beyond loopback, this machine's names; warn on stderr then."""
    ips = {ip for a in addresses if isinstance(a, tuple) and (ip := _ip(str(a[0]))) is not None}
    guard.bound_ips = ips
    guard.bound = sorted({_show(str(ip), port) for ip in ips})
    if host and _ip(host) is None:  # --serve NAME:PORT answers to NAME
        guard.names.add(host.lower())
    guard.beyond_loopback = any(not ip.is_loopback for ip in ips)
    if not guard.beyond_loopback:
        return
    guard.names |= _machine_names()
    wildcard = any(ip.is_unspecified for ip in ips)
    where = "every interface of this machine" if wildcard else ", ".join(guard.bound)
    short = socket.gethostname().split(".")[0].lower() or "THIS-MACHINE"
    guard.warning = (
        f"WARNING: live telemetry is served beyond loopback ({where}, port {port}): anyone on that "
        "network can read it (the vehicle's position, the wind, the flight's state), with no password "
        "and no encryption. Serve on 127.0.0.1 (the default) to keep it on this machine. "
        f"Open it as http://{short}:{port}/ or http://ADDRESS:{port}/ (this machine's address)."
    )
    print(f"flowdrone: {guard.warning}", file=sys.stderr, flush=True)
    with contextlib.suppress(Exception):  # a resolver lookup: at most a second, and only now
        loop = asyncio.get_running_loop()
        fqdn = await asyncio.wait_for(loop.run_in_executor(None, socket.getfqdn), 1.0)
        guard.names |= _machine_names(fqdn)


def _machine_names(*more: str) -> set[str]:
    """This machine's host name as given, short and ``.local`` (mDNS), and ``more`` (its FQDN)."""
    names: set[str] = set(more)
    name = socket.gethostname()
    if name:
        short = name.split(".")[0]
        names |= {name, short, f"{short}.local"}
    names = {n.lower().rstrip(".") for n in names}
    return {n for n in names if n and _split_authority(n) is not None}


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
  #exposed { display: none; margin: .6em 1em; padding: .5em 1em; background: #ffca3a; color: #111;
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
<div id="exposed"></div>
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
      <dt>MAST link</dt><dd id="mast-link">—</dd>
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
  const ml = s.daq_link;  // the MAST link's counters (docs/MAST_LINK.md); absent without a network DAQ
  if (ml) {
    const odd = ml.conflicts || ml.foreign || ml.rejected_jumps || ml.resyncs;
    setText("mast-link", ml.received + " packets; lost " + ml.lost + ", late " + ml.late + ", bad " + ml.bad +
            ", jumps " + ml.rejected_jumps + ", resyncs " + ml.resyncs + ", foreign " + ml.foreign +
            ", conflicts " + ml.conflicts, odd ? "warn" : "ok");
  } else setText("mast-link", "n/a: no network DAQ", "na");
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
  if (j.exposure && j.exposure.warning) {
    setText("exposed", j.exposure.warning);
    $("exposed").style.display = "block";
  }
}).catch(() => {});
setInterval(draw, 100);
connect();
</script>
</body>
</html>
"""


def _inline_hash(tag: str) -> str:
    """The CSP source of the page's one inline ``<tag>``: its SHA-256, as browsers compute it."""
    found = re.findall(rf"<{tag}>(.*?)</{tag}>", INDEX_HTML, flags=re.DOTALL)
    if len(found) != 1:
        raise RuntimeError(f"the page must have exactly one inline <{tag}>, has {len(found)}")
    return "'sha256-" + base64.b64encode(hashlib.sha256(found[0].encode()).digest()).decode() + "'"


PAGE_CSP = (
    f"default-src 'none'; script-src {_inline_hash('script')}; style-src {_inline_hash('style')}; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
