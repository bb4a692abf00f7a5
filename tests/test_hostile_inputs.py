"""Inputs an attacker or a careless operator gives: each ends in exit 2 (or 1) with the file, field or
value named, never in a traceback; nothing is written before every check has passed; a drill that
cannot fire is refused, and one that never fired is not counted as passed (issue 24)."""

from __future__ import annotations

import json
import socket
from pathlib import Path

import pytest

from flowdrone_app.campaign.reliability import reliability_table
from flowdrone_app.campaign.spec import load_campaign
from flowdrone_app.cli import main
from flowdrone_app.config.loader import ConfigError, load_config
from flowdrone_app.core.faults import Fault, FaultSpecError
from flowdrone_app.models.policy import PolicyError, ResidualPolicy, shipped_policy_dir
from flowdrone_app.sensor_record import RecordError, check_set_command, substitute

DEEP = 100_000


def _fly(tmp_path: Path, capsys, *args: str) -> tuple[int, str, str]:
    rc = main(["fly", "--no-dashboard", "--log-dir", str(tmp_path / "logs"), *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _no_log(tmp_path: Path) -> bool:
    return not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


# --- nesting and sizes ------------------------------------------------------------------------------
def test_a_config_nested_100000_deep_is_refused_naming_the_file(tmp_path, capsys):
    cfg = tmp_path / "deep.toml"
    cfg.write_text("[sim]\nseed = " + "[" * DEEP + "]" * DEEP + "\n")
    rc, _, err = _fly(tmp_path, capsys, "--config", str(cfg))
    assert rc == 2 and str(cfg) in err and "nested too deep" in err and "Traceback" not in err
    assert _no_log(tmp_path)
    ok = tmp_path / "ok.toml"
    ok.write_text("[sim]\nseed = " + "[" * 40 + "1" + "]" * 40 + "\n")  # parses, still too deep
    with pytest.raises(ConfigError, match="nested more than 32 levels"):
        load_config([ok])


def test_a_campaign_nested_100000_deep_is_refused(tmp_path):
    camp = tmp_path / "deep.toml"
    camp.write_text('name = "x"\ncontrollers = ["baseline"]\nseeds = ' + "[" * DEEP + "]" * DEEP + "\n")
    with pytest.raises(ConfigError, match="nested too deep"):
        load_campaign(camp)


def test_a_policy_card_nested_100000_deep_is_refused(tmp_path):
    import shutil

    d = tmp_path / "pol"
    shutil.copytree(shipped_policy_dir("wind-unaware"), d)
    (d / "card.json").write_text('{"x": ' + "[" * DEEP + "]" * DEEP + "}")
    with pytest.raises(PolicyError, match=r"card\.json: nested too deep"):
        ResidualPolicy.load(d)


def test_an_oversized_config_is_refused(tmp_path):
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * 1_100_000 + "\n")
    with pytest.raises(ConfigError, match="an input file is at most"):
        load_config([big])


# --- campaign counts and seeds ------------------------------------------------------------------------
def _campaign(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "c.toml"
    p.write_text('name = "c"\nmission = "hover-gust"\n' + body)
    return p


@pytest.mark.parametrize(
    ("seeds", "why"),
    [
        ("{count = 100000000}", "less than or equal to 10000"),
        ("[]", "at least 1 item"),  # a campaign of no flights is no campaign
        ("[1180591620717411303424]", "less than or equal to 9223372036854775807"),  # 2**70
        ("{count = 10, first = 9223372036854775800}", "above 9223372036854775807"),
    ],
)
def test_campaign_seeds_are_bounded_as_fly_bounds_them(tmp_path, seeds, why):
    camp = _campaign(tmp_path, f'controllers = ["baseline"]\nseeds = {seeds}\n')
    with pytest.raises(ConfigError, match=why):
        load_campaign(camp)


def test_a_campaign_of_too_many_flights_is_refused_before_expanding(tmp_path):
    conds = "\n".join(f'c{i} = ["mission.peak_speed_m_s={3 + i % 5}"]' for i in range(20))
    camp = _campaign(
        tmp_path,
        'controllers = ["baseline", "wind-feedforward", "disturbance-observer", "wind-model-observer",'
        ' "wind-aware", "wind-unaware"]\nseeds = {count = 10000}\n[conditions]\n' + conds + "\n",
    )
    with pytest.raises(ConfigError, match="a campaign is at most 100000"):
        load_campaign(camp)


def test_a_group_policy_that_is_no_policy_is_refused_at_load(tmp_path):
    (tmp_path / "notapolicy").mkdir()
    camp = _campaign(
        tmp_path,
        'controllers = ["wu"]\nseeds = [0]\n[groups.wu]\ncontroller = "wind-unaware"\n'
        'policy = "notapolicy"\n',
    )
    with pytest.raises(ConfigError, match=r"groups\.wu\.policy.*not a usable policy"):
        load_campaign(camp)
    camp = _campaign(
        tmp_path, 'controllers = ["baseline"]\nseeds = [0]\n[groups.baseline]\npolicy = "notapolicy"\n'
    )
    with pytest.raises(ConfigError, match="flies no learned policy"):
        load_campaign(camp)


# --- drills ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "why"),
    [
        (["--inject-fault", "mast:off@100:5"], "when the mission (30 s) is over: it would never fire"),
        (["--inject-fault", "loop:slow@10:1.5"], "real-time clock only"),
        (["--inject-fault", "stall@10:1.5"], "real-time clock only"),
        (["--inject-fault", "policy:off@14:2"], "the baseline controller flies no learned policy"),
        (["--controller", "wind-feedforward", "--inject-fault", "policy:wrong@14:2"], "flies no learned"),
    ],
)
def test_a_drill_that_cannot_fire_is_refused_before_anything_is_written(tmp_path, capsys, args, why):
    rc, _, err = _fly(tmp_path, capsys, *args)
    assert rc == 2 and why in err and "Traceback" not in err, err
    assert _no_log(tmp_path)


@pytest.mark.parametrize("text", ["mast:off@14_0:5", "mast:off@14:5_0", "mast:off@1e1_0:1", "mast:off@ 14:5"])
def test_fault_times_are_plain_numbers(text):
    with pytest.raises(FaultSpecError, match="expected TARGET:TYPE@T:S"):
        Fault.parse(text)
    assert Fault.parse("mast:off@14.5:2e0").at_s == 14.5


def test_a_campaign_skips_a_drill_a_group_lacks_the_target_of_and_refuses_one_after_the_end(tmp_path):
    camp = _campaign(
        tmp_path,
        'controllers = ["baseline", "wind-unaware"]\nseeds = [0]\nfaults = ["none", "policy:off@14:2"]\n',
    )
    c = load_campaign(camp)
    ids = [f.id for f in c.flights]
    assert len(ids) == 3 and not any(i.startswith("baseline") and "policy" in i for i in ids)
    assert c.skipped == (("baseline", "policy:off@14:2", c.skipped[0][2]),)
    assert "no learned policy" in c.skipped[0][2] and c.as_dict()["skipped_drills"][0]["group"] == "baseline"
    late = _campaign(tmp_path, 'controllers = ["baseline"]\nseeds = [0]\nfaults = ["mast:off@31:2"]\n')
    with pytest.raises(ConfigError, match=r"faults.0 = 'mast:off@31:2'.*never fire"):
        load_campaign(late)


def test_a_drill_that_never_fired_is_not_met():
    from flowdrone_app.campaign.reliability import FaultFlight

    def flight(fault, fired, label):
        return FaultFlight(
            id=label, group="wind-aware", controller="wind-aware", seed=0, direction="d000",
            fault_label=label, fault=fault, condition="", outcome="ok", crashed=False, flyaway=False,
            max_error_m=0.05, ticks_to_fallback=None, fallback_on_detection=None, rows=1200, ticks=1200,
            logging_lost=False, fired=fired,
        )  # fmt: skip

    _, rows = reliability_table([flight("", None, "fnone"), flight("policy:off@14:2", False, "fpolicy-off")])
    goal = {r[0]: r[-1] for r in rows}
    assert goal["none"] == "met" and goal["policy:off@14:2"] == "MISSED (never fired: 1)"


def test_a_fired_link_drill_counts_its_effects(tmp_path, capsys):
    rc, out, _ = _fly(
        tmp_path, capsys, "--json", "--controller", "baseline", "--inject-fault", "link:intermittent@14:1"
    )
    res = json.loads(out)
    assert rc == 0
    (f,) = res["faults"]
    assert f["first_active_t_s"] == pytest.approx(14.0, abs=0.05) and f["effects"] == 20  # half of 1 s


# --- the tunnel recorder ------------------------------------------------------------------------------
def test_sensor_record_refuses_a_folder_as_out(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for out in (".", str(tmp_path), "missing/dir/s.csv"):
        argv = ["sensor", "record", "--no-progress", "--daq", "sim", "--yes", "--out", out]
        rc = main([*argv, "--speeds", "1.5", "3", "--angles", "0", "180"])
        err = capsys.readouterr().err
        assert rc == 2 and "--out" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "arg",
    ["{speed.__class__.__init__.__globals__}", "{angle[0]}", "{0}", "{}", "{speed!r}", "{{speed}}", "{spee}"],
)
def test_set_command_placeholders_reach_nothing_but_the_two_numbers(arg):
    with pytest.raises(RecordError, match=r"the placeholders are .speed. and .angle. only"):
        check_set_command(f"echo {arg}")


def test_set_command_fills_the_numbers_with_their_formats():
    assert check_set_command("echo {speed:.2f} at {angle}deg") == ["echo", "{speed:.2f}", "at", "{angle}deg"]
    assert substitute("{speed:.2f}/{angle}", 3.14159, 90.0) == "3.14/90.0"


def test_a_complete_sweep_with_bytes_after_its_end_is_not_called_complete(tmp_path, capsys):
    fast = ["--settle-s", "0.05", "--speed-settle-s", "3", "--record-s", "0.01"]
    out = tmp_path / "s.csv"
    argv = ["sensor", "record", "--no-progress", "--out", str(out), "--daq", "sim", "--yes"]
    argv += ["--speeds", "1.5", "3", "--angles", "0", "180", *fast]
    assert main(argv) == 0
    capsys.readouterr()
    with out.open("ab") as f:
        f.write(b"3.000000,180.0")
    before = out.read_bytes()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and "never recorded" in err and "truncate -s" in err and "already complete" not in err
    assert out.read_bytes() == before


# --- the live page ----------------------------------------------------------------------------------
def test_serve_on_a_port_in_use_writes_nothing(tmp_path, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc, _, err = _fly(tmp_path, capsys, "--serve", f"127.0.0.1:{port}")
    assert rc == 2 and "cannot listen there" in err
    assert _no_log(tmp_path)
