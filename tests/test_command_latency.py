"""The command link's latency, measured in the loop (``core.command_latency``), and what a late link does:
offboard ends (Hold, flown onboard) within a second, whoever flies; a normal flight never reads late."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowdrone_app.cli import main
from flowdrone_app.core.command_latency import LATE_LINK_S, CommandLatencyEstimator, LateLinkJudge

DT = 0.025


def _rates(n: int, seed: int = 0) -> np.ndarray:
    """Body-rate commands as a controller in gusts makes them: smooth, 0.1-0.3 rad/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    return np.stack(
        [
            0.2 * np.sin(2 * np.pi * 0.7 * t) + 0.02 * rng.standard_normal(n),
            0.15 * np.cos(2 * np.pi * 1.1 * t),
        ],
        1,
    )


def _flown(cmd: np.ndarray, lag_ticks: int) -> np.ndarray:
    """What a rate loop flies: the command ``lag_ticks`` later, through a one-tick lag."""
    out = np.zeros_like(cmd)
    for k in range(len(cmd)):
        src = cmd[max(0, k - lag_ticks)]
        out[k] = 0.5 * out[k - 1] + 0.5 * src if k else src
    return out


@pytest.mark.parametrize("lag_ticks", [1, 4, 12, 16])
def test_the_lag_is_found(lag_ticks):
    est = CommandLatencyEstimator(DT)
    cmd = _rates(200)
    meas = _flown(cmd, lag_ticks)
    for c, m in zip(cmd, meas, strict=True):
        est.update(np.r_[c, 0.0], np.r_[m, 0.0])
    e = est.estimate()
    assert e is not None and not e.not_followed
    assert abs(e.latency_s - lag_ticks * DT) <= 2 * DT, e


def test_a_quiet_hover_and_a_short_record_judge_nothing():
    est = CommandLatencyEstimator(DT)
    for _ in range(10):
        est.update(np.array([0.1, 0.1, 0.0]), np.array([0.1, 0.1, 0.0]))
    assert est.estimate() is None  # not a full record yet
    for _ in range(100):
        est.update(np.array([0.01, -0.01, 0.0]), np.array([0.01, -0.01, 0.0]))
    assert est.estimate() is None  # commands too small to line up


def test_commands_that_jump_every_tick_are_not_taken_for_a_late_link():
    """Fallbacks taking turns tick by tick (an intermittent DAQ): the rate loop cannot follow the jumps,
    and no lag is read into them."""
    judge = LateLinkJudge(DT)
    cmd = _rates(300)
    cmd[::2] += 0.25  # every other tick another controller's command
    meas = _flown(cmd, 1)
    assert all(judge.observe(np.r_[c, 0.0], np.r_[m, 0.0]) == "" for c, m in zip(cmd, meas, strict=True))
    assert judge.max_latency_s < LATE_LINK_S


def test_a_late_link_is_judged_after_four_ticks_and_a_non_finite_tick_starts_again():
    judge = LateLinkJudge(DT)
    cmd = _rates(300)
    meas = _flown(cmd, 12)
    verdicts = [judge.observe(np.r_[c, 0.0], np.r_[m, 0.0]) for c, m in zip(cmd, meas, strict=True)]
    first = next(k for k, v in enumerate(verdicts) if v)
    assert "commands flown 0.3" in verdicts[first] and first < 80  # a full record (1.6 s) and 4 ticks
    judge.observe(np.array([np.nan, 0.0, 0.0]), np.zeros(3))
    assert judge.estimator.estimate() is None


def _fly(tmp_path, capsys, *args):
    rc = main(["fly", "--no-dashboard", "--json", "--log-dir", str(tmp_path), *args])
    return rc, json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("controller", ["baseline", "wind-unaware", "wind-aware", "wind-feedforward"])
def test_a_delayed_link_ends_offboard_within_two_seconds_whoever_flies(tmp_path, capsys, controller):
    """Setpoints 0.3 s late from t = 14 s: without the judge every controller, the baseline included,
    was ended by the envelope 3-5 s later at 60-100 deg of tilt (docs/RELIABILITY.md)."""
    rc, res = _fly(tmp_path, capsys, "--controller", controller, "--inject-fault", "link:delayed@14:5")
    env = res["envelope"]
    assert rc == 1 and env["terminated"].startswith("command link late: commands flown")
    assert 14.0 < env["terminated_at_s"] < 16.0  # the baseline commands least: it takes longest
    assert res["loop"]["command_latency_max_s"] >= LATE_LINK_S
    _, unfaulted = _fly(tmp_path, capsys, "--controller", "baseline")
    assert res["metrics"]["max_error_m"] <= unfaulted["metrics"]["max_error_m"] + 0.2  # the fault goal


@pytest.mark.parametrize("controller", ["baseline", "wind-unaware", "wind-aware", "wind-model-observer"])
@pytest.mark.parametrize(
    "extra", [[], ["--set", "mission.peak_speed_m_s=9"], ["--set", "sim.estimate_errors=ekf2"]]
)
def test_a_normal_flight_never_reads_late(tmp_path, capsys, controller, extra):
    rc, res = _fly(tmp_path, capsys, "--controller", controller, *extra)
    assert (
        rc == 0
        and res["loop"]["command_latency_max_s"] < LATE_LINK_S
        and res["loop"]["command_late_ticks"] == 0
    )
