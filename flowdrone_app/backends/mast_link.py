"""The MAST side channel: hot-wire voltages from a (simulated) vehicle to the app over UDP.

MAVLink carries no hot-wire voltages, so the simulated PX4 vehicle (``sim.mavlink_vehicle``) samples
its synthetic MAST at 1 kHz and sends the samples here every 5 ms, one datagram each. This module is
the one definition of the wire format (:func:`encode_packet` / :func:`decode_packet`, pure) and the
app's receiver, :class:`UdpMastDaq`, a ``DaqSource``. The format, also in ``docs/MAST_LINK.md``::

    offset  size  type        field
    0       4     bytes       magic b"FDM1"
    4       1     uint8       version (1)
    5       1     uint8       flags: bit0 LOST    samples were lost before this packet (sender side)
                                     bit1 WIND    the true wind (ENU) of each sample follows the volts
                                     bit2 MISSION t0_s counts from wind time 0 (else from the vehicle's boot)
                                     bit3 AIR     the true relative air (body FLU) follows the wind
    6       4     uint32      seq: packet number, +1 per packet; a gap means packets were lost
    10      8     float64     t0_s: vehicle time of the first sample (s); sample k is at t0_s + k / 1000
    18      8     float64     wind_t0_boot_s: boot time of wind time 0 (NaN until the wind is keyed)
    26      2     uint16      n: samples in this packet
    28      20n   float32     volts, n rows of 5 channels
    ..      12n   float32     true wind ENU m/s, n rows of 3 (if WIND)
    ..      12n   float32     true relative air FLU m/s, n rows of 3 (if AIR)

All little-endian; the samples are on the vehicle's 1 kHz sample clock. The datagram is exactly as
long as the header says; anything else is a bad packet (:class:`MastLinkError`, a ``DaqError``).

Time stamping in :class:`UdpMastDaq`: the vehicle's sample clock is mapped onto the app's clock with
one fixed offset, not stamped from each datagram's arrival. The offset is the smallest
``arrival - vehicle time of the packet's last sample`` over the first ``sync_packets`` packets (the
packet that waited least in queues), then frozen. Arrival stamping would put every packet's batching
(5 ms) and scheduling jitter on its samples; the fixed offset keeps their exact 1 kHz spacing and
errs only by the least transit latency (well under 1 ms on loopback, a few ms over Wi-Fi), a constant
for the whole flight. The offset is kept in boot time (``wind_t0_boot_s`` converts mission-based
times), so it survives the vehicle keying its wind; it is found again when the link switches to a
new stream (a restarted vehicle).

Which datagrams are the stream (docs/MAST_LINK.md, "Resynchronization"): the format has no
authentication, so the receiver trusts a source address and a sequence, never a single packet. The
first decodable datagram establishes both; datagrams from elsewhere are counted and ignored while the
established source streams; a packet far off the sequence (modulo 2**32) or the sample clock is only a
candidate, and a candidate replaces the stream once ``confirm_packets`` packets continued it *and* the
stream has been silent ``silence_s``, so that no burst, however consistent, can displace a live stream.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import math
import re
import socket
import struct
from collections import OrderedDict
from dataclasses import dataclass
from types import TracebackType
from typing import Any, NamedTuple, Self

import numpy as np

from flowdrone_app.backends.daq import N_CHANNELS, SAMPLE_RATE_HZ, DaqBlock, DaqError
from flowdrone_app.core.clock import Clock

MAGIC = b"FDM1"
VERSION = 1
FLAG_LOST = 0x01
FLAG_TRUTH_WIND = 0x02
FLAG_MISSION_TIME = 0x04
FLAG_TRUTH_AIR = 0x08
_KNOWN_FLAGS = FLAG_LOST | FLAG_TRUTH_WIND | FLAG_MISSION_TIME | FLAG_TRUTH_AIR
HEADER = struct.Struct("<4sBBIddH")
HEADER_SIZE = HEADER.size  # 28
_F32 = np.dtype("<f4")
_MAX_DATAGRAM = 65507  # UDP over IPv4
MAX_SAMPLES = (_MAX_DATAGRAM - HEADER_SIZE) // (4 * (N_CHANNELS + 3 + 3))
SEND_PERIOD_S = 0.005
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 14600
DEFAULT_URL = f"udp://{DEFAULT_HOST}:{DEFAULT_PORT}"
_TIME_TOL_S = 0.5 / SAMPLE_RATE_HZ  # half a sample: a packet's first sample may be this much early
_RCVBUF_BYTES = 1 << 20
_DRAIN_MAX = 128  # datagrams taken per wake-up of the event loop (a flood must not starve the loop)
_CANDIDATE_GAP = 10  # lost packets a candidate may skip and still be continued


class MastLinkError(DaqError):
    """A bad MAST-link packet or address; the message says what is wrong."""


@dataclass(frozen=True, slots=True)
class MastPacket:
    """One decoded datagram. Arrays are float64; sample ``k`` was taken at ``t0_s + k / 1000``."""

    seq: int
    t0_s: float
    volts: np.ndarray  # (n, 5)
    lost_before: bool = False
    mission_time: bool = False
    wind_t0_boot_s: float = math.nan
    truth_wind_enu_m_s: np.ndarray | None = None  # (n, 3)
    truth_air_rel_flu_m_s: np.ndarray | None = None  # (n, 3)

    @property
    def n(self) -> int:
        return len(self.volts)

    def times_s(self) -> np.ndarray:
        """Vehicle time of each sample, in this packet's time base (mission or boot)."""
        return self.t0_s + np.arange(self.n) / SAMPLE_RATE_HZ

    def boot_t0_s(self) -> float:
        """The first sample's time since the vehicle's boot, whatever the packet's time base."""
        return self.t0_s + self.wind_t0_boot_s if self.mission_time else self.t0_s


def _rows(name: str, a: np.ndarray | None, n: int, width: int) -> np.ndarray | None:
    if a is None:
        return None
    arr = np.asarray(a, dtype=float)
    if arr.shape != (n, width):
        raise ValueError(f"{name} must have shape ({n}, {width}), got {arr.shape}")
    return arr


def encode_packet(
    seq: int,
    t0_s: float,
    volts: np.ndarray,
    *,
    lost_before: bool = False,
    mission_time: bool = False,
    wind_t0_boot_s: float = math.nan,
    truth_wind_enu_m_s: np.ndarray | None = None,
    truth_air_rel_flu_m_s: np.ndarray | None = None,
) -> bytes:
    """One datagram of the format above. Raises ``ValueError`` on shapes or values it cannot carry."""
    v = np.asarray(volts, dtype=float)
    if v.ndim != 2 or v.shape[1] != N_CHANNELS:
        raise ValueError(f"volts must have shape (n, {N_CHANNELS}), got {v.shape}")
    n = len(v)
    if n > MAX_SAMPLES:
        raise ValueError(f"{n} samples do not fit one datagram (at most {MAX_SAMPLES})")
    if not 0 <= seq <= 0xFFFFFFFF:
        raise ValueError(f"seq {seq} is not a uint32")
    if not math.isfinite(t0_s):
        raise ValueError(f"t0_s must be finite, got {t0_s}")
    if mission_time and not math.isfinite(wind_t0_boot_s):
        raise ValueError("mission_time packets must carry the boot time of wind time 0")
    wind = _rows("truth_wind_enu_m_s", truth_wind_enu_m_s, n, 3)
    air = _rows("truth_air_rel_flu_m_s", truth_air_rel_flu_m_s, n, 3)
    flags = (
        (FLAG_LOST if lost_before else 0)
        | (FLAG_TRUTH_WIND if wind is not None else 0)
        | (FLAG_MISSION_TIME if mission_time else 0)
        | (FLAG_TRUTH_AIR if air is not None else 0)
    )
    parts = [HEADER.pack(MAGIC, VERSION, flags, seq, t0_s, wind_t0_boot_s, n), v.astype(_F32).tobytes()]
    if wind is not None:
        parts.append(wind.astype(_F32).tobytes())
    if air is not None:
        parts.append(air.astype(_F32).tobytes())
    return b"".join(parts)


class PacketHeader(NamedTuple):
    """A datagram's header, checked against its length: what the receiver needs to place it."""

    seq: int
    t0_s: float
    wind_t0_boot_s: float
    n: int
    flags: int

    @property
    def boot_t0_s(self) -> float:
        """The first sample's time since the vehicle's boot, whatever the packet's time base."""
        return self.t0_s + self.wind_t0_boot_s if self.flags & FLAG_MISSION_TIME else self.t0_s


def decode_header(data: bytes) -> PacketHeader:
    """The header of one datagram, everything checked but the samples (:func:`decode_packet` reads
    them); :class:`MastLinkError` names what is wrong with a bad one."""
    if len(data) < HEADER_SIZE:
        raise MastLinkError(f"MAST packet truncated: {len(data)} bytes, the header alone is {HEADER_SIZE}")
    magic, version, flags, seq, t0_s, wind_t0, n = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MastLinkError(f"not a MAST packet: magic {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise MastLinkError(f"MAST packet version {version} is not supported (this receiver reads {VERSION})")
    if flags & ~_KNOWN_FLAGS:
        raise MastLinkError(f"MAST packet has unknown flags 0x{flags:02x}")
    has_wind, has_air = bool(flags & FLAG_TRUTH_WIND), bool(flags & FLAG_TRUTH_AIR)
    expected = HEADER_SIZE + 4 * n * (N_CHANNELS + 3 * has_wind + 3 * has_air)
    if len(data) != expected:
        what = "truncated" if len(data) < expected else "too long"
        raise MastLinkError(
            f"MAST packet {seq} {what}: {len(data)} bytes, its header ({n} samples, flags 0x{flags:02x}) "
            f"says {expected}"
        )
    if not math.isfinite(t0_s):
        raise MastLinkError(f"MAST packet {seq}: non-finite time {t0_s}")
    if flags & FLAG_MISSION_TIME and not math.isfinite(wind_t0):
        raise MastLinkError(f"MAST packet {seq}: mission time without the boot time of wind time 0")
    return PacketHeader(seq, t0_s, wind_t0, n, flags)


def decode_packet(data: bytes, header: PacketHeader | None = None) -> MastPacket:
    """Parse one datagram (its ``header`` when :func:`decode_header` already read it);
    :class:`MastLinkError` names what is wrong with a bad one."""
    h = decode_header(data) if header is None else header
    n, flags = h.n, h.flags
    body = np.frombuffer(data, dtype=_F32, offset=HEADER_SIZE).astype(float)
    k = n * N_CHANNELS
    # no ADC gives an infinity: a sample that says so is not known (NaN, which the estimator flags)
    volts = body[:k].reshape(n, N_CHANNELS)
    volts[np.isinf(volts)] = np.nan
    wind = air = None
    if flags & FLAG_TRUTH_WIND:
        wind = body[k : k + 3 * n].reshape(n, 3)
        k += 3 * n
    if flags & FLAG_TRUTH_AIR:
        air = body[k : k + 3 * n].reshape(n, 3)
    return MastPacket(
        seq=h.seq,
        t0_s=h.t0_s,
        volts=volts,
        lost_before=bool(flags & FLAG_LOST),
        mission_time=bool(flags & FLAG_MISSION_TIME),
        wind_t0_boot_s=h.wind_t0_boot_s,
        truth_wind_enu_m_s=wind,
        truth_air_rel_flu_m_s=air,
    )


_URL = re.compile(r"^udp://(?P<host>[^:/\s]+):(?P<port>\d+)$")


def parse_mast_url(url: str) -> tuple[str, int]:
    """``udp://HOST:PORT`` -> (host, port); :class:`MastLinkError` says what a bad one lacks."""
    m = _URL.match(url.strip())
    if m is None:
        raise MastLinkError(f"MAST link URL {url!r}: expected udp://HOST:PORT, e.g. {DEFAULT_URL}")
    port = int(m["port"])
    if not 0 <= port <= 65535:
        raise MastLinkError(f"MAST link URL {url!r}: port {port} is out of range 0..65535")
    return m["host"], port


SEQ_MODULUS = 1 << 32  # ``seq`` is a uint32: it wraps from 0xFFFFFFFF to 0


def seq_delta(seq: int, expected: int) -> int:
    """``seq - expected`` on the uint32 sequence circle, in ``[-2**31, 2**31)``: 0xFFFFFFFF is 1 behind 0."""
    half = SEQ_MODULUS >> 1
    return (seq - expected + half) % SEQ_MODULUS - half


@dataclass
class MastLinkStats:
    """The link's counters. Every datagram received lands in exactly one of the first six."""

    packets: int = 0  # taken into the stream (what the estimator may get)
    bad_packets: int = 0  # not a MAST packet: garbled, truncated, unknown magic, version or flags
    late_packets: int = 0  # a little behind the stream (late, duplicated, replayed): dropped
    rejected_jumps: int = 0  # far off the stream's sequence or time, held as candidates, never taken
    foreign_packets: int = 0  # from another source while the established one streams: ignored
    conflicts: int = 0  # a second, different packet with a sequence number already taken: forged
    samples: int = 0
    lost_packets: int = 0  # sequence gaps in the stream
    resyncs: int = 0  # switches to a confirmed new stream (a restarted sender, a new source)
    dropped_samples: int = 0  # the buffer overflowed between reads, or a conflict voided them
    last_error: str = ""
    source: str = ""  # the established sender, "host:port"

    def counters(self) -> dict[str, int]:
        """The counters under the names the flight log, the telemetry and the dashboard use."""
        return {
            "received": self.packets,
            "samples": self.samples,
            "bad": self.bad_packets,
            "late": self.late_packets,
            "lost": self.lost_packets,
            "rejected_jumps": self.rejected_jumps,
            "resyncs": self.resyncs,
            "foreign": self.foreign_packets,
            "conflicts": self.conflicts,
            "dropped_samples": self.dropped_samples,
        }


@dataclass(slots=True)
class _Candidate:
    """A stream the link may switch to: packets in sequence that the established stream does not
    explain. Only its place is kept (a few numbers), not its packets: a flood of one-off jumps fills the
    table cheaply and pushes out only the oldest."""

    addr: tuple[str, int]
    next_seq: int
    next_boot_t: float
    last_arrival_s: float
    continued: int = 0  # packets that continued it, after the first


_CandidateKey = tuple[tuple[str, int], int]  # (source address, the sequence number it expects next)


class UdpMastDaq:
    """``DaqSource`` of the MAST link: listens on ``udp://host:port`` and hands over every sample.

    ``read_new()`` returns everything received since the last call as one ``DaqBlock`` in mission time
    (``clock.now()`` at ``start()`` is 0; before ``start()``, 0 is when the link was opened), with
    ``overrun`` when samples were lost (a sequence gap, the sender's LOST flag, a buffer overflow, a
    switch to a new stream) or while two senders claim the same sequence numbers, and the true wind /
    relative air when the packets carried them. Never blocks.

    Resynchronization (docs/MAST_LINK.md): the first decodable packet establishes the source and the
    stream. A packet of that source is taken when it continues the stream: at most ``max_gap_packets``
    ahead of the expected sequence number (modulo 2**32), its samples not earlier than the stream's next
    one and not later than their arrival allows (``future_tol_s``). One up to ``late_window_packets``
    behind is late (dropped; a different packet under a number already taken is a conflict). Anything
    else, and any packet of another source once the established one has been silent ``silence_s``,
    becomes a candidate; a candidate continued by ``confirm_packets`` packets in sequence replaces the
    stream only once the stream has been silent ``silence_s``. Packets of another source while the
    established one streams are counted and ignored, before they are even decoded.
    """

    name = "mast-udp"

    def __init__(
        self,
        clock: Clock,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        sync_packets: int = 50,
        max_buffer_samples: int = 10_000,
        confirm_packets: int = 8,
        silence_s: float = 0.5,
        max_gap_packets: int = 100,
        late_window_packets: int = 100,
        future_tol_s: float = 0.25,
        max_candidates: int = 1024,
    ) -> None:
        if sync_packets < 1:
            raise ValueError(f"sync_packets must be >= 1, got {sync_packets}")
        if confirm_packets < 1 or max_gap_packets < 1 or late_window_packets < 1 or max_candidates < 1:
            raise ValueError(
                "confirm_packets, max_gap_packets, late_window_packets and max_candidates must be >= 1"
            )
        if not (silence_s > 0.0 and future_tol_s > 0.0):
            raise ValueError(f"silence_s and future_tol_s must be > 0, got {silence_s}, {future_tol_s}")
        self.clock = clock
        self.host = host
        self.port = port
        self.sync_packets = sync_packets
        self.max_buffer_samples = max_buffer_samples
        self.confirm_packets = confirm_packets
        self.silence_s = silence_s
        self.max_gap_packets = max_gap_packets
        self.late_window_packets = late_window_packets
        self.future_tol_s = future_tol_s
        self.max_candidates = max_candidates
        self.stats = MastLinkStats()
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._buf = bytearray(_MAX_DATAGRAM + 1)  # one more: an over-long datagram shows as one
        self._view = memoryview(self._buf)
        self._t_mission0 = 0.0
        self._pending: list[MastPacket] = []
        self._pending_samples = 0
        self._pending_overrun = False
        self._source: tuple[str, int] | None = None  # the established sender
        self._last_ok_s = -math.inf  # arrival of the stream's latest packet
        self._next_seq = 0
        self._next_boot_t = -math.inf  # boot time of the stream's next sample
        self._digests: dict[int, int] = {}  # seq -> hash of the datagram, the stream's latest packets
        self._candidates: OrderedDict[_CandidateKey, _Candidate] = OrderedDict()  # oldest first
        self._suspect_until_s = -math.inf  # a conflict holds the blocks invalid until then
        self._offset_s: float | None = None  # app clock - vehicle boot time
        self._least_delay_s = math.inf  # the smallest arrival - sample time in this time base
        self._sync_seen = 0
        self._block_seq = 0

    @classmethod
    def from_url(cls, url: str, clock: Clock, **kwargs: Any) -> UdpMastDaq:
        host, port = parse_mast_url(url)
        return cls(clock, host, port, **kwargs)

    @property
    def url(self) -> str:
        return f"udp://{self.host}:{self.port}"

    def link_counters(self) -> dict[str, int]:
        """The link's counters (:meth:`MastLinkStats.counters`): what the sensing pipeline reports."""
        return self.stats.counters()

    async def __aenter__(self) -> Self:
        loop = asyncio.get_running_loop()
        where = f"MAST link: cannot listen on udp://{self.host}:{self.port}"
        try:
            infos = await loop.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
        except OSError as exc:
            raise MastLinkError(f"{where}: cannot resolve the host ({exc.strerror or exc})") from None
        infos.sort(key=lambda info: info[0] != socket.AF_INET)  # IPv4 first, as the vehicle sends
        family, _, _, _, sockaddr = infos[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            with contextlib.suppress(OSError):  # room for bursts; the kernel may cap it
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
            sock.bind(sockaddr)
            loop.add_reader(sock.fileno(), self._drain)
        except OSError as exc:
            sock.close()
            why = "the port is in use" if exc.errno == errno.EADDRINUSE else exc.strerror or str(exc)
            raise MastLinkError(f"{where}: {why}") from None
        self._sock = sock
        self._loop = loop
        self.port = sock.getsockname()[1]  # the real port when 0 was asked for
        self._t_mission0 = self.clock.now()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._sock is not None:
            if self._loop is not None:
                self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None

    def start(self) -> None:
        """Mission time 0 is now; samples already buffered keep their (negative) times."""
        self._t_mission0 = self.clock.now()

    # --- receiving --------------------------------------------------------------------------------
    def _drain(self) -> None:
        """The socket is readable: take up to ``_DRAIN_MAX`` datagrams now (one wake-up of the event loop
        per datagram would cap a flood's rate far lower), each stamped with its own arrival. A datagram
        from another source while the established one streams is counted without even being copied."""
        sock, buf, view = self._sock, self._buf, self._view
        if sock is None:
            return
        now = self.clock.now
        for _ in range(_DRAIN_MAX):
            try:
                n, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. an ICMP error reported on the socket: not a datagram
                self.stats.last_error = f"{type(exc).__name__}: {exc}"
                return
            arrival_s = now()
            src = self._source
            if src is not None and addr != src and arrival_s - self._last_ok_s < self.silence_s:
                self.stats.foreign_packets += 1
                continue
            self._on_datagram(bytes(view[:n]), arrival_s, addr)

    def _on_datagram(self, data: bytes, arrival_s: float, addr: tuple[str, int]) -> None:
        """One datagram, placed by its header alone; only what is taken into the stream is decoded."""
        src = self._source
        alive = src is not None and arrival_s - self._last_ok_s < self.silence_s
        if alive and addr != src:  # cheapest first: a flood from elsewhere costs a comparison
            self.stats.foreign_packets += 1
            return
        try:
            h = decode_header(data)
        except MastLinkError as exc:
            self.stats.bad_packets += 1  # no overrun: a garbled packet of the stream shows as its gap
            self.stats.last_error = str(exc)
            return
        digest = hash(data)
        if src is None:  # the first stream is trusted on first use
            self._establish(addr)
            self._take(decode_packet(data, h), digest, arrival_s)
            return
        if addr == src:
            d = seq_delta(h.seq, self._next_seq)
            if d >= 0 and self._time_fits(h, arrival_s, d):
                self._take(decode_packet(data, h), digest, arrival_s)
                return
            if alive and -self.late_window_packets <= d < 0:
                self._behind(h.seq, digest, arrival_s)
                return
        self._offer(data, h, digest, arrival_s, addr)

    def _establish(self, addr: tuple[str, int]) -> None:
        self._source = addr
        self.stats.source = f"{addr[0]}:{addr[1]}"

    def _time_fits(self, h: PacketHeader, arrival_s: float, gap: int) -> bool:
        """The packet of ``h``, ``gap`` packets after the stream's next one, continues its clock: its
        samples are not before the stream's next sample, not later than their arrival allows under the
        least delay seen (``future_tol_s`` of slack: clock drift, jitter), and a gap beyond
        ``max_gap_packets`` is one the clock crossed too (every lost packet had a sample at least: the
        vehicle sends none empty)."""
        boot_t0 = h.boot_t0_s
        advance = boot_t0 - self._next_boot_t
        if advance < -_TIME_TOL_S:
            return False
        if gap > self.max_gap_packets and advance < gap / SAMPLE_RATE_HZ - _TIME_TOL_S:
            return False
        t_last = boot_t0 + max(h.n - 1, 0) / SAMPLE_RATE_HZ
        return arrival_s - t_last >= self._least_delay_s - self.future_tol_s

    def _take(self, pkt: MastPacket, digest: int, arrival_s: float) -> None:
        """Into the stream: ``pkt`` continues it (a gap before it is counted as lost)."""
        st = self.stats
        if st.packets:
            gap = seq_delta(pkt.seq, self._next_seq)
            if gap > 0:
                st.lost_packets += gap
                self._pending_overrun = True
        boot_t0 = pkt.boot_t0_s()
        self._next_seq = (pkt.seq + 1) % SEQ_MODULUS
        self._next_boot_t = boot_t0 + pkt.n / SAMPLE_RATE_HZ
        self._last_ok_s = arrival_s
        digests = self._digests
        digests[pkt.seq] = digest
        if len(digests) > self.late_window_packets:
            del digests[next(iter(digests))]
        if pkt.lost_before:
            self._pending_overrun = True
        st.packets += 1
        st.samples += pkt.n
        if pkt.n == 0:
            return
        delay = arrival_s - (boot_t0 + (pkt.n - 1) / SAMPLE_RATE_HZ)
        self._least_delay_s = min(self._least_delay_s, delay)
        if self._sync_seen < self.sync_packets:
            self._offset_s = delay if self._offset_s is None else min(self._offset_s, delay)
            self._sync_seen += 1
        self._pending.append(pkt)
        self._pending_samples += pkt.n
        while self._pending_samples > self.max_buffer_samples and len(self._pending) > 1:
            dropped = self._pending.pop(0)
            self._pending_samples -= dropped.n
            st.dropped_samples += dropped.n
            self._pending_overrun = True

    def _behind(self, seq: int, digest: int, arrival_s: float) -> None:
        """A packet a little behind the stream: a late or duplicated one (dropped: its place is already
        taken or counted as lost), or a different packet under a number already taken: a conflict."""
        seen = self._digests.get(seq)
        if seen is None or seen == digest:
            self.stats.late_packets += 1
            return
        # two different packets under one number from the established source: one of them is forged, and
        # nothing says which. What is not yet read is voided and the blocks flagged for silence_s.
        self.stats.conflicts += 1
        self.stats.last_error = (
            f"MAST packet {seq} arrived twice with different contents (a forged stream?): samples voided, "
            f"the link flagged for {self.silence_s:g} s"
        )
        self._void_pending()
        self._suspect_until_s = arrival_s + self.silence_s

    def _void_pending(self) -> None:
        self.stats.dropped_samples += self._pending_samples
        self._pending, self._pending_samples = [], 0
        self._pending_overrun = True

    def _offer(
        self, data: bytes, h: PacketHeader, digest: int, arrival_s: float, addr: tuple[str, int]
    ) -> None:
        """A packet the stream does not explain: it starts or continues a candidate; a candidate that
        ``confirm_packets`` packets continued becomes the stream once the stream is silent."""
        self.stats.rejected_jumps += 1
        cands = self._candidates
        boot_t0 = h.boot_t0_s
        cand = None
        for back in range(_CANDIDATE_GAP + 1):  # a candidate continues through a few lost packets
            cand = cands.pop((addr, (h.seq - back) % SEQ_MODULUS), None)
            if cand is not None:
                break
        if (
            cand is None
            or arrival_s - cand.last_arrival_s >= self.silence_s
            or boot_t0 < cand.next_boot_t - _TIME_TOL_S
        ):
            cand = _Candidate(addr, h.seq, boot_t0, arrival_s)
        else:
            cand.continued += 1
        cand.next_seq = (h.seq + 1) % SEQ_MODULUS
        cand.next_boot_t = boot_t0 + h.n / SAMPLE_RATE_HZ
        cand.last_arrival_s = arrival_s
        if cand.continued >= self.confirm_packets and arrival_s - self._last_ok_s >= self.silence_s:
            self._switch(cand, decode_packet(data, h), digest, arrival_s)
            return
        cands[(addr, cand.next_seq)] = cand  # the most recently continued last
        while len(cands) > self.max_candidates:
            cands.popitem(last=False)

    def _switch(self, cand: _Candidate, pkt: MastPacket, digest: int, arrival_s: float) -> None:
        """The stream is silent and ``cand`` confirmed by ``pkt``: it becomes the stream from ``pkt`` on
        (the packets that confirmed it stay counted as rejected), its clock found afresh."""
        self.stats.resyncs += 1
        self.stats.rejected_jumps -= 1
        self._candidates.clear()
        self._digests.clear()
        self._establish(cand.addr)
        # another sender, or another run of it: what is still unread of the old stream would be stamped
        # with the new offset, wrongly, and goes
        if self._pending:
            self._void_pending()
        self._pending_overrun = True
        self._offset_s = None
        self._sync_seen = 0
        self._least_delay_s = math.inf
        self._next_seq = pkt.seq
        self._take(pkt, digest, arrival_s)

    async def read_new(self) -> DaqBlock:
        if self._sock is None:
            raise DaqError("UdpMastDaq used outside 'async with'")
        pkts, self._pending, self._pending_samples = self._pending, [], 0
        overrun, self._pending_overrun = self._pending_overrun, False
        overrun = overrun or self.clock.now() < self._suspect_until_s
        seq = self._block_seq
        self._block_seq += 1
        if not pkts:
            return DaqBlock(seq=seq, t_s=np.zeros(0), volts=np.zeros((0, N_CHANNELS)), overrun=overrun)
        offset = self._offset_s if self._offset_s is not None else 0.0
        shift = offset - self._t_mission0
        t = np.concatenate([p.boot_t0_s() + np.arange(p.n) / SAMPLE_RATE_HZ for p in pkts]) + shift
        return DaqBlock(
            seq=seq,
            t_s=t,
            volts=np.concatenate([p.volts for p in pkts]),
            overrun=overrun,
            truth_air_rel_flu_m_s=_truth([p.truth_air_rel_flu_m_s for p in pkts], [p.n for p in pkts]),
            truth_wind_enu_m_s=_truth([p.truth_wind_enu_m_s for p in pkts], [p.n for p in pkts]),
        )


def _truth(parts: list[np.ndarray | None], sizes: list[int]) -> np.ndarray | None:
    """Per-sample truth of a block: None when no packet carried it, NaN rows where some did not."""
    if all(p is None for p in parts):
        return None
    return np.concatenate(
        [p if p is not None else np.full((n, 3), np.nan) for p, n in zip(parts, sizes, strict=True)]
    )
