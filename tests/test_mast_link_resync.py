"""The MAST link under faults and attacks (issue 15, part 2): ``UdpMastDaq`` on real UDP sockets over
loopback, against forged, replayed and garbled datagrams, a restarted sender and the sequence's wrap.

Most tests stamp arrivals with a clock they set (:class:`ManualClock`), advanced in step with the
vehicle's sample clock (5 ms a packet), and hand each datagram over before the next (:func:`deliver`),
so that what happens is decided by the datagrams, not by the machine's load. Every real sample carries
its own number in channel 0 and 1.0 in the others; a forged one carries -5.0: a block shows at a glance
whether anything but the real stream reached the estimator.
"""

from __future__ import annotations

import asyncio
import io
import json
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from flowdrone_app.backends.daq import DaqBlock
from flowdrone_app.backends.mast_link import (
    HEADER,
    MAGIC,
    VERSION,
    UdpMastDaq,
    encode_packet,
    seq_delta,
)
from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.px4_control import Px4Output
from flowdrone_app.core.telemetry_snapshot import SCHEMA_VERSION, LinkCounters
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState
from flowdrone_app.runtime.clock import WallClock
from flowdrone_app.runtime.flight_log import FlightLog
from flowdrone_app.runtime.sensing import SensingPipeline, SensingStats
from flowdrone_app.runtime.snapshot_builder import SnapshotBuilder
from flowdrone_app.sensing.estimator import WindEstimator
from flowdrone_app.ui.dashboard import render

REAL, FORGED = 1.0, -5.0
N = 5  # samples a packet, as the vehicle sends them (every 5 ms)
TRANSIT_S = 0.001


class ManualClock:
    """The app's clock, set by the test: arrivals are stamped with ``t``."""

    virtual = False

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)


def handled(daq: UdpMastDaq) -> int:
    """Datagrams the receiver has dealt with: each lands in exactly one of these counters."""
    s = daq.stats
    return s.packets + s.bad_packets + s.late_packets + s.rejected_jumps + s.foreign_packets + s.conflicts


async def deliver(daq: UdpMastDaq, sock: socket.socket, *datagrams: bytes) -> None:
    """Send ``datagrams`` to ``daq`` from ``sock`` and wait until it has dealt with every one."""
    want = handled(daq) + len(datagrams)
    for data in datagrams:
        sock.sendto(data, ("127.0.0.1", daq.port))
    deadline = time.monotonic() + 5.0
    while handled(daq) < want:
        assert time.monotonic() < deadline, f"datagrams not received: {daq.stats}"
        await asyncio.sleep(0)


class Stream:
    """A MAST sender on a socket of its own (or a given one: the same source address)."""

    def __init__(self, seq: int = 0, k: int = 0, mark: float = REAL, sock: socket.socket | None = None):
        self.seq = seq
        self.k = k  # the next sample's number; sample k is at k / 1000 s of the vehicle's boot time
        self.mark = mark
        self.sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if sock is None:
            self.sock.bind(("127.0.0.1", 0))

    def packet(self, n: int = N) -> bytes:
        volts = np.full((n, 5), self.mark)
        volts[:, 0] = np.arange(self.k, self.k + n)
        data = encode_packet(self.seq, self.k / 1000, volts)
        self.seq = (self.seq + 1) % (1 << 32)
        self.k += n
        return data

    @property
    def t_s(self) -> float:
        """When the packet just made arrives: its last sample's time plus the transit."""
        return (self.k - 1) / 1000 + TRANSIT_S

    def close(self) -> None:
        self.sock.close()


class Reader:
    """What the control loop got: every block, read as the loop reads (every 25 ms)."""

    def __init__(self, daq: UdpMastDaq) -> None:
        self.daq = daq
        self.blocks: list[DaqBlock] = []

    async def read(self) -> DaqBlock:
        block = await self.daq.read_new()
        self.blocks.append(block)
        return block

    def volts(self, valid_only: bool = False) -> np.ndarray:
        rows = [b.volts for b in self.blocks if not (valid_only and b.overrun)]
        return np.concatenate(rows) if rows else np.zeros((0, 5))

    @property
    def overruns(self) -> int:
        return sum(b.overrun for b in self.blocks)


def run(coro_fn, **daq_kw):
    """Run ``coro_fn(daq, clock)`` against a ``UdpMastDaq`` on a free loopback port."""

    async def main():
        clock = ManualClock()
        async with UdpMastDaq(clock, "127.0.0.1", 0, **daq_kw) as daq:
            daq.start()
            return await coro_fn(daq, clock)

    return asyncio.run(main())


async def stream_for(daq, clock, reader, real: Stream, packets: int, between=None) -> None:
    """``packets`` real packets, 5 ms apart; ``between(i)`` gives datagrams (and their socket) that
    arrive after packet i; a read every 5 packets."""
    for i in range(packets):
        data = real.packet()
        clock.t = real.t_s
        await deliver(daq, real.sock, data)
        if between is not None:
            for sock, extra in between(i):
                await deliver(daq, sock, *extra)
        if i % 5 == 4:
            await reader.read()


def assert_only_real(reader: Reader, first: int, last: int) -> None:
    """The blocks hold the real samples ``first..last`` in order, and nothing else."""
    v = reader.volts()
    assert not (v == FORGED).any(), "a forged sample reached the estimator"
    np.testing.assert_array_equal(v[:, 0], np.arange(first, last + 1))
    assert (v[:, 1:] == REAL).all()


# --- the sequence number ---------------------------------------------------------------------------
def test_seq_delta_on_the_uint32_circle():
    assert seq_delta(5, 3) == 2 and seq_delta(3, 5) == -2
    assert seq_delta(0, 0xFFFFFFFF) == 1 and seq_delta(0xFFFFFFFF, 0) == -1
    assert seq_delta(2, 0xFFFFFFFE) == 4
    assert seq_delta(0xFFFFFF00, 7) == -263  # the issue's forged packet is behind the stream, not ahead
    assert seq_delta(0x80000000, 0) == -(1 << 31)


def test_the_stream_runs_across_the_wrap():
    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream(seq=0xFFFFFFF0)
        await stream_for(daq, clock, reader, real, 40)  # 0xFFFFFFF0 .. 0x17
        s = daq.stats
        assert (s.packets, s.lost_packets, s.rejected_jumps, s.late_packets, s.resyncs) == (40, 0, 0, 0, 0)
        assert reader.overruns == 0 and real.seq == 0x18
        assert_only_real(reader, 0, 199)
        real.close()

    run(scenario)


def test_a_gap_across_the_wrap_is_two_lost_and_a_late_one_across_it_is_late():
    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream(seq=0xFFFFFFF6)
        await stream_for(daq, clock, reader, real, 9)  # 0xFFFFFFF6 .. 0xFFFFFFFE
        lost = [real.packet(), real.packet()]  # 0xFFFFFFFF and 0x00000000 go missing
        await stream_for(daq, clock, reader, real, 11)  # 0x00000001 ..
        s = daq.stats
        assert (s.packets, s.lost_packets, s.rejected_jumps, s.late_packets) == (20, 2, 0, 0)
        assert reader.overruns == 1
        await deliver(daq, real.sock, lost[0])  # 0xFFFFFFFF arrives after 0x0B: behind the stream, late
        assert (s.late_packets, s.rejected_jumps, s.packets) == (1, 0, 20)
        real.close()

    run(scenario)


# --- the issue: one forged packet far off the sequence ---------------------------------------------
def test_the_issues_forged_header_does_not_drop_the_real_stream():
    """One 28-byte packet with sequence 0xFFFFFF00, from the stream's own address: held as a candidate,
    never continued, rejected; the real stream goes on without a gap or an invalid block."""
    forged = HEADER.pack(MAGIC, VERSION, 0, 0xFFFFFF00, 0.0, float("nan"), 0)
    assert len(forged) == 28

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream()
        await stream_for(daq, clock, reader, real, 200, lambda i: [(real.sock, [forged])] if i == 20 else [])
        s = daq.stats
        assert (s.rejected_jumps, s.lost_packets, s.late_packets, s.resyncs) == (1, 0, 0, 0)
        assert reader.overruns == 0 and all(b.n == 25 for b in reader.blocks)
        assert_only_real(reader, 0, 999)
        real.close()

    run(scenario)


@pytest.mark.parametrize("jump", [120, 10_000, 1 << 31, -120, -50_000])
def test_packets_far_ahead_or_far_behind_are_rejected_without_losing_the_stream(jump):
    """Plausible-looking packets (right time, samples) whose sequence is far from the stream's, from the
    stream's own address, one after every real packet for 1 s: every one rejected, counted."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream(seq=1000)

        def forged(i):
            f = Stream(seq=(real.seq + jump) % (1 << 32), k=real.k, mark=FORGED, sock=real.sock)
            return [(real.sock, [f.packet()])]

        await stream_for(daq, clock, reader, real, 200, forged)
        s = daq.stats
        assert (
            s.rejected_jumps == 200 and (s.lost_packets, s.late_packets, s.conflicts, s.resyncs) == (0,) * 4
        )
        assert reader.overruns == 0
        assert_only_real(reader, 0, 999)
        real.close()

    run(scenario)


def test_a_forged_stream_continuing_itself_never_replaces_a_live_one():
    """A self-consistent forged stream from the real address, far ahead (seq + 2**20, in step with the
    real one's time), three packets for every real one: it is confirmed many times over, but the live
    stream is never silent, so it never takes over."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream(seq=7)
        evil = Stream(seq=7 + (1 << 20), mark=FORGED, sock=real.sock)

        def forged(i):
            evil.k = real.k - N
            return [(real.sock, [evil.packet(2) for _ in range(3)])]

        await stream_for(daq, clock, reader, real, 400, forged)
        s = daq.stats
        assert s.rejected_jumps == 1200 and s.resyncs == 0 and reader.overruns == 0
        assert_only_real(reader, 0, 1999)
        real.close()

    run(scenario)


def test_a_packet_with_the_streams_next_number_but_another_time_is_a_jump():
    """The next sequence number with samples from the past, or from the future beyond what their arrival
    allows, from the stream's own address: a jump, not the stream; the real packet with that number is
    then taken as if nothing happened (no conflict: the forged one was never taken)."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream()
        await stream_for(daq, clock, reader, real, 20)
        for dt_s in (-1.0, -0.002, 0.3, 3600.0):
            evil = Stream(seq=real.seq, k=real.k + round(dt_s * 1000), mark=FORGED, sock=real.sock)
            await deliver(daq, real.sock, evil.packet())
        await stream_for(daq, clock, reader, real, 20)
        s = daq.stats
        assert (s.rejected_jumps, s.conflicts, s.lost_packets, s.late_packets) == (4, 0, 0, 0)
        assert reader.overruns == 0
        assert_only_real(reader, 0, 199)
        real.close()

    run(scenario)


def test_an_outage_longer_than_the_gap_window_resumes_at_once_when_the_clock_crossed_it():
    """300 packets (1.5 s) lost, more than ``max_gap_packets``: the samples' clock advanced as much, so the
    packet after the outage continues the stream (a gap, counted as lost), no resynchronization."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream()
        await stream_for(daq, clock, reader, real, 20)
        for _ in range(300):
            real.packet()
        await stream_for(daq, clock, reader, real, 20)
        s = daq.stats
        assert (s.lost_packets, s.rejected_jumps, s.resyncs) == (300, 0, 0) and reader.overruns == 1
        real.close()

    run(scenario)


# --- replays ---------------------------------------------------------------------------------------
def test_replayed_packets_are_late_or_rejected_never_taken():
    """Real datagrams captured and sent again from the real address: recent ones are duplicates (late),
    old ones far behind (rejected); none reaches the estimator twice and none is a conflict."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream()
        sent: list[bytes] = []
        rng = np.random.default_rng(1)

        def replays(i):
            if i < 150:
                return []
            picks = [sent[-2], sent[-10], sent[int(rng.integers(0, 40))]]  # recent, recent, old
            return [(real.sock, picks)]

        for i in range(300):
            data = real.packet()
            sent.append(data)
            clock.t = real.t_s
            await deliver(daq, real.sock, data)
            for sock, extra in replays(i):
                await deliver(daq, sock, *extra)
            if i % 5 == 4:
                await reader.read()
        s = daq.stats
        assert s.late_packets == 2 * 150 and s.rejected_jumps == 150
        assert (s.conflicts, s.lost_packets, s.resyncs) == (0, 0, 0) and reader.overruns == 0
        assert_only_real(reader, 0, 1499)
        real.close()

    run(scenario)


# --- another source -------------------------------------------------------------------------------
def test_a_foreign_source_with_plausible_sequences_at_1khz_is_ignored():
    """An attacker on another address sends, after every real packet, five packets numbered as the real
    stream's next ones and timed as they will be: counted as foreign, never decoded, never taken."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream()
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def forged(i):
            out = []
            for j in range(5):
                f = Stream(seq=real.seq + j, k=real.k + N * j, mark=FORGED, sock=attacker)
                out.append(f.packet())
            return [(attacker, out)]

        await stream_for(daq, clock, reader, real, 400, forged)
        s = daq.stats
        assert s.foreign_packets == 2000 and (s.rejected_jumps, s.lost_packets, s.late_packets) == (0, 0, 0)
        assert reader.overruns == 0 and s.source == f"127.0.0.1:{real.sock.getsockname()[1]}"
        assert_only_real(reader, 0, 1999)
        attacker.close()
        real.close()

    run(scenario)


def test_a_spoofed_packet_under_a_taken_number_is_a_conflict_and_voids_the_link():
    """A forger who spoofs the real address and sends the real stream's next packet first (same number,
    same time, its own samples): when the real one arrives the two differ, so the receiver knows one
    of them is forged. What was not read yet is voided and the blocks are flagged (the estimator
    rejects them) until the forger has been quiet for ``silence_s``; the stream then goes on."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream()
        await stream_for(daq, clock, reader, real, 20)
        evil = Stream(seq=real.seq, k=real.k, mark=FORGED, sock=real.sock)
        await deliver(daq, real.sock, evil.packet())  # taken: it is exactly what the stream expects
        clock.t = real.t_s + 0.005
        await stream_for(daq, clock, reader, real, 10)  # the real one with its number: a conflict
        s = daq.stats
        assert s.conflicts == 1 and "different contents" in s.last_error
        assert not (reader.volts(valid_only=True) == FORGED).any()  # forged samples: voided or flagged
        flagged = [b for b in reader.blocks[4:]]
        assert all(b.overrun for b in flagged)
        t_conflict = clock.t
        await stream_for(daq, clock, reader, real, 200)
        late = [b for b in reader.blocks if b.t_s.size and b.t_s[0] > t_conflict + daq.silence_s + 0.01]
        assert late and not any(b.overrun for b in late)  # the link is trusted again
        assert not (reader.volts() == FORGED).any()
        real.close()

    run(scenario)


# --- garbage ----------------------------------------------------------------------------------------
def test_a_flood_of_garbage_costs_the_stream_nothing():
    """Bad datagrams (wrong magic, truncated, bad flags, random bytes, over-long), 20 after every real
    packet, from the real address and from another: counted; no block flagged, no sample lost."""
    rng = np.random.default_rng(0)
    good = encode_packet(0, 0.0, np.zeros((5, 5)))
    garbage = [
        b"",
        b"garbage",
        b"XXXX" + good[4:],
        good[:27],
        good[:-1],
        good + b"\0",
        good[:4] + b"\x07" + good[5:],
        good[:5] + b"\xf0" + good[6:],
        *(rng.bytes(int(rng.integers(1, 1400))) for _ in range(12)),
    ]

    async def scenario(daq, clock):
        reader = Reader(daq)
        real = Stream()
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        await stream_for(
            daq, clock, reader, real, 400, lambda i: [(real.sock, garbage[:10]), (other, garbage[10:])]
        )
        s = daq.stats
        assert s.bad_packets == 4000 and s.foreign_packets == 4000
        assert (s.lost_packets, s.rejected_jumps, s.late_packets) == (0, 0, 0) and reader.overruns == 0
        assert_only_real(reader, 0, 1999)
        other.close()
        real.close()

    run(scenario)


# --- a restarted sender ------------------------------------------------------------------------------
@pytest.mark.parametrize("same_address", [False, True])
def test_a_restarted_sender_is_taken_after_silence_and_confirmation(same_address):
    """The vehicle stops, and 0.7 s later a new run of it (sequence from 0, boot time from 0; a new
    socket, or the same address) streams: its first packet is a candidate, taken once
    ``confirm_packets`` packets continued it, and its clock is synchronised afresh."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        old = Stream(seq=50_000, k=300_000)
        await stream_for(daq, clock, reader, old, 100)
        t_stop = clock.t
        new = Stream(seq=0, k=0, sock=old.sock if same_address else None)
        offset = t_stop + 0.7  # the new run's boot: its samples arrive this much later than their times
        for i in range(daq.confirm_packets + 1):
            data = new.packet()
            clock.t = new.t_s + offset
            await deliver(daq, new.sock, data)
            if i < daq.confirm_packets:
                assert daq.stats.resyncs == 0 and not daq._pending
        s = daq.stats
        assert s.resyncs == 1 and s.rejected_jumps == daq.confirm_packets and s.lost_packets == 0
        block = await reader.read()
        assert block.overrun  # the switch is a discontinuity
        first = N * daq.confirm_packets  # the packets that confirmed the new run are not delivered
        np.testing.assert_array_equal(block.volts[:, 0], np.arange(first, first + N))
        # the new clock: mapped by the least delay of the new run's packets, not by the old run's offset
        assert block.t_s[-1] == pytest.approx(clock.t, abs=1e-9)
        for _ in range(40):
            data = new.packet()
            clock.t = new.t_s + offset
            await deliver(daq, new.sock, data)
        block = await reader.read()
        assert not block.overrun and block.n == 200 and block.volts[0, 0] == first + N
        np.testing.assert_allclose(np.diff(block.t_s), 0.001, atol=1e-9)
        if not same_address:
            assert daq.stats.source == f"127.0.0.1:{new.sock.getsockname()[1]}"
            old.close()
        new.close()

    run(scenario)


def test_a_restart_is_taken_through_a_flood_of_jumps():
    """The new run's candidate survives 50 one-off forged jumps (from the same address) between each of
    its packets: the candidate table keeps places, not packets, and pushes out the oldest first."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        old = Stream(seq=123, k=0)
        await stream_for(daq, clock, reader, old, 20)
        new = Stream(seq=0, k=0, sock=old.sock)
        rng = np.random.default_rng(2)
        clock.t += 1.0
        for _ in range(daq.confirm_packets + 5):
            junk = [
                Stream(seq=int(q), k=new.k, mark=FORGED, sock=old.sock).packet()
                for q in rng.integers(1 << 20, 1 << 32, 50)
            ]
            await deliver(daq, old.sock, *junk)
            clock.t += 0.005
            await deliver(daq, new.sock, new.packet())
        assert daq.stats.resyncs == 1
        await reader.read()
        v = reader.volts()
        assert not (v == FORGED).any() and v[-1, 0] == new.k - 1
        old.close()

    run(scenario)


def test_a_second_sender_while_the_first_streams_is_foreign_until_the_first_falls_silent():
    """Two senders at once (a second vehicle misconfigured onto our port, or an attacker): the second
    is counted and ignored while the first streams; once the first is silent for ``silence_s``, the
    second is taken after confirmation (documented: the link follows whoever streams when ours stops)."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        first = Stream()
        second = Stream(seq=900, k=0, mark=FORGED)

        def also(i):
            second.k = first.k - N
            return [(second.sock, [second.packet()])]

        await stream_for(daq, clock, reader, first, 200, also)
        assert daq.stats.foreign_packets == 200 and daq.stats.resyncs == 0
        assert_only_real(reader, 0, 999)
        t_silent = clock.t
        taken_at = None
        for _ in range(200):
            data = second.packet()
            clock.t = second.t_s
            await deliver(daq, second.sock, data)
            if daq.stats.resyncs and taken_at is None:
                taken_at = clock.t
        assert taken_at is not None
        assert daq.silence_s <= taken_at - t_silent <= daq.silence_s + 0.005 * (daq.confirm_packets + 2)
        first.close()
        second.close()

    run(scenario)


def test_an_attacker_who_speaks_first_is_replaced_when_it_stops():
    """Trust on first use: one forged packet before the vehicle starts establishes the attacker; the
    real stream is foreign until the attacker has been silent ``silence_s``, then taken."""

    async def scenario(daq, clock):
        reader = Reader(daq)
        attacker = Stream(mark=FORGED)
        real = Stream(seq=0, k=0)
        clock.t = attacker.t_s
        await deliver(daq, attacker.sock, attacker.packet())
        await stream_for(daq, clock, reader, real, 200)
        s = daq.stats
        assert s.resyncs == 1 and s.source == f"127.0.0.1:{real.sock.getsockname()[1]}"
        v = reader.volts()
        assert (v[:N] == FORGED).any()  # the one forged packet went through: the first-use window
        assert not (v[N:] == FORGED).any() and v[-1, 0] == 999
        attacker.close()
        real.close()

    run(scenario)


# --- timing under attack ------------------------------------------------------------------------------
class _Timed(UdpMastDaq):
    """Notes when each real packet is taken into the stream (wall clock)."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.taken_at: dict[int, float] = {}

    def _take(self, pkt, digest, arrival_s) -> None:
        self.taken_at[pkt.seq] = time.perf_counter()
        super()._take(pkt, digest, arrival_s)


def _real_sender(real: Stream, port: int, sent_at: dict[int, float], stop: threading.Event) -> None:
    """400 packets of 5 samples at 200 Hz: the vehicle's sample clock runs with the wall's."""
    t0 = time.perf_counter()
    for i in range(400):
        while time.perf_counter() < t0 + 0.005 * i:
            time.sleep(0.0005)
        data = real.packet()
        sent_at[(real.seq - 1) % (1 << 32)] = time.perf_counter()
        real.sock.sendto(data, ("127.0.0.1", port))
    stop.set()


def _attacker(attack: str, sock: socket.socket, port: int, real: Stream, stop: threading.Event) -> int:
    """Until ``stop``: forged packets far ahead and garbage, alternately; at 1 kHz or as fast as it can."""
    t0 = time.perf_counter()
    i = 0
    while not stop.is_set():
        if attack.endswith("1khz"):
            while time.perf_counter() < t0 + 0.001 * i:
                time.sleep(0.0002)
        if i % 2:
            forged = Stream(seq=(real.seq + 5000 + i) % (1 << 32), k=real.k, mark=FORGED, sock=sock)
            data = forged.packet()
        else:
            data = b"garbage"
        sock.sendto(data, ("127.0.0.1", port))
        i += 1
    return i


def measure_latency(attack: str) -> tuple[np.ndarray, UdpMastDaq, int]:
    """Per real packet, taken minus sent (s), the real stream at 200 Hz for 2 s, read every 25 ms as the
    control loop does, with ``attack`` ("none", "foreign-1khz", "foreign-flood", "spoofed-1khz": from
    the real sender's own socket) sent from another thread. Also the receiver and the attack's count."""
    sent_at: dict[int, float] = {}
    out: list = []

    async def main() -> None:
        async with _Timed(WallClock(), "127.0.0.1", 0) as daq:
            daq.start()
            stop = threading.Event()
            real = Stream()
            sock = (
                real.sock
                if attack.startswith("spoofed")
                else socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            )
            threads = [threading.Thread(target=_real_sender, args=(real, daq.port, sent_at, stop))]
            if attack != "none":
                n = []
                threads.append(
                    threading.Thread(target=lambda: n.append(_attacker(attack, sock, daq.port, real, stop)))
                )
            for t in threads:
                t.start()
            while not stop.is_set():
                await daq.read_new()
                await asyncio.sleep(0.025)
            await asyncio.sleep(0.05)
            for t in threads:
                t.join()
            out.extend([daq, n[0] if attack != "none" else 0])
            sock.close()
            real.close()

    asyncio.run(main())
    daq, n_attack = out
    common = sorted(set(sent_at) & set(daq.taken_at))
    return np.array([daq.taken_at[q] - sent_at[q] for q in common]), daq, n_attack


@pytest.mark.parametrize("attack", ["foreign-1khz", "spoofed-1khz"])
def test_the_real_stream_keeps_flowing_under_a_1khz_attack_with_bounded_extra_latency(attack):
    base, _, _ = measure_latency("none")
    lat, daq, n_attack = measure_latency(attack)
    assert len(lat) >= 395, f"{400 - len(lat)} real packets not taken: {daq.stats}"
    assert n_attack > 1500 and daq.stats.resyncs == 0 and daq.stats.conflicts == 0
    p = {name: np.percentile(a, [50, 99]) * 1e3 for name, a in (("none", base), (attack, lat))}
    print(f"taken - sent, p50 / p99 ms: {p}")
    assert p[attack][1] - p["none"][1] < 10.0  # generous for a loaded machine; measured under 1 ms


def test_a_flight_through_mavsdk_under_a_1khz_attack_keeps_its_wind_and_logs_the_link(tmp_path):
    """End to end: ``flowdrone sim-vehicle`` in its own process streams the MAST, the app flies through
    MAVSDK, and from the moment the vehicle is in offboard an attacker on another socket sends 1000
    datagrams a second to the MAST port: forged packets numbered as the stream's, the issue's 28-byte
    header, garbage. The wind stays valid as on a quiet link and the flight's sidecar has the counters."""
    from test_mavsdk_vehicle import SHORT, _request, vehicle_process

    from flowdrone_app.app import fly_sync
    from flowdrone_app.config import load_config

    cfg = load_config([], SHORT)
    stop = threading.Event()
    sent = [0]

    def attack(port: int, lines: list[str]) -> None:
        while not any("-> OFFBOARD" in line for line in lines) and not stop.is_set():
            time.sleep(0.01)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        header = HEADER.pack(MAGIC, VERSION, 0, 0xFFFFFF00, 0.0, float("nan"), 0)
        t0 = time.perf_counter()
        while not stop.is_set():
            i = sent[0]
            if i % 4 == 0:
                data = header
            elif i % 4 == 1:
                data = b"garbage"
            else:
                data = encode_packet(i // 5, 0.005 * i, np.full((5, 5), FORGED))
            sock.sendto(data, ("127.0.0.1", port))
            sent[0] += 1
            time.sleep(max(0.0, t0 + 0.001 * sent[0] - time.perf_counter()))
        sock.close()

    with vehicle_process(seed=3) as v:
        attacker = threading.Thread(target=attack, args=(v.mast_port, v.lines))
        attacker.start()
        try:
            res = fly_sync(_request(v, tmp_path, controller="baseline", seed=3), cfg)
        finally:
            stop.set()
            attacker.join()
    link = res.sensing["link"]
    print(f"link counters under attack: {link}; attack datagrams sent: {sent[0]}")
    assert sent[0] > 3000 and link["foreign"] >= 0.9 * sent[0], (sent, link)
    assert link["received"] > 900 and (link["resyncs"], link["conflicts"], link["rejected_jumps"]) == (
        0,
        0,
        0,
    )
    assert res.sensing["invalid_ticks"] <= 5  # as on a quiet link (test_mavsdk_vehicle's short flight)
    sidecar = json.loads(Path(res.log_path).with_suffix(".json").read_text())
    assert sidecar["result"]["sensing"]["link"] == link


# --- the counters in the flight log's sidecar and the telemetry ------------------------------------------
def _hover_state() -> VehicleState:
    return VehicleState(1.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))


def test_the_link_counters_reach_the_sensing_summary_the_sidecar_the_snapshot_and_the_dashboard(tmp_path):
    async def scenario(daq, clock):
        pipe = SensingPipeline(daq, WindEstimator("truth"))
        pipe.start()
        real = Stream()
        foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(40):
            data = real.packet()
            clock.t = real.t_s
            await deliver(daq, real.sock, data)
            await deliver(daq, foreign, b"junk")
            if i == 10:
                await deliver(
                    daq, real.sock, HEADER.pack(MAGIC, VERSION, 0, 0xFFFFFF00, 0.0, float("nan"), 0)
                )
                real.packet()  # lost
            if i % 5 == 4:
                await pipe.tick(_hover_state())
        foreign.close()
        real.close()
        return pipe

    pipe = run(scenario)
    summary = pipe.summary()
    want = {"received": 40, "lost": 1, "rejected_jumps": 1, "foreign": 40, "bad": 0, "late": 0}
    assert {k: summary["link"][k] for k in want} == want
    assert summary["link"]["samples"] == 40 * N and summary["link"]["resyncs"] == 0
    assert pipe.stats.link == summary["link"]

    # the sidecar: the flight's result carries the sensing summary (app.fly -> FlightLog.close)
    log = FlightLog.create(tmp_path, "flight", {"mission": "test"})
    log.close({"sensing": summary})
    sidecar = json.loads(log.sidecar_path.read_text())
    assert sidecar["result"]["sensing"]["link"] == summary["link"]

    # the snapshot (a new optional field, schema 3) and the dashboard's health panel
    b = SnapshotBuilder(
        mission="hover-gust", controller="baseline", backend="mavsdk", duration_s=30.0, rate_hz=40.0
    )
    cmd = RateThrustCommand(np.zeros(3), 14.7)
    px4 = Px4Output(np.zeros(3), 14.7, np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), 0.5)
    out = ControlOutput(cmd, px4, np.zeros(3), 0.0, "baseline", "")
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    snap = b.update(3.0, "calm", _hover_state(), sp, out, cmd, None, None, None, None, 0.01, pipe.stats)
    assert snap.daq_link == LinkCounters.from_mapping(summary["link"])
    d = json.loads(snap.to_json())
    assert d["schema_version"] == SCHEMA_VERSION == 3
    assert (
        d["daq_link"]["foreign"] == 40 and d["daq_link"]["rejected_jumps"] == 1 and d["daq_link"]["lost"] == 1
    )
    console = Console(record=True, width=140, color_system=None, file=io.StringIO())
    console.print(render(snap))
    text = console.export_text()
    assert "MAST link" in text and "rx 40 · lost 1" in text and "jump 1 · resync 0 · foreign 40" in text
    # without a link (the simulator's DAQ, an MCC118) nothing changes
    no_link = b.update(
        3.025, "calm", _hover_state(), sp, out, cmd, None, None, None, None, 0.01, SensingStats()
    )
    assert no_link.daq_link is None and no_link.as_dict()["daq_link"] is None
