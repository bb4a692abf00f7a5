"""The real-time vehicle's MAST: 1 kHz synthetic hot-wire voltages, sent to the app every 5 ms.

The voltages come from ``sim.daq.SimDaq`` itself, reading the real-time physics through a small view
with what it reads of a ``SimVehicle`` (``sync()`` and ``wind``): the same interpolation of the
vehicle's motion, the same ``-omega x r`` term at the mast height (0.15 m), the same synthetic MAST
(``SyntheticMast.unit(daq_rng, serial=1)``), so a seed gives the sensor the lockstep app would have.
Packets follow :mod:`flowdrone_app.backends.mast_link`; sample times are the vehicle's boot time until
the wind is keyed, then wind (mission) time, with a packet split at the key.
"""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable

import numpy as np

from flowdrone_app.backends.daq import DaqBlock
from flowdrone_app.backends.mast_link import MAX_SAMPLES, encode_packet
from flowdrone_app.core.types import VehicleState
from sim.daq import SimDaq
from sim.mavlink_link import LinkError
from sim.mavlink_wind import KeyedWind


class _PhysicsView:
    """What ``SimDaq`` reads of a vehicle: the state now (``sync()``) and the wind profile."""

    def __init__(self, state_fn: Callable[[], VehicleState], wind: KeyedWind) -> None:
        self._state_fn = state_fn
        self.wind = wind

    def sync(self) -> VehicleState:
        return self._state_fn()


class _Sender(asyncio.DatagramProtocol):
    def __init__(self, streamer: MastStreamer) -> None:
        self.streamer = streamer

    def error_received(self, exc: Exception) -> None:
        # the datagram before did not arrive (nobody listening, network down): say so in the next one
        self.streamer.send_errors += 1
        self.streamer._lost = True


class _BlockingTransport:
    """What :class:`MastStreamer` uses of an asyncio datagram transport, over a plain socket."""

    def __init__(self, streamer: MastStreamer, sock: socket.socket) -> None:
        self.streamer = streamer
        self.sock = sock

    def sendto(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:  # nobody listening (ICMP refused), or the buffer full: say so in the next one
            self.streamer.send_errors += 1
            self.streamer._lost = True

    def close(self) -> None:
        self.sock.close()


class MastStreamer:
    """Samples the MAST from the physics on each ``send()`` and sends the samples to ``host:port``."""

    def __init__(
        self,
        host: str,
        port: int,
        daq_rng: np.random.Generator,
        wind: KeyedWind,
        state_fn: Callable[[], VehicleState],
        *,
        truth: bool = True,
        mast_height_m: float = 0.15,
        bind: str = "127.0.0.1",
    ) -> None:
        self.host = host
        self.port = port
        self.bind = bind  # the sending socket's local address: sim-vehicle's --bind, loopback by default
        self.wind = wind
        self.truth = truth
        self.daq = SimDaq(_PhysicsView(state_fn, wind), daq_rng, mast_height_m=mast_height_m)  # type: ignore[arg-type]
        self.seq = 0
        self.samples_sent = 0
        self.send_errors = 0
        self._lost = False
        self._addr: tuple[str, int] | None = None
        self._transport: asyncio.DatagramTransport | None = None

    def _resolve(self) -> None:
        try:
            info = socket.getaddrinfo(self.host, self.port, socket.AF_INET, socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise LinkError(
                f"--mast-url udp://{self.host}:{self.port}: cannot resolve host: {exc.strerror}"
            ) from None
        self._addr = (info[0][4][0], self.port)

    async def open(self) -> None:
        self._resolve()
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(lambda: _Sender(self), local_addr=(self.bind, 0))
        self._transport = transport  # type: ignore[assignment]
        self.daq.start()

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def open_blocking(self) -> None:
        """:meth:`open` for a synchronous caller: a plain non-blocking UDP socket."""
        self._resolve()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((self.bind, 0))
        sock.setblocking(False)
        self._transport = _BlockingTransport(self, sock)  # type: ignore[assignment]
        self.daq.start()

    async def send(self) -> int:
        """Sample everything since the last call and send it; the number of samples sent."""
        return self.send_now()

    def send_now(self) -> int:
        """:meth:`send` for a synchronous caller (either transport)."""
        block = self.daq.read_new_now()
        if block.n == 0 or self._transport is None:
            return 0
        key = self.wind.key_s
        cut = int(np.searchsorted(block.t_s, key, side="left")) if key is not None else block.n
        for lo, hi in ((0, cut), (cut, block.n)):
            for start in range(lo, hi, MAX_SAMPLES):
                self._send_part(block, start, min(start + MAX_SAMPLES, hi), mission=start >= cut)
        return block.n

    def _send_part(self, block: DaqBlock, lo: int, hi: int, *, mission: bool) -> None:
        key = self.wind.key_s
        t0 = float(block.t_s[lo])
        packet = encode_packet(
            self.seq,
            t0 - key if mission and key is not None else t0,
            block.volts[lo:hi],
            lost_before=self._lost,
            mission_time=mission,
            wind_t0_boot_s=key if key is not None else float("nan"),
            truth_wind_enu_m_s=block.truth_wind_enu_m_s[lo:hi]
            if self.truth and block.truth_wind_enu_m_s is not None
            else None,
            truth_air_rel_flu_m_s=block.truth_air_rel_flu_m_s[lo:hi]
            if self.truth and block.truth_air_rel_flu_m_s is not None
            else None,
        )
        self._lost = False
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.samples_sent += hi - lo
        assert self._transport is not None and self._addr is not None
        self._transport.sendto(packet, self._addr)
