"""DAQ backends: the recording format, replay, and Mcc118Daq against a fake of the daqhats API."""

import asyncio
import sys
import types
from typing import ClassVar
from collections import namedtuple

import numpy as np
import pytest

from flowdrone_app.backends.daq import (
    DaqBlock,
    DaqError,
    DaqRecorder,
    ReplayDaq,
    load_recording,
    samples_between,
)
from flowdrone_app.backends.daq_mcc118 import Mcc118Daq
from flowdrone_app.runtime.clock import VirtualClock


def _block(seq, t0, n=25, overrun=False):
    t = t0 + np.arange(1, n + 1) / 1000.0
    return DaqBlock(seq=seq, t_s=t, volts=np.tile(np.arange(5.0), (n, 1)) + seq, overrun=overrun)


def test_recording_roundtrip_and_crash_recovery(tmp_path):
    path = tmp_path / "f.daq.npy"
    rec = DaqRecorder(path)
    for k in range(4):
        rec.append(_block(k, k * 0.025, overrun=(k == 2)))
    rec.flush()
    crashed = load_recording(path)  # header not finalized yet: rows recovered from the size
    assert crashed.shape == (100, 8)
    rec.close()
    rows = np.load(path)  # a standard .npy once closed
    assert rows.shape == (100, 8) and np.array_equal(rows, crashed)
    assert rows[50, 7] == 1 and rows[0, 7] == 0
    with pytest.raises(DaqError, match="does not exist"):
        load_recording(tmp_path / "nope.npy")
    (tmp_path / "junk.npy").write_bytes(b"hello")
    with pytest.raises(DaqError, match="not a DAQ recording"):
        load_recording(tmp_path / "junk.npy")


def test_replay_gives_back_the_same_blocks_on_the_clock(tmp_path):
    path = tmp_path / "f.daq.npy"
    rec = DaqRecorder(path)
    blocks = [_block(k, k * 0.025) for k in range(4)]
    for b in blocks:
        rec.append(b)
    rec.close()

    async def go():
        clock = VirtualClock()
        async with ReplayDaq(path, clock) as daq:
            daq.start()
            out = []
            for k in range(1, 5):
                await clock.sleep_until(k * 0.025)
                out.append(await daq.read_new())
            await clock.sleep_until(1.0)
            out.append(await daq.read_new())
        return out

    out = asyncio.run(go())
    for b, r in zip(blocks, out, strict=False):
        assert r.seq == b.seq and np.array_equal(r.volts, b.volts) and np.allclose(r.t_s, b.t_s)
    assert out[-1].n == 0


def test_samples_between_is_the_1khz_grid():
    assert np.allclose(samples_between(0.0, 0.025), np.arange(1, 26) / 1000)
    assert len(samples_between(0.025, 0.05)) == 25 and len(samples_between(0.05, 0.05)) == 0


def test_samples_between_from_its_grid_is_k_over_rate_bit_for_bit():
    """The instants copied from the precomputed grid are the k / rate computed each time, everywhere:
    within the grid, across its end, before time 0, backwards, and at another rate."""
    rng = np.random.default_rng(0)
    starts = np.concatenate([rng.uniform(-0.1, 70.0, 3000), [0.0, 65.5, 65.536 - 0.01, 65.536]])
    for a in starts.tolist():
        for b in (a + 0.025, a + 0.0004, a - 0.01, a + 1.0):
            for rate in (1000.0, 500.0):
                k0, k1 = int(np.floor(a * rate + 1e-9)) + 1, int(np.floor(b * rate + 1e-9))
                got, want = samples_between(a, b, rate), np.arange(k0, k1 + 1) / rate
                assert got.dtype == want.dtype and got.tobytes() == want.tobytes(), (a, b, rate)
    t = samples_between(1.0, 1.025)
    t[0] = -1.0  # a copy: the next block's instants are not changed by a caller's writes
    assert samples_between(1.0, 1.025)[0] == 1.001


def test_recording_assembles_many_blocks_at_the_flush_as_it_received_them(tmp_path):
    """Blocks are kept until the flush and assembled there: each row is its block's time, sequence
    number, voltages and overrun flag, in the order appended, uneven block lengths included; a block
    whose voltages have the wrong shape is refused at once, and the blocks before it are still written."""
    rec = DaqRecorder(tmp_path / "r.daq.npy")
    blocks = [_block(k, k * 0.03, n=(25, 1, 30, 7)[k % 4], overrun=(k % 5 == 3)) for k in range(23)]
    for b in blocks:
        rec.append(b)
    bad = DaqBlock(seq=99, t_s=np.arange(3) / 1000.0, volts=np.zeros((3, 4)))
    with pytest.raises(ValueError, match="DAQ block 99: t_s \\(3,\\), volts \\(3, 4\\), expected"):
        rec.append(bad)
    with pytest.raises(ValueError, match="DAQ block 98: t_s \\(3, 1\\)"):
        rec.append(DaqBlock(seq=98, t_s=np.zeros((3, 1)), volts=np.zeros((3, 5))))
    rec.close()
    rows = np.load(tmp_path / "r.daq.npy")
    columns = [[b.t_s, np.full(b.n, b.seq), b.volts, np.full(b.n, float(b.overrun))] for b in blocks]
    want = np.concatenate([np.column_stack(c) for c in columns])
    assert rows.shape == want.shape and rows.tobytes() == want.tobytes()


# --- a fake of MCC's daqhats, following its documented calls -------------------------------------
ScanRead = namedtuple(
    "MCC118ScanRead", ["running", "hardware_overrun", "buffer_overrun", "triggered", "timeout", "data"]
)
HatInfo = namedtuple("HatInfo", ["address", "id", "version", "product_name"])


class _FakeMcc118:
    instances: ClassVar[list] = []

    def __init__(self, address):
        self.address = address
        self.calls = []
        self.produced = 0
        self.overrun_next = False
        _FakeMcc118.instances.append(self)

    def a_in_scan_start(self, channel_mask, samples_per_channel, sample_rate_per_channel, options):
        self.calls.append(("start", channel_mask, samples_per_channel, sample_rate_per_channel, options))

    def a_in_scan_read_numpy(self, samples_per_channel, timeout):
        assert samples_per_channel == -1 and timeout == 0  # read all available, never block
        n = 10
        data = np.arange(self.produced * 5, (self.produced + n) * 5, dtype=float) / 1000.0  # interleaved
        self.produced += n
        over, self.overrun_next = self.overrun_next, False
        return ScanRead(True, over, False, True, False, data)

    def a_in_scan_stop(self):
        self.calls.append(("stop",))

    def a_in_scan_cleanup(self):
        self.calls.append(("cleanup",))


def _fake_daqhats(boards):
    mod = types.ModuleType("daqhats")
    mod.mcc118 = _FakeMcc118
    mod.HatIDs = types.SimpleNamespace(MCC_118=0x0142)
    mod.OptionFlags = types.SimpleNamespace(DEFAULT=0, CONTINUOUS=0x8)
    mod.hat_list = lambda filter_by_id=0: [HatInfo(a, 0x0142, 1, "MCC 118") for a in boards]
    return mod


def test_mcc118_scans_5_channels_at_1khz_and_reports_overruns(monkeypatch):
    monkeypatch.setitem(sys.modules, "daqhats", _fake_daqhats([0]))
    _FakeMcc118.instances.clear()

    async def go():
        clock = VirtualClock()
        async with Mcc118Daq(clock) as daq:
            board = _FakeMcc118.instances[0]
            daq.start()
            b1 = await daq.read_new()
            board.overrun_next = True
            b2 = await daq.read_new()
            b3 = await daq.read_new()
        return board, b1, b2, b3, daq

    board, b1, b2, b3, daq = asyncio.run(go())
    start = board.calls[0]
    assert start[0] == "start" and start[1] == 0b11111 and start[3] == 1000.0 and start[4] == 0x8
    assert ("stop",) in board.calls and ("cleanup",) in board.calls
    assert b1.volts.shape[1] == 5 and b1.n > 0
    assert np.allclose(b1.volts[0], [0.0, 0.001, 0.002, 0.003, 0.004])  # de-interleaved by channel
    assert np.allclose(np.diff(np.concatenate([b1.t_s, b2.t_s, b3.t_s])), 0.001)  # hardware-clocked
    assert b2.overrun and not b3.overrun and daq.overruns == 1


def test_mcc118_missing_library_or_board_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "daqhats", None)  # import fails

    async def enter(address=0):
        async with Mcc118Daq(VirtualClock(), address=address):
            pass

    with pytest.raises(DaqError, match="needs MCC's daqhats library"):
        asyncio.run(enter())
    monkeypatch.setitem(sys.modules, "daqhats", _fake_daqhats([1]))
    with pytest.raises(DaqError, match=r"no MCC118 board at address 0 .*found: 1"):
        asyncio.run(enter())
