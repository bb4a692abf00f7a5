"""Faults injected as PX4's MAV_CMD_INJECT_FAILURE names them, and what the flight code does about them.

The wrappers are checked on their own (what each fault does to the samples, blocks, actions and
estimates); then each class of fault is flown: no crash, no flyaway, the fallback on the tick the fault
is detected, the error bounded by the baseline's unfaulted flight plus 0.2 m, every log row complete.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.backends.daq import DaqBlock, N_CHANNELS
from flowdrone_app.cli import main
from flowdrone_app.core.faults import Fault, FaultSpecError
from flowdrone_app.core.types import WindEstimate
from flowdrone_app.runtime.fault_injection import FaultInjector, FaultyDaq, FaultyPolicy
from flowdrone_app.runtime.flight_log import COLUMN_NAMES, read_log

# --- the grammar -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expect"),
    [
        ("mast2:stuck@12:5", Fault("mast2", "stuck", 12.0, 5.0)),
        ("daq:overrun@0:0.5", Fault("daq", "overrun", 0.0, 0.5)),
        ("stall@10:1.5", Fault("loop", "slow", 10.0, 1.5)),
        ("link:delayed@3:2", Fault("link", "delayed", 3.0, 2.0)),
    ],
)
def test_faults_parse(text, expect):
    assert Fault.parse(text) == expect


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("mast9:off@1:1", "targets"),
        ("policy:stuck@1:1", "policy fails as off, garbage, wrong, slow"),
        ("mast0:off", "TARGET:TYPE@T:S"),
        ("mast0:off@x:1", "TARGET:TYPE@T:S"),
        ("mast0:off@nan:1", "TARGET:TYPE@T:S"),
        ("mast0:off@1:inf", "TARGET:TYPE@T:S"),
        ("mast0:off@1:0", "S in"),
        ("mast0:off@-1:1", "T must be"),
        ("mast0:off@1:1e9", "S in"),
    ],
)
def test_bad_faults_say_what_is_accepted(text, why):
    with pytest.raises(FaultSpecError, match=why):
        Fault.parse(text)


# --- the wrappers ------------------------------------------------------------------------------------


class _Daq:
    """A DAQ that gives 25 samples a tick of a ramp: channel c of sample k is c + k / 1000."""

    name = "ramp"

    def __init__(self) -> None:
        self.k = 0
        self.seq = 0

    async def __aenter__(self):
        return self

    async def __aexit__(self, *exc):
        return None

    def start(self) -> None:
        return None

    async def read_new(self) -> DaqBlock:
        k = np.arange(self.k, self.k + 25)
        self.k += 25
        self.seq += 1
        volts = np.arange(N_CHANNELS)[None, :] + k[:, None] / 1000.0
        return DaqBlock(self.seq, k / 1000.0, volts)


def _run_daq(faults: list[str], ticks: int = 80) -> list[DaqBlock]:
    inj = FaultInjector(
        tuple(Fault.parse(f) for f in faults), np.random.default_rng(0), np.array([1.0, 0, 0])
    )
    daq = FaultyDaq(_Daq(), inj)
    out = []

    async def go():
        for k in range(ticks):
            inj.t_s = (k + 1) * 0.025
            out.append(await daq.read_new())

    asyncio.run(go())
    return out


def _samples(blocks: list[DaqBlock]) -> tuple[np.ndarray, np.ndarray]:
    t = np.concatenate([b.t_s for b in blocks])
    v = np.concatenate([b.volts for b in blocks])
    return t, v


def test_channel_faults_act_on_their_channel_in_their_window():
    t, v = _samples(_run_daq(["mast2:off@0.5:0.5"]))
    inside = (t >= 0.5) & (t < 1.0)
    assert np.all(v[inside, 2] == 0.0) and np.all(v[~inside, 2] > 1.9)
    assert np.allclose(v[:, [0, 1, 3, 4]], np.arange(N_CHANNELS)[[0, 1, 3, 4]] + t[:, None])
    t, v = _samples(_run_daq(["mast1:stuck@0.5:0.5"]))
    inside = (t >= 0.5) & (t < 1.0)
    assert np.all(v[inside, 1] == pytest.approx(1.499))  # the last sample before the fault
    t, v = _samples(_run_daq(["mast0:delayed@0.5:0.5"]))
    inside = (t >= 0.6) & (t < 1.0)
    assert np.allclose(v[inside, 0], t[inside] - 0.1)  # 100 samples late
    t, v = _samples(_run_daq(["mast:intermittent@0.5:0.5"]))
    inside = (t >= 0.5) & (t < 1.0)
    assert 0.4 < np.isnan(v[inside]).mean() < 0.6 and not np.isnan(v[~inside]).any()
    t, v = _samples(_run_daq(["mast3:wrong@0.5:0.5"]))
    inside = (t >= 0.5) & (t < 1.0)
    assert np.allclose(v[inside, 3], 3 + t[inside] + 0.3)


def test_block_faults_drop_delay_and_flag():
    blocks = _run_daq(["daq:off@0.5:0.5"])
    ticks = np.arange(1, 81) * 0.025
    empty = np.array([b.n == 0 for b in blocks])
    assert np.array_equal(empty, (ticks >= 0.5) & (ticks < 1.0))
    blocks = _run_daq(["daq:delayed@0.5:0.5"])
    t, _ = _samples(blocks)
    assert np.array_equal(t, np.arange(len(t)) / 1000.0)  # nothing lost, nothing reordered
    newest = [b.t_s[-1] if b.n else None for b in blocks]
    late = [ticks[k] - newest[k] for k in range(20, 39) if newest[k] is not None]
    assert late and min(late) >= 0.1 - 1e-9  # what arrives in the window is 0.1 s old
    blocks = _run_daq(["daq:overrun@0.5:0.5"])
    assert [b.overrun for b in blocks] == list((ticks >= 0.5) & (ticks < 1.0))


def test_policy_and_estimator_faults():
    inj = FaultInjector(
        tuple(Fault.parse(f) for f in ["policy:garbage@1:1", "estimator:wrong@3:1"]),
        np.random.default_rng(0),
        np.array([1.0, 0.0, 0.0]),
    )

    class _P:
        layout, residual = "layout", "residual"

        def act(self, obs):
            return np.zeros(4)

    pol = FaultyPolicy(_P(), inj)
    inj.t_s = 0.5
    assert np.all(pol.act(np.zeros(3)) == 0)
    inj.t_s = 1.5
    assert not np.isfinite(pol.act(np.zeros(3))).any()
    est = WindEstimate(
        3.5, np.array([5.0, 0, 0]), np.zeros(3), True, "sensor", history_enu_m_s=np.ones((5, 3))
    )
    inj.t_s = 3.5
    wrong = inj.wind(est)
    assert (
        wrong.valid
        and np.allclose(wrong.wind_enu_m_s, [2.0, 0, 0])
        and np.allclose(wrong.history_enu_m_s[:, 0], -2.0)
    )
    assert [s["effects"] for s in inj.summary()] == [1, 1]


# --- flown -------------------------------------------------------------------------------------------

SHORT = ["--set", "mission.calm_time_s=3", "--set", "mission.gust_time_s=5"]
BASELINE_MAX_M = {}


def _fly(tmp_path: Path, capsys, controller: str, *faults: str) -> tuple[int, dict]:
    args = ["fly", "--no-dashboard", "--json", "--log-dir", str(tmp_path), "--controller", controller, *SHORT]
    for f in faults:
        args += ["--inject-fault", f]
    rc = main(args)
    return rc, json.loads(capsys.readouterr().out) if rc in (0, 1) else {}


def _baseline_max(tmp_path, capsys) -> float:
    if "m" not in BASELINE_MAX_M:
        rc, res = _fly(tmp_path, capsys, "baseline")
        assert rc == 0
        BASELINE_MAX_M["m"] = res["metrics"]["max_error_m"]
    return BASELINE_MAX_M["m"]


SENSOR_FAULTS = [
    "mast2:off@4:2",
    "mast1:stuck@4:3",
    "mast0:garbage@4:2",
    "mast3:wrong@4:2",
    "mast:intermittent@4:2",
    "daq:off@4:2",
    "daq:delayed@4:2",
    "daq:intermittent@4:2",
    "daq:overrun@4:2",
    "estimator:off@4:2",
    "estimator:garbage@4:2",
    "estimator:stuck@4:2",
    "estimator:wrong@4:2",
    "policy:off@4:2",
    "policy:garbage@4:2",
    "policy:wrong@4:2",
    "policy:slow@4:2",
    "link:off@4:0.5",
    "link:delayed@4:2",
    "link:intermittent@4:2",
]


@pytest.mark.parametrize("fault", SENSOR_FAULTS)
def test_the_wind_aware_controller_survives_each_fault(tmp_path, capsys, fault):
    bound = _baseline_max(tmp_path, capsys) + 0.2
    rc, res = _fly(tmp_path, capsys, "wind-aware", fault)
    ticks = 320
    if fault.startswith("policy:wrong"):  # every output at its limit: the policy monitor hands it back
        assert rc == 1 and res["outcome"].startswith("handed back to the baseline at t = 4.0"), res["outcome"]
    elif fault == "link:delayed@4:2" or (fault == "link:off@4:0.5" and rc == 1):  # Hold, for a late link
        assert rc == 1 and "command link late" in res["outcome"], res["outcome"]
        ended = res["envelope"]["terminated_at_s"]
        assert 4.0 < ended < 5.0  # within a second of the link going late
        ticks = round(ended * 40) + 1
    else:
        assert rc == 0 and res["success"], res.get("outcome")
    assert res["metrics"]["max_error_m"] <= bound
    log = read_log(Path(res["log_path"]))
    assert len(log["t_s"]) == res["loop"]["ticks"] == ticks and set(log) == set(COLUMN_NAMES)
    t, valid = np.array(log["t_s"]), np.array(log["wind_est_valid"])
    in_charge, fallback = np.array(log["in_charge"]), np.array(log["fallback"])
    # fallback on the tick the fault is detected: an invalid wind estimate is never flown by the
    # wind-aware policy (in charge: 1 wind-unaware, 0 baseline)
    assert np.all(in_charge[valid == 0] != 2) and np.all(fallback[valid == 0] == 1)
    if fault.startswith("policy") and not fault.startswith("policy:slow"):
        k = int(np.searchsorted(t, 4.0))
        assert in_charge[k + 1] != 2  # a broken policy flies one tick at most
    if fault.startswith("policy:wrong"):
        assert np.all(in_charge[int(np.searchsorted(t, 4.03)) :] == 0)  # the baseline, to the end
    assert res["faults"][0]["effects"] > 0


def test_a_long_link_loss_hands_the_vehicle_to_px4s_failsafe(tmp_path, capsys):
    rc, res = _fly(tmp_path, capsys, "wind-aware", "link:off@4:2")
    assert rc == 1 and res["success"] is False and res["outcome"].startswith("aborted")
    assert "left offboard" in res["outcome"] and "COM_OF_LOSS_T" in res["outcome"]
    log = read_log(Path(res["log_path"]))
    assert 4.9 < log["t_s"][-1] < 5.1  # flown until PX4's failsafe took it (1 s without setpoints)


def test_faults_that_cannot_be_injected_are_refused(tmp_path, capsys):
    assert main(["fly", "--log-dir", str(tmp_path), "--inject-fault", "mast9:off@1:1"]) == 2
    assert "targets" in capsys.readouterr().err
    assert main(["fly", "--log-dir", str(tmp_path), "--daq", "none", "--inject-fault", "mast0:off@1:1"]) == 2
    assert "no DAQ" in capsys.readouterr().err
    rc = main(["fly", "--log-dir", str(tmp_path), "--backend", "mavsdk", "--inject-fault", "link:off@1:1"])
    assert rc == 2 and "sim-vehicle --inject-fault" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # refused before anything was written
