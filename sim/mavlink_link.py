"""MAVLink over UDP for the simulated vehicle: link URLs and one asyncio datagram endpoint per link.

URLs (pymavlink's forms, with or without ``//``):

* ``udpout://HOST:PORT``: send to a ground station listening there (MAVSDK ``udpin://0.0.0.0:14540``
  listens to ``udpout://127.0.0.1:14540``, QGroundControl to ``udpout://127.0.0.1:14550``), from an
  ephemeral local port on which its replies come back. What PX4 SITL does.
* ``udpin://HOST:PORT``: listen there; answer whoever spoke last.

Frames are parsed with pymavlink's MAVLink 2 ``common`` dialect (imported as a module, not through
``mavutil``'s global dialect), each datagram as it arrives, stamped with ``time.monotonic()``.
"""

from __future__ import annotations

import asyncio
import errno
import re
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from flowdrone_app.config.loader import ConfigError
from sim.vehicle_cli import DEFAULT_URL

_URL = re.compile(r"^(?P<mode>udpin|udpout):(//)?(?P<host>[^:/\s]+):(?P<port>\d+)$")


class LinkError(ConfigError):
    """A MAVLink link that cannot be used (bad URL, unknown host, port in use); the message says which."""


@dataclass(frozen=True, slots=True)
class LinkUrl:
    mode: str  # "udpout" | "udpin"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}://{self.host}:{self.port}"


def parse_link_url(url: str) -> LinkUrl:
    """``udpout://HOST:PORT`` or ``udpin://HOST:PORT`` (``//`` optional); :class:`LinkError` otherwise."""
    m = _URL.match(url.strip())
    if m is None:
        raise LinkError(
            f"--url {url!r}: not a UDP MAVLink URL; use udpout://HOST:PORT to send to a ground station "
            f"listening there (MAVSDK's udpin://0.0.0.0:14540 listens to {DEFAULT_URL}), or "
            "udpin://HOST:PORT to listen and answer whoever speaks"
        )
    port = int(m["port"])
    if not 1 <= port <= 65535:
        raise LinkError(f"--url {url!r}: port {port} is out of range 1..65535")
    return LinkUrl(m["mode"], m["host"], port)


def _resolve(url: LinkUrl) -> tuple[str, int]:
    try:
        info = socket.getaddrinfo(url.host, url.port, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise LinkError(f"--url {url}: cannot resolve host {url.host!r}: {exc.strerror}") from None
    return info[0][4][0], url.port


MessageHandler = Callable[[mavlink2.MAVLink_message, float], None]


class MavlinkLink(asyncio.DatagramProtocol):
    """One UDP link: ``write()`` sends a packed frame; ``on_message(msg, arrival_s)`` gets each one in."""

    def __init__(self, url: LinkUrl, on_message: MessageHandler) -> None:
        self.url = url
        self.on_message = on_message
        self.peer: tuple[str, int] | None = None
        self.local_port = 0
        self.bytes_in = 0
        self.send_errors = 0
        self._transport: asyncio.DatagramTransport | None = None
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.url.mode == "udpout":
            self.peer = _resolve(self.url)
            local = ("0.0.0.0", 0)
        else:
            local = _resolve(self.url)
        try:
            transport, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=local)
        except OSError as exc:
            why = "the port is in use" if exc.errno == errno.EADDRINUSE else (exc.strerror or str(exc))
            raise LinkError(f"--url {self.url}: cannot listen on {local[0]}:{local[1]}: {why}") from None
        self._transport = transport  # type: ignore[assignment]
        self.local_port = transport.get_extra_info("sockname")[1]

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def write(self, frame: bytes) -> None:
        if self._transport is not None and self.peer is not None:
            self._transport.sendto(frame, self.peer)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        arrival_s = time.monotonic()
        self.bytes_in += len(data)
        if self.url.mode == "udpin":
            self.peer = addr
        for msg in self._parser.parse_buffer(data) or ():
            if msg.get_type() != "BAD_DATA":
                self.on_message(msg, arrival_s)

    def error_received(self, exc: Exception) -> None:
        self.send_errors += 1  # e.g. ECONNREFUSED while nobody listens at a udpout peer yet


class Fanout:
    """The file pymavlink's encoder writes to: every frame goes out on every link."""

    def __init__(self, links: list[MavlinkLink]) -> None:
        self.links = links

    def write(self, frame: bytes) -> None:
        for link in self.links:
            link.write(frame)
