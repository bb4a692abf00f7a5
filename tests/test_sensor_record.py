"""``flowdrone sensor record``: plans, checks, the files, resume, and a recorded sweep trained end to end.

The hardware is faked only where it is the hardware: MCC's ``daqhats`` (a synthetic MAST on a fake
MCC118 board) behind the real ``Mcc118Daq`` backend, with a ``--set-command`` script as the turntable.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
import types
from collections import Counter, namedtuple
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from flowdrone_app.backends.daq import DaqBlock, DaqError, DaqRecorder
from flowdrone_app.cli import main
from flowdrone_app.runtime.clock import VirtualClock
from flowdrone_app.sensing.calibration import CalibrationData, read_calibration_csv, write_calibration_csv
from flowdrone_app.sensing.calibration_plan import (
    CheckLimits,
    PlanError,
    check_drift,
    check_samples,
    parse_values_arg,
    plan_from_mapping,
    plan_from_toml,
)
from flowdrone_app.sensor_record import (
    OperatorPrompt,
    SimTunnelSetter,
    SweepFiles,
    SweepRecorder,
    SweepStopped,
    state_path_of,
)
from sim.daq import SimDaq
from sim.mast import SyntheticMast
from sim.tunnel import TunnelStand

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--settle-s", "0.05", "--speed-settle-s", "3", "--record-s", "0.01"]  # simulated time, seconds


def record(argv, capsys=None):
    rc = main(["sensor", "record", "--no-progress", *argv])
    return rc, (capsys.readouterr() if capsys is not None else None)


def stations_in(csv: Path) -> Counter:
    data = read_calibration_csv(csv)
    return Counter(zip(np.round(data.speed_m_s, 6), np.round(data.angle_deg, 6), strict=True))


# -- the plan ------------------------------------------------------------------------------------------
PLAN_TOML = """
speeds_m_s = {start = 1.0, stop = 3.0, count = 3}
angles_deg = [0, 90, 180, 270]
settle_s = 0.5
record_s = 0.2
rows_per_station = 5
[checks]
noisy_std_v = 0.02
"""


def test_plan_from_toml_is_speed_major_with_a_reference_per_speed():
    plan = plan_from_toml(PLAN_TOML, "plan.toml")
    assert plan.speeds_m_s == (1.0, 2.0, 3.0) and plan.angles_deg == (0.0, 90.0, 180.0, 270.0)
    assert [(s.speed_m_s, s.angle_deg) for s in plan.stations()[:5]] == [
        (1.0, 0.0),
        (1.0, 90.0),
        (1.0, 180.0),
        (1.0, 270.0),
        (2.0, 0.0),
    ]
    assert plan.samples_per_station == 200 and plan.rows_written_per_station == 5
    assert plan.reference_every == 4 and plan.checks.noisy_std_v == 0.02
    readings = plan.readings()
    assert len(readings) == 12 + 3 and readings[0].is_reference and readings[5].is_reference
    resumed = plan.readings([6, 7, 8])  # a run resumed mid-speed starts with a reference too
    assert resumed[0].is_reference and resumed[3].is_reference and len(resumed) == 5
    # speed changes settle longer than turntable moves: 3 speeds + 3 references, 9 turns
    assert plan.tunnel_time_s() == pytest.approx(6 * 10.0 + 9 * 0.5 + 15 * 0.2)
    # the checks may change between runs of one sweep; what the rows depend on may not
    looser = plan_from_toml(PLAN_TOML.replace("0.02", "0.1"), "p")
    assert looser.fingerprint() == plan.fingerprint()
    assert plan_from_toml(PLAN_TOML.replace("0.2\n", "0.3\n"), "p").fingerprint() != plan.fingerprint()


def test_command_line_values():
    assert parse_values_arg(["1.3:5.0:4"], "--speeds", "speeds") == {"start": 1.3, "stop": 5.0, "count": 4}
    assert parse_values_arg(["0:360:90"], "--angles", "angles") == {"start": 0, "stop": 360, "step": 90}
    assert parse_values_arg(["1", "2.5"], "--speeds", "speeds") == [1.0, 2.5]
    plan = plan_from_mapping(
        {
            "speeds_m_s": {"start": 1.3, "stop": 5.0, "count": 4},
            "angles_deg": {"start": 0, "stop": 360, "step": 3},
        },
        "cli",
    )
    assert plan.n_stations == 4 * 120 and plan.angles_deg[-1] == 357.0
    with pytest.raises(PlanError, match=r"--speeds: not a number: 'fast'"):
        parse_values_arg(["fast"], "--speeds", "speeds")
    with pytest.raises(PlanError, match="START:STOP:STEP"):
        parse_values_arg(["0:360"], "--angles", "angles")


GOOD = {"speeds_m_s": [1.0, 2.0], "angles_deg": [0.0, 90.0]}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"speeds_m_s": [1.0, float("nan")]}, r"speeds_m_s\[1\]: not finite: nan"),
        ({"speeds_m_s": [1.0, -2.0]}, r"speeds_m_s\[1\]: -2 m/s is out of range \(0 to 15 m/s\)"),
        ({"speeds_m_s": [1.0, 40.0]}, r"speeds_m_s\[1\]: 40 m/s is out of range"),
        ({"speeds_m_s": [1.0, "3"]}, r"speeds_m_s\[1\]: not a number: '3'"),
        ({"speeds_m_s": [2.0]}, "one speed .* needs several"),
        ({"speeds_m_s": [1.0, 2.0, 1.0]}, r"speeds_m_s\[2\]: 1 m/s is already speeds_m_s\[0\]"),
        ({"angles_deg": [0.0, 360.0]}, r"angles_deg\[1\]: 360 deg is 0 deg again"),
        ({"angles_deg": [0.0, float("inf")]}, r"angles_deg\[1\]: not finite"),
        ({"angles_deg": []}, "angles_deg: empty"),
        ({"angles_deg": {"start": 0, "stop": 360}}, r"a range is \{start, stop, step\}; missing: step"),
        ({"angles_deg": {"start": 0, "stop": 360, "step": 0}}, "need step > 0"),
        ({"speeds_m_s": {"start": 3, "stop": 1, "count": 3}}, r"stop \(1\) must be above start \(3\)"),
        ({"angles": [0.0]}, "unknown key 'angles'; known: speeds_m_s"),
        ({"settle_s": -1}, r"settle_s: -1 s is out of range"),
        ({"record_s": 0.0105}, "record_s: 0.0105 s is not a whole number of 1 kHz samples"),
        ({"rows_per_station": 5000}, "rows_per_station: must be a whole number from 1 to 1000"),
        ({"reference_every": 1.5}, "reference_every: must be a whole number"),
        ({"checks": {"noisy": 0.1}}, "checks: unknown key 'noisy'"),
        ({"checks": {"drift_v": float("nan")}}, "checks.drift_v: not finite"),
    ],
)
def test_plan_errors_name_the_key_and_the_value(change, message):
    with pytest.raises(PlanError, match=message) as info:
        plan_from_mapping({**GOOD, **change}, "plan.toml")
    assert str(info.value).startswith("plan.toml: ")


def test_plan_must_have_speeds_and_angles_and_be_toml():
    with pytest.raises(PlanError, match="angles_deg is missing"):
        plan_from_mapping({"speeds_m_s": [1, 2]}, "p")
    with pytest.raises(PlanError, match=r"p\.toml: not valid TOML"):
        plan_from_toml("speeds_m_s = [1, 2", "p.toml")


# -- the checks ----------------------------------------------------------------------------------------
def _good_volts(n=1000, seed=0):
    mast = SyntheticMast.unit(np.random.default_rng(seed))
    return mast.sample_steady(3.0, 1.0, n)


def test_good_samples_pass_and_each_fault_is_named():
    limits = CheckLimits()
    t = np.arange(1000) / 1000.0
    v = _good_volts()
    assert check_samples(v, t, False, limits) == []
    frozen, sat, noisy, nan = v.copy(), v.copy(), v.copy(), v.copy()
    frozen[:, 2] = 1.8847656
    sat[100:110, 1] = 9.9951172
    noisy[:, 3] += np.random.default_rng(1).normal(0, 0.2, 1000)
    nan[5, 4] = np.nan
    for volts, code, channel in (
        (frozen, "frozen", 3),
        (sat, "saturated", 2),
        (noisy, "noisy", 4),
        (nan, "non-finite", 5),
    ):
        (p,) = check_samples(volts, t, False, limits)
        assert (p.code, p.channel) == (code, channel) and p.text.startswith(f"v{channel} ")
    assert "10 of 1000 samples at the ADC's rail" in check_samples(sat, t, False, limits)[0].text
    assert [p.code for p in check_samples(v, t, True, limits)] == ["samples-lost"]
    gap = np.concatenate([t[:500], t[500:] + 0.05])
    assert "a gap of 51.0 ms" in check_samples(v, gap, False, limits)[0].text


def test_frozen_needs_enough_samples_and_counts_the_settling():
    """One ADC code repeats by chance over a few samples (3 mV noise, 4.9 mV steps); not over 100."""
    limits = CheckLimits()
    few = np.full((10, 5), 1.8)
    assert check_samples(few, np.arange(10) / 1e3, False, limits) == []
    settled = (np.full(5, 1.8), np.full(5, 1.8), 500)
    assert [p.code for p in check_samples(few, np.arange(10) / 1e3, False, limits, settled)] == ["frozen"] * 5
    moving = (np.full(5, 1.7), np.full(5, 1.8), 500)  # it changed while settling: not stuck
    assert check_samples(few, np.arange(10) / 1e3, False, limits, moving) == []


def test_drift_against_the_last_reference():
    limits = CheckLimits(drift_v=0.01)
    ref = np.array([1.3, 1.3, 1.3, 1.3, 1.3])
    assert check_drift(ref + 0.004, ref, limits) == [] and check_drift(ref, None, limits) == []
    (p,) = check_drift(ref + np.array([0, 0, 0.025, 0, 0]), ref, limits)
    assert p.code == "drift" and p.channel == 3 and "v3 drifted +25.0 mV" in p.text


# -- the simulated tunnel ------------------------------------------------------------------------------
def test_the_scripted_turntable_sets_the_simulated_tunnel():
    async def go():
        clock = VirtualClock()
        stand = TunnelStand(clock, spin_up_s=0.3)
        daq = SimDaq(stand, np.random.default_rng(0))
        daq.start()
        out = []
        for speed, angle in ((3.0, 90.0), (4.0, 200.0)):
            stand.set(speed, angle)
            t0 = clock.now()
            first = None
            while clock.now() < t0 + 3.0:
                await clock.sleep_until(clock.now() + 0.025)
                block = await daq.read_new()
                first = block if first is None else first
            out.append((first.truth_air_rel_flu_m_s[0], block.truth_air_rel_flu_m_s[-1]))
        return out

    (start1, end1), (start2, end2) = asyncio.run(go())
    assert np.allclose(end1, [0.0, 3.0, 0.0], atol=1e-3)  # flow toward +y of the MAST: 90 deg
    assert np.hypot(*start1[:2]) < 0.3  # spinning up from still air
    assert np.degrees(np.arctan2(end2[1], end2[0])) % 360 == pytest.approx(200.0)
    assert np.hypot(*end2[:2]) == pytest.approx(4.0, abs=1e-3)
    assert np.hypot(*start2[:2]) == pytest.approx(3.0, abs=0.3)  # from 3 m/s toward 4


# -- bad input: exit 2, nothing written -----------------------------------------------------------------
def _bad_runs(tmp):
    (tmp / "plan_nan.toml").write_text("speeds_m_s = [1.0, nan]\nangles_deg = [0.0]\n")
    (tmp / "existing.csv").write_text("not a sweep\n")
    (tmp / "adir").mkdir()
    sim = ["--daq", "sim", "--yes", "--speeds", "1", "2", "--angles", "0"]
    out = ["--out", str(tmp / "o.csv")]
    return [
        (["--plan", str(tmp / "plan_nan.toml"), "--daq", "sim", *out], "speeds_m_s[1]: not finite: nan"),
        (["--plan", str(tmp / "nope.toml"), "--daq", "sim", *out], "--plan"),
        (["--daq", "sim", *out], "no plan: give --plan"),
        ([*sim[:3], "--speeds", "1", "nan", "--angles", "0", *out], "speeds_m_s[1]: not finite"),
        (["--daq", "foo", "--speeds", "1", "2", "--angles", "0", *out], "unknown DAQ 'foo'"),
        (["--daq", "none", "--speeds", "1", "2", "--angles", "0", *out], "--daq none records nothing"),
        (["--daq", "mcc118:x", "--speeds", "1", "2", "--angles", "0", *out], "address must be an integer"),
        (
            ["--daq", "replay:" + str(tmp / "none.npy"), "--speeds", "1", "2", "--angles", "0", *out],
            "no such file",
        ),
        (["--daq", "mcc118", "--yes", "--speeds", "1", "2", "--angles", "0", *out], "needs --set-command"),
        (
            ["--daq", "mcc118", "--seed", "3", "--speeds", "1", "2", "--angles", "0", *out],
            "only with --daq sim",
        ),
        ([*sim, "--set-command", "no-such-program-xyz {speed}", *out], "no such program"),
        ([*sim, "--set-command", "true {sped}", *out], "the placeholders are {speed} and {angle} only"),
        ([*sim, "--out", str(tmp / "adir")], "is a directory"),
        ([*sim, "--out", str(tmp / "no" / "o.csv")], "does not exist"),
        ([*sim, "--out", str(tmp / "existing.csv")], "is not a sweep this command recorded"),
        (["--daq", "mcc118", "--speeds", "1", "2", "--angles", "0", *out], "needs MCC's daqhats library"),
    ]


def test_bad_input_exits_2_naming_the_problem_and_writes_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "daqhats", None)  # no MCC library on this machine
    for argv, message in _bad_runs(tmp_path):
        before = sorted(p.name for p in tmp_path.rglob("*"))
        rc, cap = record(argv, capsys)
        assert rc == 2, (argv, cap.err)
        assert message in " ".join(cap.err.split()), (argv, cap.err)
        assert sorted(p.name for p in tmp_path.rglob("*")) == before, argv


# -- a recorded sweep, trained and evaluated ------------------------------------------------------------
def test_record_train_evaluate_reaches_the_papers_accuracy_on_held_out_stations(tmp_path, capsys):
    """A grid recorded from the simulated tunnel (--daq sim --yes), ``sensor train`` on it, and
    ``sensor evaluate`` on another recorded sweep of other stations (off the grid, another run of the
    unit): the paper's errors (1.6 / 5.0 deg, 0.14 / 0.36 m/s) are met."""
    train, test, model = tmp_path / "train.csv", tmp_path / "test.csv", tmp_path / "model"
    t0 = time.perf_counter()
    rc, cap = record(
        [
            "--out",
            str(train),
            "--daq",
            "sim",
            "--yes",
            "--speeds",
            "1.3:5.0:10",
            "--angles",
            "0:360:5",
            *FAST,
        ],
        capsys,
    )
    record_s = time.perf_counter() - t0
    assert rc == 0, cap.err
    assert "720 of 720 stations, 7200 rows" in " ".join(cap.out.split())
    rc, cap = record(
        [
            "--out",
            str(test),
            "--daq",
            "sim",
            "--yes",
            "--seed",
            "1",
            "--speeds",
            "1.5",
            "2.1",
            "2.9",
            "3.6",
            "4.4",
            "4.9",
            "--angles",
            "2.5:360:15",
            *FAST,
        ],
        capsys,
    )
    assert rc == 0, cap.err
    assert read_calibration_csv(train).speed_m_s.shape == (7200,)
    assert (
        main(
            [
                "sensor",
                "train",
                str(train),
                "--out",
                str(model),
                "--epochs",
                "300",
                "--seed",
                "0",
                "--no-progress",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert main(["sensor", "evaluate", str(model), str(test), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n_samples"] == 1440 and result["in_range_fraction"] == 1.0
    assert result["meets_paper_targets"], result["network"]
    net = result["network"]
    assert net["angle_mean_deg"] < 1.0 and net["speed_mean_m_s"] < 0.05  # measured 0.70 deg, 0.025 m/s
    print(f"recorded the 720-station training sweep in {record_s:.1f} s")


def test_the_csv_is_the_format_sensor_train_reads(tmp_path, capsys):
    out = tmp_path / "s.csv"
    rc, _ = record(
        [
            "--out",
            str(out),
            "--daq",
            "sim",
            "--yes",
            "--speeds",
            "0",
            "2",
            "--angles",
            "0",
            "350",
            "--rows-per-station",
            "3",
            *FAST,
        ],
        capsys,
    )
    assert rc == 0
    data = read_calibration_csv(out)
    again = write_calibration_csv(
        CalibrationData(data.speed_m_s, data.angle_deg, data.volts, "x"), tmp_path / "w.csv"
    )
    assert out.read_bytes() == again.read_bytes()  # byte for byte what write_calibration_csv writes
    assert stations_in(out) == {(0.0, 0.0): 3, (0.0, 350.0): 3, (2.0, 0.0): 3, (2.0, 350.0): 3}
    lines = [json.loads(x) for x in state_path_of(out).read_text().splitlines()]
    assert [e["event"] for e in lines] == [
        "start",
        "session",
        "reference",
        "station",
        "station",
        "reference",
        "station",
        "station",
        "complete",
    ]


# -- resume, interruption, a changed plan ----------------------------------------------------------------
def _journal(out):
    return [json.loads(x) for x in state_path_of(out).read_text().splitlines()]


def test_ctrl_c_keeps_what_was_recorded_and_the_same_command_continues(tmp_path, capsys):
    """A real Ctrl-C (SIGINT) to the command while a scripted turntable moves; then the same command."""
    out = tmp_path / "s.csv"
    argv = ["--out", str(out), "--daq", "sim", "--yes", "--speeds", "1.5", "3", "--angles", "0:360:60", *FAST]
    cmd = [
        sys.executable,
        "-m",
        "flowdrone_app.cli",
        "sensor",
        "record",
        "--no-progress",
        *argv,
        "--set-command",
        "sleep 0.1",
    ]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if state_path_of(out).exists() and sum(e["event"] == "station" for e in _journal(out)) >= 3:
                break
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    done = sum(e["event"] == "station" for e in _journal(out))
    assert 3 <= done < 12 and "interrupted" in err and f"{done} of 12 stations" in " ".join(err.split())
    assert sum(stations_in(out).values()) == 10 * done  # every kept station whole, nothing else
    rc, cap = record([*argv, "--set-command", "sleep 0.1"], capsys)
    assert rc == 0, cap.err
    assert f"recorded {12 - done} stations" in cap.out
    assert sorted(stations_in(out).values()) == [10] * 12  # each station once


def test_a_station_cut_off_by_a_crash_is_dropped_and_recorded_again(tmp_path, capsys):
    out = tmp_path / "s.csv"
    argv = ["--out", str(out), "--daq", "sim", "--yes", "--speeds", "1.5", "3", "--angles", "0", "180", *FAST]
    assert record(argv, capsys)[0] == 0
    lines = state_path_of(out).read_text().splitlines(keepends=True)
    last_station = max(i for i, x in enumerate(lines) if json.loads(x)["event"] == "station")
    state_path_of(out).write_text("".join(lines[:last_station]) + '{"event":"stat')  # a line half written
    with out.open("r+b") as f:  # the last station's rows reached the CSV, and half a row more
        f.seek(0, 2)
        f.write(b"3.000000,180.0000")
    rc, cap = record(argv, capsys)
    assert rc == 0, cap.err
    assert "a station the last run did not finish" in cap.err and "recorded 1 stations" in cap.out
    assert sorted(stations_in(out).values()) == [10] * 4


def test_a_changed_plan_or_daq_or_edited_csv_is_refused(tmp_path, capsys):
    out = tmp_path / "s.csv"
    argv = ["--out", str(out), "--daq", "sim", "--yes", "--speeds", "1.5", "3", "--angles", "0", "180", *FAST]
    assert record(argv, capsys)[0] == 0
    assert record(argv, capsys)[1].out.count("already complete") == 1
    before = out.read_bytes()
    cases = [
        (
            ["--angles", "0", "90"],
            "complete sweep (4 of 4 stations recorded) of another plan (changed: angles_deg)",
        ),
        (["--record-s", "0.02"], "of another plan (changed: record_s)"),
        (["--serial", "2"], "from another DAQ (serial 1 -> 2)"),
    ]
    for extra, message in cases:
        rc, cap = record([*argv, *extra], capsys)
        assert rc == 2 and message in " ".join(cap.err.split()), cap.err
        assert "delete s.csv and s.csv.state.jsonl to start over" in " ".join(cap.err.split())
    assert out.read_bytes() == before
    # the checks may change (an operator relaxing a limit to finish a sweep); a partial sweep resumes
    lines = state_path_of(out).read_text().splitlines(keepends=True)
    state_path_of(out).write_text("".join(x for x in lines if json.loads(x)["event"] != "complete"))
    rc, cap = record([*argv, "--max-rerecords", "5"], capsys)
    assert rc == 0
    out.write_bytes(before.replace(b"1.500000", b"1.600000", 1))
    rc, cap = record(argv, capsys)
    assert rc == 2 and "SHA-256 differs" in cap.err


def test_a_daq_that_stops_mid_sweep_keeps_the_stations_recorded(tmp_path, capsys):
    """A replayed DAQ recording that runs out mid-sweep: a DAQ error, exit 1, the stations kept."""
    rec = DaqRecorder(tmp_path / "r.daq.npy")
    volts = _good_volts(1000)
    for k in range(40):
        rec.append(
            DaqBlock(seq=k, t_s=np.arange(k * 25 + 1, k * 25 + 26) / 1000, volts=volts[k * 25 : k * 25 + 25])
        )
    rec.close()
    out = tmp_path / "s.csv"
    argv = [
        "--out",
        str(out),
        "--daq",
        f"replay:{tmp_path / 'r.daq.npy'}",
        "--yes",
        "--set-command",
        "true",
        "--speeds",
        "1",
        "2",
        "--angles",
        "0:360:90",
    ]
    rc, cap = record(
        [
            *argv,
            "--settle-s",
            "0.1",
            "--speed-settle-s",
            "0.1",
            "--record-s",
            "0.1",
            "--reference-every",
            "0",
        ],
        capsys,
    )
    assert rc == 1
    err = " ".join(cap.err.split())
    assert "DAQ error during station" in err and "no samples from the DAQ (replay)" in err
    done = sum(e["event"] == "station" for e in _journal(out))
    assert done >= 3 and f"{done} of 8 stations ({100 * done} rows) are kept" in err


# -- a fake MCC118 board: the hardware, with a synthetic MAST on its inputs ------------------------------
ScanRead = namedtuple(
    "ScanRead", ["running", "hardware_overrun", "buffer_overrun", "triggered", "timeout", "data"]
)
HatInfo = namedtuple("HatInfo", ["address", "id", "version", "product_name"])


class FakeMastBoard:
    """An MCC118 whose five inputs see a synthetic MAST unit in the tunnel that the ``--set-command``
    script last set (it appends ``speed angle`` to ``tunnel_log``); ``faults[(speed, angle)]`` is what
    goes wrong on each attempt at that station: ``frozen:C`` or ``saturated:C``."""

    tunnel_log: ClassVar[Path] = Path("tunnel.log")
    faults: ClassVar[dict] = {}

    def __init__(self, address):
        self.mast = SyntheticMast.unit(np.random.default_rng(5))
        self.t0 = None
        self.produced = 0

    def a_in_scan_start(self, channel_mask, samples_per_channel, sample_rate_per_channel, options):
        assert channel_mask == 0b11111 and sample_rate_per_channel == 1000.0
        self.t0 = time.monotonic()

    def _tunnel(self):
        lines = self.tunnel_log.read_text().split("\n")[:-1] if self.tunnel_log.exists() else []
        if not lines:
            return 0.0, 0.0, None
        speed, angle = (float(x) for x in lines[-1].split())
        attempt = lines.count(lines[-1])
        faults = self.faults.get((speed, angle), [])
        return speed, angle, faults[attempt - 1] if attempt <= len(faults) else None

    def a_in_scan_read_numpy(self, samples_per_channel, timeout):
        assert samples_per_channel == -1 and timeout == 0
        n = int((time.monotonic() - self.t0) * 1000) - self.produced
        if n <= 0:
            return ScanRead(True, False, False, True, False, np.zeros(0))
        speed, angle, fault = self._tunnel()
        v = self.mast.sample_steady(speed, np.radians(angle), n)
        if fault:
            kind, c = fault.split(":")
            v[:, int(c) - 1] = 1.8847656 if kind == "frozen" else 9.9951172
        self.produced += n
        return ScanRead(True, False, False, True, False, v.reshape(-1))

    def a_in_scan_stop(self):
        pass

    def a_in_scan_cleanup(self):
        pass


@pytest.fixture
def fake_mcc118(monkeypatch, tmp_path):
    mod = types.ModuleType("daqhats")
    mod.mcc118 = FakeMastBoard
    mod.HatIDs = types.SimpleNamespace(MCC_118=0x0142)
    mod.OptionFlags = types.SimpleNamespace(DEFAULT=0, CONTINUOUS=0x8)
    mod.hat_list = lambda filter_by_id=0: [HatInfo(0, 0x0142, 1, "MCC 118")]
    monkeypatch.setitem(sys.modules, "daqhats", mod)
    monkeypatch.setattr(FakeMastBoard, "tunnel_log", tmp_path / "tunnel.log")
    monkeypatch.setattr(FakeMastBoard, "faults", {})
    code = "import sys; open(sys.argv[1], 'a').write(sys.argv[2] + ' ' + sys.argv[3] + '\\n')"
    script = f'{sys.executable} -c "{code}"'
    return FakeMastBoard, f"{script} {tmp_path / 'tunnel.log'} {{speed}} {{angle}}"


MCC = [
    "--speeds",
    "1.5",
    "3",
    "--angles",
    "0",
    "120",
    "240",
    "--settle-s",
    "0.05",
    "--speed-settle-s",
    "0.1",
    "--record-s",
    "0.15",
]


def test_mcc118_frozen_and_saturated_channels_are_caught_and_recorded_again(tmp_path, capsys, fake_mcc118):
    board, set_command = fake_mcc118
    board.faults = {(1.5, 120.0): ["frozen:3"], (3.0, 0.0): ["saturated:2", "saturated:2"]}
    out = tmp_path / "s.csv"
    rc, cap = record(
        ["--out", str(out), "--daq", "mcc118", "--yes", "--set-command", set_command, *MCC], capsys
    )
    assert rc == 0, cap.err
    err = " ".join(cap.err.split())
    assert "station 2 (1.5 m/s, 120 deg): v3 frozen: all" in err and "recording it again (1/2)" in err
    assert "station 4 (3 m/s, 0 deg): v2 saturated: 150 of 150 samples at the ADC's rail" in err
    assert "recording it again (2/2)" in err
    attempts = {e["index"]: e["attempts"] for e in _journal(out) if e["event"] == "station"}
    assert attempts == {0: 1, 1: 2, 2: 1, 3: 3, 4: 1, 5: 1}
    data = read_calibration_csv(out)
    assert len(data) == 6 * 150 and np.ptp(data.volts[:, 2]) > 0 and data.volts.max() < 9.9


def test_mcc118_a_station_that_stays_bad_fails_with_its_reason_then_resumes(tmp_path, capsys, fake_mcc118):
    board, set_command = fake_mcc118
    board.faults = {(1.5, 240.0): ["saturated:5"] * 3}
    out = tmp_path / "s.csv"
    argv = ["--out", str(out), "--daq", "mcc118", "--yes", "--set-command", set_command, *MCC]
    rc, cap = record(argv, capsys)
    err = " ".join(cap.err.split())
    assert rc == 1
    assert "sweep stopped: station 3 (1.5 m/s, 240 deg) failed its checks 3 times: v5 saturated" in err
    assert "2 of 6 stations (300 rows) are kept" in err
    failed = [e for e in _journal(out) if e["event"] == "failed"]
    assert failed[0]["index"] == 2 and "v5 saturated" in failed[0]["reason"]
    board.faults = {}  # the connector reseated: the same command goes on from station 3
    rc, cap = record(argv, capsys)
    assert rc == 0, cap.err
    assert sorted(stations_in(out).values()) == [150] * 6


def test_skip_failed_goes_on_and_a_rerun_records_what_was_skipped(tmp_path, capsys, fake_mcc118):
    board, set_command = fake_mcc118
    board.faults = {(1.5, 0.0): ["frozen:1"] * 2}
    out = tmp_path / "s.csv"
    argv = [
        "--out",
        str(out),
        "--daq",
        "mcc118",
        "--yes",
        "--set-command",
        set_command,
        "--max-rerecords",
        "1",
        *MCC,
    ]
    rc, cap = record([*argv, "--skip-failed"], capsys)
    assert rc == 1 and "station 1 failed: v1 frozen" in " ".join(cap.out.split())
    assert "run the same command again" in cap.out
    rc, cap = record(argv, capsys)
    assert rc == 0 and "recorded 1 stations" in cap.out


# -- the operator ----------------------------------------------------------------------------------------
class Answers:
    def __init__(self, *answers):
        self.answers, self.prompts = list(answers), []

    def __call__(self, prompt):
        self.prompts.append(prompt)
        if not self.answers:
            raise EOFError
        return self.answers.pop(0)


class FreezeOnce:
    """A DAQ around the simulated one whose channel 2 freezes during the ``which``-th reading."""

    def __init__(self, inner, which):
        self.inner, self.name, self.which, self.readings = inner, "sim", which, 0

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        return None

    def start(self):
        self.inner.start()

    async def read_new(self):
        block = await self.inner.read_new()
        if self.readings == self.which and block.n:
            block.volts[:, 1] = 1.75
        return block


def _run_operator(tmp_path, answers, which=-1, stations=2):
    plan = plan_from_mapping(
        {
            "speeds_m_s": [1.5, 3.0],
            "angles_deg": [0.0, 180.0][: stations // 2],
            "settle_s": 0.2,
            "speed_settle_s": 0.5,
            "record_s": 0.15,
            "reference_every": 0,
        },
        "test",
    )
    clock = VirtualClock()
    stand = TunnelStand(clock)
    daq = FreezeOnce(SimDaq(stand, np.random.default_rng(0)), which)
    out = tmp_path / "s.csv"
    files = SweepFiles(out, plan, {"daq": "sim"}).check()

    class Counting(SimTunnelSetter):
        async def set(self, station, number):
            daq.readings += 1
            return await super().set(station, number)

    async def go():
        async with daq:
            daq.start()
            files.open()
            try:
                rec = SweepRecorder(
                    plan,
                    files,
                    daq,
                    clock,
                    [OperatorPrompt(answers), Counting(stand)],
                    answers,
                    progress=False,
                )
                return await rec.run()
            finally:
                files.close()

    return asyncio.run(go()), out


def test_the_operator_is_asked_and_a_measured_speed_labels_the_rows(tmp_path):
    answers = Answers("", "2.97")
    result, out = _run_operator(tmp_path, answers)
    assert result.complete and len(answers.prompts) == 2
    assert answers.prompts[0] == (
        "station 1/2: set the tunnel to 1.5 m/s, turntable to 0 deg, press Enter "
        "(or type the measured speed, m/s); q stops: "
    )
    assert sorted(stations_in(out)) == [(1.5, 0.0), (2.97, 0.0)]
    # a typo far from the plan is typed twice to be kept; a word is asked again
    (tmp_path / "b").mkdir()
    answers = Answers("fast", "1.4", "15", "4.5", "4.5")
    result, out = _run_operator(tmp_path / "b", answers)
    assert result.complete and sorted(stations_in(out)) == [(1.4, 0.0), (4.5, 0.0)]
    assert answers.prompts[1].startswith("not a speed: 'fast'")
    assert (
        answers.prompts[3]
        == "15 m/s is far from the planned 3 m/s: type it again to keep it, or another speed: "
    )


def test_the_operator_chooses_to_record_again_keep_or_quit(tmp_path):
    for d in "abcd":
        (tmp_path / d).mkdir()
    answers = Answers("", "r", "", "")  # station 1 frozen: record it again; then fine
    result, out = _run_operator(tmp_path / "a", answers, which=1)
    assert (
        result.complete
        and answers.prompts[1] == "station 1/2: [r]ecord again (Enter), [k]eep anyway, [s]kip, [q]uit: "
    )
    assert [e["attempts"] for e in _journal(out) if e["event"] == "station"] == [2, 1]
    answers = Answers("", "k", "")  # kept anyway: the journal says despite what
    result, out = _run_operator(tmp_path / "b", answers, which=1)
    kept = next(e for e in _journal(out) if e["event"] == "station")
    assert "v2 frozen" in kept["kept_despite"][0]
    with pytest.raises(SweepStopped, match="operator's request"):
        _run_operator(tmp_path / "c", Answers("", "q"), which=1)
    with pytest.raises(SweepStopped, match="end of input"):
        _run_operator(tmp_path / "d", Answers())


def test_a_daq_error_stops_the_sweep_and_keeps_the_stations(tmp_path):
    class Breaks(FreezeOnce):
        async def read_new(self):
            if self.readings == 2:
                raise DaqError("MCC118 at address 0: the scan stopped")
            return await self.inner.read_new()

    plan = plan_from_mapping(
        {"speeds_m_s": [1.5, 3.0], "angles_deg": [0.0], "settle_s": 0.1, "record_s": 0.05}, "t"
    )
    clock = VirtualClock()
    stand = TunnelStand(clock)
    daq = Breaks(SimDaq(stand, np.random.default_rng(0)), -1)
    files = SweepFiles(tmp_path / "s.csv", plan, {"daq": "sim"}).check()

    class Counting(SimTunnelSetter):
        async def set(self, station, number):
            daq.readings += 1
            return await super().set(station, number)

    async def go():
        async with daq:
            daq.start()
            files.open()
            try:
                await SweepRecorder(plan, files, daq, clock, [Counting(stand)], None, progress=False).run()
            finally:
                files.close()

    with pytest.raises(
        SweepStopped,
        match="DAQ error while waiting to record station 1/2: MCC118 at address 0: the scan stopped",
    ):
        asyncio.run(go())
    assert (tmp_path / "s.csv").read_text() == "speed_m_s,angle_deg,v1,v2,v3,v4,v5\n"  # the reference only


def test_a_run_that_recorded_nothing_is_no_obstacle(tmp_path, capsys):
    """Stopped before its first station (the files hold the header and the plan only): the next run
    starts anew, whatever its plan; nothing is lost."""
    out = tmp_path / "s.csv"
    plan = plan_from_mapping({"speeds_m_s": [1.0, 2.0], "angles_deg": [0.0]}, "t")
    files = SweepFiles(out, plan, {"daq": "sim", "serial": 1, "seed": 0}).check()
    files.open()
    files.close()
    assert out.read_text() == "speed_m_s,angle_deg,v1,v2,v3,v4,v5\n" and state_path_of(out).exists()
    rc, cap = record(
        ["--out", str(out), "--daq", "sim", "--yes", "--speeds", "1", "3", "--angles", "90", *FAST], capsys
    )
    assert rc == 0, cap.err
    assert sorted(stations_in(out)) == [(1.0, 90.0), (3.0, 90.0)]
    assert _journal(out)[0]["plan"]["speeds_m_s"] == [1.0, 3.0]
