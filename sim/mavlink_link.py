"""MAVLink over UDP for the simulated vehicle: link URLs, the bind address and one asyncio datagram
endpoint per link.

URLs (pymavlink's forms, with or without ``//``):

* ``udpout://HOST:PORT``: send to a ground station listening there (MAVSDK ``udpin://0.0.0.0:14540``
  listens to ``udpout://127.0.0.1:14540``, QGroundControl to ``udpout://127.0.0.1:14550``), from an
  ephemeral local port on the bind address, on which its replies come back. What PX4 SITL does.
* ``udpin://HOST:PORT``: listen there; answer whoever last sent a valid frame.

Every socket is bound to the bind address (``--bind``, default ``127.0.0.1``): by default nothing beyond
this machine can reach the vehicle. A ``udpin`` link listens on its own HOST, which must be loopback,
the bind address, or anything with ``--bind 0.0.0.0``; a ``udpout`` link to a host beyond loopback needs
a bind address that can reach it (:func:`check_bind`).

Each datagram is parsed on its own (:func:`parse_datagram`): MAVLink over UDP puts whole frames in a
datagram, so a bad frame (junk, a truncated frame, a bad CRC, an unknown message whose CRC cannot be
checked) costs only itself and never the datagrams after it. Frames are decoded with pymavlink's
MAVLink 2 ``common`` dialect (imported as a module, not through ``mavutil``'s global dialect), stamped
with ``time.monotonic()`` at the datagram's arrival; :class:`LinkStats` counts what was dropped.
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import re
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from flowdrone_app.config.loader import ConfigError
from sim.vehicle_cli import DEFAULT_BIND, DEFAULT_URL

_URL = re.compile(r"^(?P<mode>udpin|udpout):(//)?(?P<host>[^:/\s]+):(?P<port>\d+)$")
ANY_ADDRESS = "0.0.0.0"
_V1, _V2 = mavlink2.PROTOCOL_MARKER_V1, mavlink2.PROTOCOL_MARKER_V2
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_HEADER_LEN = {_V1: 6, _V2: 10}  # magic included
_CRC_LEN = 2
_SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN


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


def _resolve_host(host: str, what: str) -> str:
    try:
        info = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise LinkError(f"{what}: cannot resolve host {host!r} to an IPv4 address: {exc.strerror}") from None
    return str(info[0][4][0])


def _resolve(url: LinkUrl) -> tuple[str, int]:
    return _resolve_host(url.host, f"--url {url}"), url.port


def is_loopback(address: str) -> bool:
    return ipaddress.ip_address(address).is_loopback


def resolve_bind(bind: str) -> str:
    """``--bind HOST``: the IPv4 address every MAVLink socket binds to; :class:`LinkError` if it is none."""
    text = bind.strip()
    if not text:
        raise LinkError(f"--bind {bind!r}: expected an IPv4 address or host name, e.g. {DEFAULT_BIND}")
    try:
        addr = ipaddress.ip_address(text)
    except ValueError:
        if ":" in text:
            raise LinkError(f"--bind {bind!r}: IPv6 is not supported; give an IPv4 address") from None
        return _resolve_host(text, f"--bind {bind!r}")
    if addr.version != 4:
        raise LinkError(f"--bind {bind!r}: IPv6 is not supported; give an IPv4 address")
    if addr.is_multicast:
        raise LinkError(f"--bind {bind!r}: a multicast address is not a local address to bind to")
    return str(addr)


def check_bind(urls: Sequence[LinkUrl], bind: str) -> str:
    """The bind address, checked against the links (resolved); :class:`LinkError` names the conflict."""
    local = resolve_bind(bind)
    for url in urls:
        host, _ = _resolve(url)
        if url.mode == "udpin":
            if not (is_loopback(host) or local == ANY_ADDRESS or host == local):
                raise LinkError(
                    f"--url {url}: listens on {host}, beyond loopback and not the bind address {local}; "
                    f"to accept MAVLink from other hosts add --bind {host} (or --bind {ANY_ADDRESS})"
                )
        elif not is_loopback(host) and is_loopback(local):
            raise LinkError(
                f"--url {url}: {host} is beyond loopback, unreachable from --bind {local}; bind to an "
                f"address of the interface that reaches it, e.g. --bind {ANY_ADDRESS}"
            )
    return local


def exposure_warning(urls: Sequence[LinkUrl], bind: str) -> str | None:
    """What to warn about when the vehicle can be reached from beyond this machine; None if it cannot."""
    local = resolve_bind(bind)
    listening = [str(u) for u in urls if u.mode == "udpin" and not is_loopback(_resolve(u)[0])]
    if is_loopback(local) and not listening:
        return None
    where = "every interface" if local == ANY_ADDRESS else local
    return (
        f"MAVLink bound to {where} (--bind {bind})"
        + (f", listening at {', '.join(listening)}" if listening else "")
        + ": any host that can reach it can arm, take off and fly this vehicle (MAVLink has no "
        "authentication here); use it on a trusted network only"
    )


# --- parsing ---------------------------------------------------------------------------------------
@dataclass
class DatagramParse:
    """One datagram's frames: the messages decoded and what was dropped."""

    messages: list[mavlink2.MAVLink_message] = field(default_factory=list)
    bad_frames: int = 0  # frame starts that were not a valid frame (counted once per span they claimed)
    junk_bytes: int = 0  # bytes in no valid frame
    error: str = ""  # the last reason, for a log line


def parse_datagram(parser: mavlink2.MAVLink, data: bytes) -> DatagramParse:
    """Every whole, valid frame in ``data``; nothing is carried over to the next datagram.

    A frame starts at a MAVLink 1 or 2 magic byte; its length comes from its header. A start that is not
    a valid frame (too short for its header's length, unknown incompatibility flags, a bad CRC, an unknown
    message id whose CRC cannot be checked) is dropped and the scan resumes at the next byte, so a good
    frame that follows junk in the same datagram is still found.
    """
    out = DatagramParse()
    n = len(data)
    i = 0
    good = 0
    bad_until = 0  # a failed start inside the span of the last bad frame is not counted again
    while i < n:
        magic = data[i]
        if magic != _V1 and magic != _V2:
            nxt = [k for k in (data.find(b"\xfd", i), data.find(b"\xfe", i)) if k >= 0]
            i = min(nxt) if nxt else n
            continue
        length, why = _frame_length(data, i)
        msg = None
        if why is None:
            try:
                msg = parser.decode(bytearray(data[i : i + length]))
            except Exception as exc:  # MAVError: bad CRC, bad length; anything else is bad data too
                why = str(exc) or type(exc).__name__
            else:
                if isinstance(msg, mavlink2.MAVLink_unknown):
                    why, msg = f"{msg.get_type()}: an unknown message, its CRC cannot be checked", None
        if msg is not None:
            out.messages.append(msg)
            good += length
            i += length
            continue
        if i >= bad_until:
            out.bad_frames += 1
            out.error = why or "bad frame"
        bad_until = max(bad_until, i + max(length, 1))
        i += 1
    out.junk_bytes = n - good
    return out


def _frame_length(data: bytes, i: int) -> tuple[int, str | None]:
    """The length of the frame starting at ``data[i]`` (a magic byte), and why it cannot be one."""
    magic = data[i]
    header = _HEADER_LEN[magic]
    avail = len(data) - i
    if avail < 3:
        return avail, f"truncated header: {avail} bytes"
    length = header + data[i + 1] + _CRC_LEN
    if magic == _V2:
        flags = data[i + 2]
        if flags & ~_SIGNED:
            return length, f"unknown incompatibility flags 0x{flags:02x}"
        if flags & _SIGNED:
            length += _SIGNATURE_LEN
    if avail < length:
        return length, f"truncated frame: {avail} of {length} bytes"
    return length, None


# --- the link --------------------------------------------------------------------------------------
MessageHandler = Callable[[mavlink2.MAVLink_message, float], None]


@dataclass
class LinkStats:
    """What arrived on a link and what of it was dropped."""

    datagrams: int = 0
    bytes_in: int = 0
    frames: int = 0  # valid frames handed on
    bad_datagrams: int = 0  # datagrams with anything but valid frames in them
    bad_frames: int = 0
    junk_bytes: int = 0
    last_error: str = ""


class MavlinkLink(asyncio.DatagramProtocol):
    """One UDP link: ``write()`` sends a packed frame; ``on_message(msg, arrival_s)`` gets each one in.

    ``on_bad(text)`` hears of the first bad datagram (then only :attr:`stats` counts them)."""

    def __init__(
        self,
        url: LinkUrl,
        on_message: MessageHandler,
        bind: str = DEFAULT_BIND,
        on_bad: Callable[[str], None] | None = None,
    ) -> None:
        self.url = url
        self.on_message = on_message
        self.bind = bind
        self.on_bad = on_bad
        self.peer: tuple[str, int] | None = None
        self.local_port = 0
        self.send_errors = 0
        self.stats = LinkStats()
        self._transport: asyncio.DatagramTransport | None = None
        self._parser = mavlink2.MAVLink(None)

    @property
    def bytes_in(self) -> int:
        return self.stats.bytes_in

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        if self.url.mode == "udpout":
            self.peer = _resolve(self.url)
            local = (resolve_bind(self.bind), 0)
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
        s = self.stats
        s.datagrams += 1
        s.bytes_in += len(data)
        parsed = parse_datagram(self._parser, data)
        s.frames += len(parsed.messages)
        if parsed.junk_bytes:
            s.bad_datagrams += 1
            s.bad_frames += parsed.bad_frames
            s.junk_bytes += parsed.junk_bytes
            s.last_error = parsed.error or f"{parsed.junk_bytes} bytes outside any frame"
            if s.bad_datagrams == 1 and self.on_bad is not None:
                self.on_bad(
                    f"link {self.url}: dropped a bad datagram from {addr[0]}:{addr[1]} ({len(data)} bytes: "
                    f"{s.last_error}); each datagram is parsed on its own, so only it is lost"
                )
        if self.url.mode == "udpin" and parsed.messages:
            self.peer = addr  # answer whoever last sent a valid frame (junk does not redirect replies)
        for msg in parsed.messages:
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
