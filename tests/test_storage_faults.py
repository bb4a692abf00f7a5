"""Storage faults: the log folder checked before take-off, a disk that fills in flight, bad replay files,
no temp files left behind.

The full-disk tests use real small tmpfs mounts (``mount -t tmpfs -o size=...``, root only; skipped with
the reason elsewhere), filled by a ballast file where a test needs a disk that fills at a given point.
"""

from __future__ import annotations

import asyncio
import errno
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import redirect_stdout
from io import StringIO
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.backends.daq import (
    RECORD_COLUMNS,
    DaqBlock,
    DaqError,
    DaqRecorder,
    ReplayDaq,
    load_recording,
)
from flowdrone_app.campaign import logs, runner
from flowdrone_app.cli import main
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.runtime import flight_log
from flowdrone_app.runtime.clock import VirtualClock
from flowdrone_app.runtime.flight_log import (
    COLUMN_NAMES,
    SIDECAR_RESERVE_BYTES,
    FlightLog,
    LogStorageError,
    read_log,
)

# --- helpers ----------------------------------------------------------------------------------------


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Callable[..., Path]]:
    """``tmpfs(size="2m", ro=False)``: a fresh tmpfs mounted under ``tmp_path``; unmounted afterwards."""
    if not sys.platform.startswith("linux"):
        pytest.skip("tmpfs mounts are Linux only")
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs (a disk that fills) needs root")
    mounted: list[Path] = []

    def mount(size: str = "2m", ro: bool = False, name: str | None = None) -> Path:
        point = tmp_path / (name or f"disk{len(mounted)}")
        point.mkdir()
        opts = f"size={size}" + (",ro" if ro else "")
        try:
            done = subprocess.run(
                ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(point)], capture_output=True, text=True
            )
        except FileNotFoundError:
            pytest.skip("no mount command here")
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
        mounted.append(point)
        return point

    yield mount
    for point in reversed(mounted):
        if subprocess.run(["umount", str(point)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(point)], capture_output=True)


def _free(folder: Path) -> int:
    st = os.statvfs(folder)
    return st.f_bavail * st.f_frsize


def _fill(folder: Path, leave: int = 0) -> None:
    """Fill ``folder``'s disk with a ballast file until ``leave`` bytes (or nothing) are free."""
    with open(folder / "ballast", "wb", buffering=0) as fh:
        chunk = b"\0" * 65536
        while (room := _free(folder) - leave) > 0:
            try:
                fh.write(chunk[: min(len(chunk), room)])
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break


def _tree(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in sorted(root.rglob("*"))}


def _row(t_s: float) -> list[float]:
    row = [float(i) for i in range(len(COLUMN_NAMES))]
    row[0] = t_s
    return row


def _block(seq: int, n: int = 25) -> DaqBlock:
    t = (seq * n + np.arange(1, n + 1)) / 1000.0
    return DaqBlock(seq=seq, t_s=t, volts=np.tile(np.arange(1.0, 6.0), (n, 1)) + seq % 7)


def _no_temp_files(root: Path) -> None:
    left = [p for p in root.rglob("*") if p.name.endswith(".tmp")]
    assert not left, left


# --- the log folder, before take-off ------------------------------------------------------------------


def _fly_refused(log_dir: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> str:
    monkeypatch.setenv("COLUMNS", "400")  # the error on one line
    rc = main(["fly", "--no-dashboard", "--json", "--log-dir", str(log_dir)])
    out, err = capsys.readouterr()
    assert rc == 2, err
    assert out == ""
    return " ".join(err.split())


def test_a_log_dir_that_is_a_file_is_refused(tmp_path, capsys, monkeypatch):
    f = tmp_path / "logs"
    f.write_text("not a folder\n")
    before = _tree(tmp_path)
    err = _fly_refused(f, capsys, monkeypatch)
    assert f"--log-dir {f}: is a file" in err
    assert _tree(tmp_path) == before and f.read_text() == "not a folder\n"


def test_a_log_dir_whose_parent_is_missing_is_refused(tmp_path, capsys, monkeypatch):
    usb = tmp_path / "media" / "usb" / "logs"  # the stick not mounted: its mount point is gone too
    err = _fly_refused(usb, capsys, monkeypatch)
    assert f"--log-dir {usb}: its parent folder {usb.parent} does not exist" in err
    assert list(tmp_path.iterdir()) == []


def test_the_default_log_dir_is_created_in_the_working_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    log = FlightLog.create(Path("flight_logs"), "f", {})
    log.close({"ok": True})
    assert (tmp_path / "flight_logs" / "f.csv").is_file()
    assert sorted(p.name for p in (tmp_path / "flight_logs").iterdir()) == ["f.csv", "f.json"]
    with pytest.raises(LogStorageError, match="parent folder") as info:
        FlightLog.create(Path("a") / "b", "f", {})
    assert isinstance(info.value, ConfigError) and not (tmp_path / "a").exists()


def test_a_read_only_log_dir_is_refused(tmpfs, capsys, monkeypatch):
    ro = tmpfs("1m", ro=True)
    err = _fly_refused(ro, capsys, monkeypatch)
    assert f"--log-dir {ro}: read-only" in err
    err = _fly_refused(ro / "logs", capsys, monkeypatch)  # a leaf to create on a read-only disk
    assert f"--log-dir {ro / 'logs'}: cannot create it, {ro}: read-only" in err
    assert list(ro.iterdir()) == []


def test_a_nearly_full_log_dir_is_refused_and_nothing_written(tmpfs, capsys, monkeypatch):
    disk = tmpfs("2m")
    _fill(disk, leave=300_000)
    before = _tree(disk)
    err = _fly_refused(disk, capsys, monkeypatch)
    assert f"--log-dir {disk}: its disk is nearly full" in err and "MB free" in err
    err = _fly_refused(disk / "logs", capsys, monkeypatch)
    assert "nearly full" in err
    assert _tree(disk) == before


def test_a_disk_full_to_the_last_byte_fails_the_probe(tmpfs, monkeypatch):
    disk = tmpfs("1m")
    _fill(disk)
    with pytest.raises(LogStorageError, match=r"full \(No space left on device\)|nearly full"):
        FlightLog.create(disk / "logs", "f", {})
    with pytest.raises(LogStorageError, match=r"full \(No space left on device\)"):
        flight_log.check_log_dir(disk, min_free_bytes=0)  # the probe write is what finds it
    assert sorted(p.name for p in disk.iterdir()) == ["ballast"]


# --- a disk that fills in flight ------------------------------------------------------------------------


def test_the_flight_log_stops_on_a_full_disk_with_whole_rows_and_says_from_when(tmpfs):
    disk = tmpfs("2m")
    log = FlightLog.create(disk, "f", {"controller": "baseline"})
    assert log.sidecar_path.stat().st_size > SIDECAR_RESERVE_BYTES  # room kept for the result
    assert json.loads(log.sidecar_path.read_text())["csv"] == "f.csv"
    _fill(disk, leave=40_000)  # someone else fills the disk: room for a few hundred rows
    n = 1000
    for k in range(n):
        log.append(_row(k / 40))
        if k % 8 == 7:
            log.flush()  # never raises
    st = log.storage
    assert st["ok"] is False and st["errno"] == "ENOSPC" and st["reason"] == "No space left on device"
    assert 10 < st["rows_written"] < n // 2 and st["rows_written"] + st["rows_lost"] == n
    assert st["last_logged_t_s"] == (st["rows_written"] - 1) / 40
    assert st["logging_stopped_at_t_s"] == st["rows_written"] / 40
    assert log._pending == []  # after the stop rows are only counted
    text = log.csv_path.read_bytes()
    assert text.endswith(b"\n") and text.count(b"\n") == st["rows_written"] + 1
    cols = read_log(log.csv_path)
    assert cols.cut_line is None and len(cols["t_s"]) == st["rows_written"]
    log.close({"metrics": {"max_error_m": 0.5}})  # the sidecar's tmp + rename fails: rewritten in place
    meta = json.loads(log.sidecar_path.read_text())
    assert meta["result"] == {"metrics": {"max_error_m": 0.5}}
    assert meta["storage"]["sidecar"].startswith("rewritten in place")
    assert {k: v for k, v in meta["storage"].items() if k != "sidecar"} == {
        k: v for k, v in st.items() if k != "sidecar"
    }
    assert log.storage["sidecar"] == meta["storage"]["sidecar"]
    _no_temp_files(disk)


def test_flush_async_stops_too_and_never_raises_into_the_loop(tmpfs):
    disk = tmpfs("2m")
    log = FlightLog.create(disk, "f", {})
    _fill(disk, leave=20_000)

    async def fly() -> None:
        for k in range(600):
            log.append(_row(k / 40))
            if k % 8 == 7:
                await log.flush_async()

    asyncio.run(fly())
    st = log.storage
    assert not st["ok"] and st["rows_written"] + st["rows_lost"] == 600
    assert len(read_log(log.csv_path)["t_s"]) == st["rows_written"]
    log.close()
    assert json.loads(log.sidecar_path.read_text())["storage"]["rows_lost"] == st["rows_lost"]


def test_a_short_write_is_cut_back_to_the_last_whole_row(tmp_path, monkeypatch):
    log = FlightLog.create(tmp_path, "f", {})
    log.append(_row(0.0))
    log.flush()
    real = flight_log.write_all

    def half_then_eio(fd, data, offset=None):  # a chunk half written, then the disk fails
        written = real(fd, data[: len(data) // 2])
        exc = OSError(errno.EIO, "Input/output error")
        exc.written = written
        raise exc

    monkeypatch.setattr(flight_log, "write_all", half_then_eio)
    for k in range(1, 11):
        log.append(_row(k / 40))
    log.flush()
    st = log.storage
    assert st["errno"] == "EIO" and st["rows_written"] == 1 + 4 and st["rows_lost"] == 6  # 4.5 of 10 fit
    assert st["logging_stopped_at_t_s"] == 5 / 40
    assert log.csv_path.read_bytes().endswith(b"\n")
    monkeypatch.undo()
    log.close()
    assert read_log(log.csv_path)["t_s"] == [k / 40 for k in range(5)]


def test_read_log_drops_a_cut_last_row_and_says_so(tmp_path, caplog):
    log = FlightLog.create(tmp_path, "f", {})
    for k in range(3):
        log.append(_row(k / 40))
    log.close()
    text = log.csv_path.read_text()
    log.csv_path.write_text(text[: len(text) - 40])  # the last row cut (a crash, an older writer)
    cols = read_log(log.csv_path)
    assert len(cols["t_s"]) == 2 and cols.cut_line == 4 and list(cols) == COLUMN_NAMES
    assert "cut short" in caplog.text
    (tmp_path / "bad.csv").write_text("t_s,x\n1,2\n3\n")  # a whole line with values missing: an error
    with pytest.raises(ValueError, match=r"bad\.csv:3"):
        read_log(tmp_path / "bad.csv")


def test_the_daq_recording_keeps_a_right_header_through_a_full_disk(tmpfs):
    disk = tmpfs("2m")
    path = disk / "f.daq.npy"
    rec = DaqRecorder(path)
    for k in range(8):
        rec.append(_block(k))
    rec.flush()
    assert np.load(path).shape == (200, 8)  # the header is right at every flush, not only at close
    _fill(disk, leave=100_000)
    n_blocks = 400
    for k in range(8, n_blocks):
        rec.append(_block(k))
        if k % 8 == 7:
            rec.flush()
    st = rec.storage
    total = n_blocks * 25
    assert st["ok"] is False and st["errno"] == "ENOSPC"
    assert 200 < st["rows_written"] < total and st["rows_written"] + st["rows_lost"] == total
    assert st["logging_stopped_at_t_s"] == pytest.approx((st["rows_written"] + 1) / 1000)
    assert st["last_logged_t_s"] == pytest.approx(st["rows_written"] / 1000)
    rows = np.load(path)  # the header says exactly the rows in the file: whole rows only
    assert rows.shape == (st["rows_written"], 8) and path.stat().st_size == 128 + 64 * len(rows)
    assert np.array_equal(load_recording(path), rows)
    rec.close()  # never raises
    assert np.load(path).shape == (st["rows_written"], 8)


def test_a_short_daq_write_loses_the_partial_row(tmp_path, monkeypatch):
    from flowdrone_app.backends import daq

    path = tmp_path / "f.daq.npy"
    rec = DaqRecorder(path)
    real = daq.write_all

    def partial(fd, data, offset):
        if offset == 0:
            return real(fd, data, offset)  # the header
        real(fd, data[:100], offset)  # a row and a half
        exc = OSError(errno.ENOSPC, "No space left on device")
        exc.written = 100
        raise exc

    monkeypatch.setattr(daq, "write_all", partial)
    rec.append(_block(0))
    rec.close()
    assert rec.storage["rows_written"] == 1 and rec.storage["rows_lost"] == 24
    assert np.load(path).shape == (1, 8) and path.stat().st_size == 128 + 64


def test_a_whole_flight_on_a_disk_that_fills_flies_its_mission_and_returns_0(tmpfs, monkeypatch):
    from flowdrone_app.runtime import flight

    # the log writer flushes on a wall-clock period: a simulated flight takes ~0.25 s, so flush often
    # enough that the log and the DAQ recording fill the disk together, mid-flight, however fast it runs
    monkeypatch.setattr(flight, "FLUSH_PERIOD_S", 0.005)
    disk = tmpfs("1200k")  # passes the 1 MiB check; the flight writes ~2.5 MB
    logs = disk / "logs"
    buf = StringIO()
    with redirect_stdout(buf):
        rc = main(["fly", "--no-dashboard", "--json", "--log-dir", str(logs)])
    assert rc == 0
    res = json.loads(buf.getvalue())
    assert res["sim_time_s"] == pytest.approx(30.0) and res["loop"]["ticks"] == 1200
    csv = Path(res["log_path"])
    meta = json.loads(csv.with_suffix(".json").read_text())
    st = meta["storage"]
    assert "metrics" in meta["result"]
    assert st["ok"] is False and st["errno"] == "ENOSPC", st
    assert 1.0 < st["logging_stopped_at_t_s"] < 29.0
    assert st["rows_written"] + st["rows_lost"] == 1200
    cols = read_log(csv)
    assert cols.cut_line is None and len(cols["t_s"]) == st["rows_written"]
    assert cols["t_s"][-1] == pytest.approx(st["last_logged_t_s"], abs=1e-6)
    rows = load_recording(Path(res["sensing"]["daq_recording"]))
    assert np.load(res["sensing"]["daq_recording"]).shape == rows.shape  # a right header
    assert 1000 < len(rows) < res["sensing"]["samples"]
    _no_temp_files(disk)


def test_a_real_time_flight_logs_in_a_thread_and_flies_on_when_the_disk_fills(tmpfs, monkeypatch):
    """The MAVSDK path: wall clock, the CSV written by ``flush_async`` in a worker thread (3 s mission)."""
    monkeypatch.setattr(flight_log, "MIN_FREE_BYTES", 0)  # a disk with room for about 1 s of logs
    disk = tmpfs("1m")
    _fill(disk, leave=150_000)
    buf = StringIO()
    short = ["--set", "mission.calm_time_s=1", "--set", "mission.gust_time_s=2"]
    with redirect_stdout(buf):
        rc = main(["fly", "--no-dashboard", "--json", "--realtime", "--log-dir", str(disk / "logs"), *short])
    assert rc == 0
    res = json.loads(buf.getvalue())
    assert res["sim_time_s"] == pytest.approx(3.0) and res["loop"]["ticks"] == 120
    csv = Path(res["log_path"])
    st = json.loads(csv.with_suffix(".json").read_text())["storage"]
    assert not st["ok"] and st["rows_written"] + st["rows_lost"] == 120 and st["rows_lost"] > 0
    assert len(read_log(csv)["t_s"]) == st["rows_written"]
    _no_temp_files(disk)


# --- replay files -----------------------------------------------------------------------------------


def _good_rows(n: int = 100) -> np.ndarray:
    rows = np.zeros((n, len(RECORD_COLUMNS)))
    rows[:, 0] = np.arange(1, n + 1) / 1000.0
    rows[:, 1] = np.arange(n) // 25
    rows[:, 2:7] = 2.0
    return rows


def _bad_files() -> dict[str, tuple[Callable[[Path], None], str]]:
    good = _good_rows()

    def save(arr: np.ndarray) -> Callable[[Path], None]:
        return lambda p: np.save(p, arr)

    def edit(fn: Callable[[np.ndarray], None]) -> Callable[[Path], None]:
        rows = good.copy()
        fn(rows)
        return save(rows)

    def v3(p: Path) -> None:
        with p.open("wb") as fh:
            np.lib.format.write_array(fh, good, version=(3, 0))

    return {
        "five-columns": (save(good[:, :5].copy()), "5 columns, a DAQ recording has 8"),
        "float32": (save(good.astype(np.float32)), "data type <f4"),
        "big-endian": (save(good.astype(">f8")), "data type >f8"),
        "fortran": (save(np.asfortranarray(good)), "Fortran"),
        "one-d": (save(good[:, 0].copy()), "2-D"),
        "three-d": (save(good.reshape(10, 10, 8)), "2-D"),
        "version-3": (v3, "version 3.0"),
        "no-samples": (save(good[:0]), "no samples"),
        "time-nan": (edit(lambda r: r.__setitem__((7, 0), np.nan)), "t_s is not finite at row 7"),
        "time-back": (edit(lambda r: r.__setitem__((50, 0), r[49, 0])), "t_s does not increase at row 50"),
        "100-hz": (edit(lambda r: r.__setitem__((slice(None), 0), r[:, 0] * 10)), "sampled at 100 Hz"),
        "block-back": (edit(lambda r: r.__setitem__((60, 1), 0)), "go back at row 60 (2 then 0)"),
        "block-half": (edit(lambda r: r.__setitem__((3, 1), 0.5)), "block is not a whole number"),
        "block-negative": (edit(lambda r: r.__setitem__((0, 1), -1)), "block is not a whole number"),
        "flags-nan": (edit(lambda r: r.__setitem__((9, 7), np.nan)), "flags is not a whole number"),
        "volts-inf": (edit(lambda r: r.__setitem__((5, 4), np.inf)), "v3 is infinite at row 5"),
        "not-npy": (lambda p: p.write_bytes(b"t_s,block\n1,2\n"), "not a DAQ recording"),
    }


@pytest.mark.parametrize("kind", list(_bad_files()))
def test_a_bad_replay_file_is_a_daq_error_naming_the_file(tmp_path, kind):
    make, what = _bad_files()[kind]
    path = tmp_path / f"{kind}.daq.npy"
    make(path)
    with pytest.raises(DaqError) as info:
        load_recording(path)
    assert str(path) in str(info.value) and what in str(info.value), str(info.value)


def test_replay_refuses_a_bad_file_when_entered(tmp_path):
    path = tmp_path / "f.daq.npy"
    np.save(path, _good_rows()[:, :5].copy())

    async def enter() -> None:
        async with ReplayDaq(path, VirtualClock()):
            pass

    with pytest.raises(DaqError, match=r"f\.daq\.npy: 5 columns"):
        asyncio.run(enter())


def test_nan_volts_and_version_2_headers_are_fine(tmp_path):
    rows = _good_rows()
    rows[10:20, 3] = np.nan  # a recorded sensor fault: the estimator flags it, the replay keeps it
    path = tmp_path / "v2.daq.npy"
    with path.open("wb") as fh:
        np.lib.format.write_array(fh, rows, version=(2, 0))
    assert np.array_equal(load_recording(path), rows, equal_nan=True)


@pytest.mark.parametrize("header_rows", [0, 500])
def test_a_recording_cut_short_is_recovered_from_its_whole_rows(tmp_path, header_rows):
    rows = _good_rows(100)
    path = tmp_path / "cut.daq.npy"
    np.save(path, rows)
    raw = bytearray(path.read_bytes())
    text = raw[10:128].decode("latin1").replace("(100, 8)", f"({header_rows}, 8)".ljust(8))
    raw[10:128] = text.ljust(117).encode("latin1")[:117] + b"\n"
    path.write_bytes(bytes(raw[: 128 + 64 * 60 + 20]))  # 60 whole rows and a partial one
    assert np.array_equal(load_recording(path), rows[:60])


# --- no temp files ----------------------------------------------------------------------------------

SHORT = """
name = "short"
controllers = ["baseline"]
seeds = [1]
overrides = ["mission.calm_time_s=1", "mission.gust_time_s=2"]
"""


def test_a_failed_json_write_leaves_no_temp_file_and_the_old_file_whole(tmpfs):
    disk = tmpfs("1m")
    target = disk / "campaign.json"
    logs.write_json_atomic(target, {"v": 1})
    _fill(disk)
    with pytest.raises(OSError) as info:
        logs.write_json_atomic(target, {"v": 2, "pad": "x" * 100_000})
    assert info.value.errno == errno.ENOSPC
    assert json.loads(target.read_text()) == {"v": 1}
    _no_temp_files(disk)


def test_a_campaign_on_a_full_disk_leaves_no_temp_file(tmpfs, tmp_path):
    spec = tmp_path / "short.toml"
    spec.write_text(SHORT)
    disk = tmpfs("1m")
    _fill(disk)
    with pytest.raises(OSError):
        runner.run_campaign(spec, disk / "out", show_progress=False)
    _no_temp_files(disk)
    assert not (disk / "out" / "campaign.json").exists()
