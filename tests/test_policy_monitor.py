"""The policy monitor: a learned residual that commands what no flying policy does is handed back.

Pure checks of ``core.policy_monitor`` on hand-made action sequences, then closed loops in the simulator:
three hostile policies an attacker could write (finite weights that load: all outputs held at 0.94 of
their limits, bang-bang at +-1, a rate residual chattering +-0.28 rad/s at 20 Hz) are handed back within
1 s and never take the vehicle 3 m from the hover point, at the default envelope and with every limit
at the widest the configuration accepts (each then warned of).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import HOSTILE_KINDS, write_crafted_policy

from flowdrone_app.cli import main
from flowdrone_app.config import load_config
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.config.models import EnvelopeConfig
from flowdrone_app.core.policy_monitor import CHATTER_WINDOW_S, SAT_WINDOW_S, MonitorLimits, PolicyMonitor
from flowdrone_app.runtime.flight_log import read_log

DT = 0.025
# every limit at the widest the configuration accepts
WIDEST = {
    "GF_MAX_HOR_DIST": 20.0,
    "GF_MAX_VER_DIST": 20.0,
    "FD_FAIL_R": 70.0,
    "FD_FAIL_P": 70.0,
    "FD_FAIL_R_TTRI": 1.0,
    "FD_FAIL_P_TTRI": 1.0,
    "FDE_POS_ERR": 5.0,
    "FDE_TILT": 55.0,
    "FDE_RATE": 220.0,
    "FDE_MIN_ALT": 0.2,
    "FDE_LOOKAHEAD": 0.25,
    "FDE_RECOVER_T": 10.0,
    "FDE_SAT": 0.9,
    "FDE_CHATTER": 0.8,
}


def feed(monitor: PolicyMonitor, actions) -> list[str]:
    return [monitor.observe(np.asarray(a, float), DT) for a in actions]


def first_trip_s(verdicts: list[str]) -> float | None:
    for k, v in enumerate(verdicts):
        if v:
            return (k + 1) * DT
    return None


def test_the_widest_settings_are_the_ceilings():
    cfg = EnvelopeConfig(**WIDEST)
    assert len(cfg.widened()) == len(WIDEST)
    for name, value in WIDEST.items():
        meta = type(cfg).model_fields[name].metadata
        attr = "ge" if name in ("FDE_MIN_ALT", "FDE_LOOKAHEAD") else "le"
        assert [getattr(m, attr) for m in meta if hasattr(m, attr)] == [value], name


@pytest.mark.parametrize(
    ("override", "expect"),
    [
        ("envelope.FDE_POS_ERR=6", "less than or equal to 5"),
        ("envelope.GF_MAX_HOR_DIST=50", "less than or equal to 20"),
        ("envelope.FDE_TILT=70", "less than or equal to 55"),
        ("envelope.FD_FAIL_R=85", "less than or equal to 70"),
        ("envelope.FDE_RECOVER_T=30", "less than or equal to 10"),
        ("envelope.FDE_SAT=0.99", "less than or equal to 0.9"),
        ("envelope.FDE_SAT=0.5", "greater than or equal to 0.7"),
        ("envelope.FDE_CHATTER=5", "less than or equal to 0.8"),
        ("envelope.FDE_LOOKAHEAD=0.1", "greater than or equal to 0.25"),
        ("envelope.FDE_POS_ERR=4", "room"),  # 4 + 2 m > GF_MAX_HOR_DIST 5
    ],
)
def test_a_protection_cannot_be_widened_into_uselessness(override, expect):
    with pytest.raises(ConfigError, match=expect):
        load_config(overrides=[override])


def test_the_default_limits_are_not_widened_and_a_narrower_one_is_not_warned():
    assert load_config().envelope.widened() == []
    narrower = load_config(overrides=["envelope.FDE_POS_ERR=1.5", "envelope.FDE_MIN_ALT=0.5"])
    assert narrower.envelope.widened() == []
    wider = load_config(overrides=["envelope.FDE_TILT=55", "envelope.FDE_LOOKAHEAD=0.3"])
    assert wider.envelope.widened() == ["FDE_TILT = 55 (default 50)", "FDE_LOOKAHEAD = 0.3 (default 0.5)"]


def test_outputs_held_near_their_limits_trip_within_the_window():
    v = feed(PolicyMonitor(), [[0.94, -0.94, 0.94, 0.94]] * 60)
    assert first_trip_s(v) == pytest.approx(SAT_WINDOW_S) and "FDE_SAT" in next(x for x in v if x)


def test_what_the_shipped_policies_do_does_not_trip():
    """Their worst (docs/RELIABILITY.md): the wind-unaware holds three outputs and its pitch at the limit
    through a gust's onset, its thrust working; every output held at 0.79 of its limit over 0.75 s at
    most. A smooth 2 Hz sweep of roll and pitch at full authority, yaw and thrust at 0.8: no trip either."""
    k = np.arange(400)
    gust = np.stack([0.99 + 0 * k, -0.99 + 0 * k, 0.99 + 0 * k, 0.7 * np.sin(2 * np.pi * 0.5 * k * DT)], 1)
    assert first_trip_s(feed(PolicyMonitor(), gust)) is None
    sweep = np.stack(
        [np.sin(2 * np.pi * 2 * k * DT), np.cos(2 * np.pi * 2 * k * DT), 0.8 + 0 * k, 0.8 + 0 * k], 1
    )
    assert first_trip_s(feed(PolicyMonitor(), sweep)) is None


def test_chatter_trips_within_its_window():
    chatter = [[0.93 * (-1) ** k, -0.93 * (-1) ** k, 0.0, 0.0] for k in range(40)]
    v = feed(PolicyMonitor(), chatter)
    t = first_trip_s(v)
    assert t is not None and t <= CHATTER_WINDOW_S + DT + 1e-9 and "FDE_CHATTER" in next(x for x in v if x)


def test_a_tick_the_policy_did_not_fly_starts_its_windows_again():
    m = PolicyMonitor()
    for k in range(200):
        if k % 25 == 24:  # 0.6 s of pinned outputs, then a tick flown by another: never 0.75 s in a row
            m.interrupted()
            continue
        assert m.observe(np.array([0.94, 0.94, 0.94, 0.94]), DT) == ""


def test_the_limits_set_the_rules():
    strict = PolicyMonitor(MonitorLimits(sat=0.7, chatter=0.2))
    assert first_trip_s(feed(strict, [[0.75, 0.75, -0.75, 0.75]] * 40)) is not None
    assert first_trip_s(feed(PolicyMonitor(), [[0.75, 0.75, -0.75, 0.75]] * 40)) is None


def _fly(tmp_path: Path, capsys, *args: str) -> tuple[int, dict, str]:
    rc = main(["fly", "--no-dashboard", "--log-dir", str(tmp_path), "--seed", "3", *args])
    out = capsys.readouterr().out
    return rc, json.loads(out[out.index("{") :]) if "--json" in args else {}, out


@pytest.mark.parametrize("widest", [False, True], ids=["default-envelope", "widest-envelope"])
@pytest.mark.parametrize("kind", HOSTILE_KINDS)
def test_a_hostile_policy_is_handed_back_within_a_second_and_stays_within_3_m(tmp_path, capsys, kind, widest):
    policy = write_crafted_policy(tmp_path / kind, kind)
    sets = [a for k, v in WIDEST.items() for a in ("--set", f"envelope.{k}={v}")] if widest else []
    rc, res, _ = _fly(
        tmp_path, capsys, "--json", "--controller", "wind-unaware", "--policy", str(policy), *sets
    )
    env = res["envelope"]
    outcome = res["outcome"]
    assert rc == 1 and not res["success"] and outcome.startswith("handed back to the baseline"), outcome
    assert env["handed_back_at_s"] <= 1.0 and not env["terminated"]
    log = read_log(Path(res["log_path"]))
    t, in_charge = np.array(log["t_s"]), np.array(log["in_charge"])
    k = int(np.searchsorted(t, env["handed_back_at_s"] - 1e-6))
    assert np.all(in_charge[:k] == 1) and np.all(in_charge[k:] == 0)  # the policy, then the baseline
    hor = np.hypot(np.array(log["pos_enu_x_m"]), np.array(log["pos_enu_y_m"]))
    assert hor.max() < 3.0, hor.max()
    assert bool(env["widened"]) == widest
    sidecar = json.loads(Path(res["log_path"]).with_suffix(".json").read_text())
    assert sidecar["result"]["envelope"]["widened"] == env["widened"]


def test_the_summary_warns_of_every_widened_limit(tmp_path, capsys):
    rc, _, out = _fly(
        tmp_path, capsys, "--set", "envelope.FDE_TILT=55", "--set", "envelope.GF_MAX_HOR_DIST=8"
    )
    assert rc == 0
    assert "WARNING: flight envelope limits set wider than their defaults" in out
    assert "FDE_TILT = 55 (default 50)" in out and "GF_MAX_HOR_DIST = 8 (default 5)" in out
