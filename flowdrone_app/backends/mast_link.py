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
times), so it survives the vehicle keying its wind; it is found again when the vehicle restarts
(its sequence or boot time goes back).
"""

from __future__ import annotations

import asyncio
import errno
import math
import re
import struct
from dataclasses import dataclass
from types import TracebackType
from typing import Self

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


def decode_packet(data: bytes) -> MastPacket:
    """Parse one datagram; :class:`MastLinkError` names what is wrong with a bad one."""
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
    mission = bool(flags & FLAG_MISSION_TIME)
    if mission and not math.isfinite(wind_t0):
        raise MastLinkError(f"MAST packet {seq}: mission time without the boot time of wind time 0")
    body = np.frombuffer(data, dtype=_F32, offset=HEADER_SIZE).astype(float)
    k = n * N_CHANNELS
    # no ADC gives an infinity: a sample that says so is not known (NaN, which the estimator flags)
    volts = body[:k].reshape(n, N_CHANNELS)
    volts[np.isinf(volts)] = np.nan
    wind = air = None
    if has_wind:
        wind = body[k : k + 3 * n].reshape(n, 3)
        k += 3 * n
    if has_air:
        air = body[k : k + 3 * n].reshape(n, 3)
    return MastPacket(
        seq=seq,
        t0_s=t0_s,
        volts=volts,
        lost_before=bool(flags & FLAG_LOST),
        mission_time=mission,
        wind_t0_boot_s=wind_t0,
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


@dataclass
class MastLinkStats:
    packets: int = 0
    samples: int = 0
    lost_packets: int = 0  # seq gaps
    late_packets: int = 0  # arrived after a later one (dropped)
    bad_packets: int = 0
    dropped_samples: int = 0  # the buffer overflowed between reads
    resyncs: int = 0
    last_error: str = ""


class _Receiver(asyncio.DatagramProtocol):
    def __init__(self, daq: UdpMastDaq) -> None:
        self.daq = daq

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.daq._on_datagram(data, self.daq.clock.now())

    def error_received(self, exc: Exception) -> None:
        self.daq.stats.last_error = f"{type(exc).__name__}: {exc}"


class UdpMastDaq:
    """``DaqSource`` of the MAST link: listens on ``udp://host:port`` and hands over every sample.

    ``read_new()`` returns everything received since the last call as one ``DaqBlock`` in mission time
    (``clock.now()`` at ``start()`` is 0; before ``start()``, 0 is when the link was opened), with
    ``overrun`` when samples were lost (a sequence gap, a bad datagram, the sender's LOST flag or a
    buffer overflow) and the true wind / relative air when the packets carried them. Never blocks.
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
    ) -> None:
        if sync_packets < 1:
            raise ValueError(f"sync_packets must be >= 1, got {sync_packets}")
        self.clock = clock
        self.host = host
        self.port = port
        self.sync_packets = sync_packets
        self.max_buffer_samples = max_buffer_samples
        self.stats = MastLinkStats()
        self._transport: asyncio.DatagramTransport | None = None
        self._t_mission0 = 0.0
        self._pending: list[MastPacket] = []
        self._pending_samples = 0
        self._pending_overrun = False
        self._next_seq: int | None = None
        self._last_boot_t = -math.inf
        self._offset_s: float | None = None  # app clock - vehicle boot time
        self._sync_seen = 0
        self._block_seq = 0

    @classmethod
    def from_url(cls, url: str, clock: Clock, **kwargs: int) -> UdpMastDaq:
        host, port = parse_mast_url(url)
        return cls(clock, host, port, **kwargs)

    @property
    def url(self) -> str:
        return f"udp://{self.host}:{self.port}"

    async def __aenter__(self) -> Self:
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Receiver(self), local_addr=(self.host, self.port)
            )
        except OSError as exc:
            why = "the port is in use" if exc.errno == errno.EADDRINUSE else exc.strerror or str(exc)
            raise MastLinkError(f"MAST link: cannot listen on udp://{self.host}:{self.port}: {why}") from None
        self._transport = transport  # type: ignore[assignment]
        self.port = transport.get_extra_info("sockname")[1]  # the real port when 0 was asked for
        self._t_mission0 = self.clock.now()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def start(self) -> None:
        """Mission time 0 is now; samples already buffered keep their (negative) times."""
        self._t_mission0 = self.clock.now()

    def _resync(self) -> None:
        self._offset_s = None
        self._sync_seen = 0
        self.stats.resyncs += 1

    def _on_datagram(self, data: bytes, arrival_s: float) -> None:
        try:
            pkt = decode_packet(data)
        except MastLinkError as exc:
            self.stats.bad_packets += 1
            self.stats.last_error = str(exc)
            self._pending_overrun = True
            return
        boot_t0 = pkt.boot_t0_s()
        if self._next_seq is not None and pkt.seq != self._next_seq:
            if pkt.seq > self._next_seq:
                self.stats.lost_packets += pkt.seq - self._next_seq
                self._pending_overrun = True
            elif boot_t0 < self._last_boot_t - 1.0:  # sequence and clock went back: a new vehicle run
                self._resync()
                self._pending_overrun = True
            else:  # a late or duplicated datagram: its place in the stream is already marked as lost
                self.stats.late_packets += 1
                return
        elif boot_t0 < self._last_boot_t - 1.0:
            self._resync()
        self._next_seq = (pkt.seq + 1) & 0xFFFFFFFF
        self._last_boot_t = boot_t0
        if pkt.lost_before:
            self._pending_overrun = True
        self.stats.packets += 1
        self.stats.samples += pkt.n
        if pkt.n == 0:
            return
        if self._sync_seen < self.sync_packets:
            offset = arrival_s - (boot_t0 + (pkt.n - 1) / SAMPLE_RATE_HZ)
            self._offset_s = offset if self._offset_s is None else min(self._offset_s, offset)
            self._sync_seen += 1
        self._pending.append(pkt)
        self._pending_samples += pkt.n
        while self._pending_samples > self.max_buffer_samples and len(self._pending) > 1:
            dropped = self._pending.pop(0)
            self._pending_samples -= dropped.n
            self.stats.dropped_samples += dropped.n
            self._pending_overrun = True

    async def read_new(self) -> DaqBlock:
        if self._transport is None:
            raise DaqError("UdpMastDaq used outside 'async with'")
        pkts, self._pending, self._pending_samples = self._pending, [], 0
        overrun, self._pending_overrun = self._pending_overrun, False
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
