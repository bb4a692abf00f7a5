"""Campaigns: the file format, the flight list, resumable parallel runs (local processes and Ray), the report.

Real flights in real worker processes, on a short mission (1 s calm, 2 s gust) with 2 controllers x 2
seeds; one campaign flown straight through is the reference every other run must reproduce.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.campaign import logs
from flowdrone_app.campaign.cli import add_campaign_parsers, cmd_campaign, cmd_report
from flowdrone_app.campaign.executors import make_executor
from flowdrone_app.campaign.report import build_report
from flowdrone_app.campaign.results import FlightData
from flowdrone_app.campaign.runner import config_differences, run_campaign
from flowdrone_app.campaign.spec import (
    KNOWN_CONTROLLERS,
    condition_of_id,
    direction_label,
    draw_sweep,
    flight_id,
    load_campaign,
    parse_campaign,
)
from flowdrone_app.campaign.statistics import PAPER_TABLE_I, aligned_mean, group_stats, representative_flight
from flowdrone_app.campaign.summary import compute
from flowdrone_app.campaign.tables import stats_row, tables_by_direction
from flowdrone_app.config.loader import ConfigError, load_config
from flowdrone_app.core.metrics import AxisMetrics

REPO = Path(__file__).resolve().parents[1]
CAMPAIGNS = REPO / "missions" / "campaigns"
SHORT = """
name = "short"
controllers = ["wind-aware", "baseline"]
seeds = [1, 2]
overrides = ["mission.calm_time_s=1", "mission.gust_time_s=2"]
"""
SHORT_IDS = ["wind-aware_d000_s01", "wind-aware_d000_s02", "baseline_d000_s01", "baseline_d000_s02"]


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _digest(paths: list[Path]) -> dict[str, tuple[str, int]]:
    return {str(p): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) for p in paths}


def _finished_files(out: Path) -> list[Path]:
    files = []
    for fdir in sorted((out / logs.FLIGHTS_DIR).iterdir()):
        log = logs.finished_log(fdir)
        if log is not None:
            files += log.files()
    return files


@pytest.fixture(scope="module")
def short_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _write(tmp_path_factory.mktemp("spec") / "short.toml", SHORT)


@pytest.fixture(scope="module")
def reference(short_file: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """The short campaign flown straight through, and its table.csv."""
    out = tmp_path_factory.mktemp("straight") / "run"
    run = run_campaign(short_file, out, jobs=2, show_progress=False)
    assert run.state == "complete" and run.flown == 4
    report = build_report(out)
    assert not report.problems
    return out, (report.report_dir / "table.csv").read_text()


def _copy(reference: tuple[Path, str], tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(reference[0], dst)
    shutil.rmtree(dst / logs.REPORT_DIR, ignore_errors=True)
    return dst


# --- the file format --------------------------------------------------------------------------------

BAD_SPECS = [
    ('controllers = ["wind-awre"]\nseeds = [1]', "controllers.0", "'wind-awre'"),
    ('controllers = ["baseline"]\nseeds = { count = 0 }', "seeds.count", "0"),
    ('controllers = ["baseline"]\nseeds = [1, -2]', "seeds.1", "-2"),
    ('controllers = ["baseline"]\nseeds = [1, 1]', "seeds", "a seed is listed twice"),
    ('controllers = ["baseline"]\nseeds = [1]\nsedes = 3', "sedes", "unknown field"),
    ('controllers = ["baseline"]\nseeds = [1]\nmission = "orbit"', "mission", "'orbit'"),
    ('controllers = ["baseline"]\nseeds = [1]\ndirections_deg = [90, 90.0]', "directions_deg", "same id"),
    ('controllers = ["baseline"]\nseeds = [1]\noverrides = ["nonsense"]', "overrides.0", "'nonsense'"),
    ('controllers = ["baseline"]\nseeds = [1]\noverrides = ["mission.calm_time_s=-1"]', "calm_time_s", "-1"),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[sweep]\nsim.drag_scal = [0.7, 1.3]',
        "sweep.sim.drag_scal",
        "not a",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[sweep]\nsim.drag_scale = [1.3, 0.7]',
        "sweep.sim.drag_scale",
        "low",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[sweep]\nsim.drag_scale = [1, 2, 3]',
        "sweep.sim.drag_scale",
        "3",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[groups.extra]\ncontroller = "baseline"',
        "groups.extra",
        "not listed",
    ),
    (
        'controllers = ["fast"]\nseeds = [1]\n[groups.fast]\ncontroller = "turbo"',
        "groups.fast.controller",
        "'turbo'",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\ndirections_deg = [0]\n[sweep]\ndirection_deg = [0, 90]',
        "directions_deg",
        "not both",
    ),
    ('controllers = ["baseline"]\nseeds = [1', "not valid TOML", "bad.toml"),
    # conditions
    ('controllers = ["baseline"]\nseeds = [1]\n[conditions]\n"gust 3" = []', "conditions", "'gust 3'"),
    ('controllers = ["baseline"]\nseeds = [1]\n[conditions]\n"gust/3" = []', "conditions", "'gust/3'"),
    (f'controllers = ["baseline"]\nseeds = [1]\n[conditions]\n{"c" * 41} = []', "conditions", "at most 40"),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[conditions]\nGust = []\ngust = []',
        "conditions",
        "'gust': the same name as 'Gust' but for case",
    ),
    ('controllers = ["baseline"]\nseeds = [1]\nconditions = {}', "conditions", "at least 1"),
    ('controllers = ["baseline"]\nseeds = [1]\n[conditions]\ngust = "x=1"', "conditions.gust", "'x=1'"),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[conditions]\ngust = ["nonsense"]',
        "conditions.gust.0",
        "'nonsense'",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[conditions]\ngust = ["mission.peak_speed_m_s=99"]',
        "conditions.gust: group 'baseline', seed 1",
        "99",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[conditions]\ndrag = ["sim.drag_scal=0.7"]',
        "conditions.drag",
        "drag_scal",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\ndirections_deg = [0, 90]\n'
        '[conditions]\nside = ["mission.direction_deg=45"]',
        "conditions.side.0",
        "not both",
    ),
    (
        'controllers = ["baseline"]\nseeds = [1]\n[conditions]\ndrag = ["sim.drag_scale=0.7"]\n'
        "[sweep]\nsim.drag_scale = [0.8, 1.2]",
        "conditions.drag.0",
        "would replace it",
    ),
]


@pytest.mark.parametrize(("body", "field", "value"), BAD_SPECS)
def test_bad_campaign_names_file_field_and_value(tmp_path: Path, body: str, field: str, value: str) -> None:
    path = _write(tmp_path / "bad.toml", f'name = "bad"\n{body}\n')
    with pytest.raises(ConfigError) as err:
        load_campaign(path)
    msg = str(err.value)
    assert "bad.toml" in msg and field in msg and value in msg, msg


def test_missing_name_and_file() -> None:
    with pytest.raises(ConfigError, match="name"):
        parse_campaign({"controllers": ["baseline"], "seeds": [1]}, "x.toml")
    with pytest.raises(ConfigError, match="does not exist"):
        load_campaign("no/such/campaign.toml")


def test_expansion_is_deterministic_with_stable_ids(short_file: Path) -> None:
    a, b = load_campaign(short_file), load_campaign(short_file)
    assert [f.id for f in a.flights] == SHORT_IDS
    assert a.flights == b.flights
    assert a.flights[0].overrides == ("mission.calm_time_s=1", "mission.gust_time_s=2")
    assert direction_label(90) == "d090" and direction_label(22.5) == "d022p5"


def test_shipped_campaigns() -> None:
    paper = load_campaign(CAMPAIGNS / "paper.toml")
    ids = [f.id for f in paper.flights]
    assert len(ids) == 30 and len(set(ids)) == 30
    assert ids[0] == "wind-aware_d000_s100" and ids[-1] == "baseline_d000_s109"
    assert {f.controller for f in paper.flights} == {"wind-aware", "wind-unaware", "baseline"}
    assert {f.direction_deg for f in paper.flights} == {0.0}
    directions = load_campaign(CAMPAIGNS / "directions.toml")
    assert len(directions.flights) == 27
    assert {f.direction_label for f in directions.flights} == {"d000", "d090", "d225"}
    assert "wind-feedforward_d225_s102" in {f.id for f in directions.flights}


def test_every_shipped_campaign_loads_with_configs_that_validate() -> None:
    """Each file in missions/campaigns/ loads, and each of its cells' overrides make a valid config."""
    from flowdrone_app.config import load_config

    files = sorted(CAMPAIGNS.glob("*.toml"))
    assert {"estimate_ablation.toml", "paper_estimate.toml", "paper_px4_sitl.toml"} <= {f.name for f in files}
    for path in files:
        camp = load_campaign(path)
        assert camp.flights, path
        for overrides in {f.overrides for f in camp.flights}:
            load_config(overrides=[o for o in overrides if not o.startswith("mission.direction_deg")])


def test_randomized_sweep_is_reproducible_and_paired() -> None:
    camp = load_campaign(CAMPAIGNS / "randomized.toml")
    assert len(camp.flights) == 300 and len({f.id for f in camp.flights}) == 300
    again = load_campaign(CAMPAIGNS / "randomized.toml")
    assert [f.sweep for f in camp.flights] == [f.sweep for f in again.flights]
    by_seed: dict[int, list[dict]] = {}
    for f in camp.flights:
        by_seed.setdefault(f.seed, []).append(f.sweep)
        assert 3.0 <= f.sweep["mission.peak_speed_m_s"] <= 7.0
        assert 0.7 <= f.sweep["sim.drag_scale"] <= 1.3
        assert 1.6 <= f.sweep["vehicle.mass_kg"] <= 2.0
        assert f.direction_deg == pytest.approx(f.sweep["mission.direction_deg"])
        assert f.id.split("_")[1] == "drnd"
    assert all(all(s == draws[0] for s in draws) for draws in by_seed.values())  # every group the same draw
    assert len({round(d[0]["sim.drag_scale"], 9) for d in by_seed.values()}) == 100
    # adding a field leaves the others' draws as they were
    fewer = camp.spec.model_copy(update={"sweep": {"sim.drag_scale": camp.spec.sweep["sim.drag_scale"]}})
    assert draw_sweep(fewer, 5)["sim.drag_scale"] == draw_sweep(camp.spec, 5)["sim.drag_scale"]


def test_seed_count_equals_seed_list(tmp_path: Path) -> None:
    a = _write(
        tmp_path / "a.toml", 'name = "a"\ncontrollers = ["baseline"]\nseeds = { count = 3, first = 7 }\n'
    )
    b = _write(tmp_path / "b.toml", 'name = "a"\ncontrollers = ["baseline"]\nseeds = [7, 8, 9]\n')
    assert [f.id for f in load_campaign(a).flights] == [f.id for f in load_campaign(b).flights]


CONDITIONS = """
[conditions]
nominal = []
"gust-3" = ["mission.peak_speed_m_s=3"]
"""


def test_condition_ids_and_order(tmp_path: Path) -> None:
    """group x direction x fault x condition x seed; ids without conditions as they always were."""
    body = SHORT.replace("seeds = [1, 2]", "seeds = [1, 2]\ndirections_deg = [0, 90]")
    body += 'faults = ["none", "mast0:off@1.5:1"]\n' + CONDITIONS
    campaign = load_campaign(_write(tmp_path / "c.toml", body))
    ids = [f.id for f in campaign.flights]
    assert len(ids) == 2 * 2 * 2 * 2 * 2 == len(set(ids))
    assert ids[:5] == [
        "wind-aware_d000_fnone_cnominal_s01",
        "wind-aware_d000_fnone_cnominal_s02",
        "wind-aware_d000_fnone_cgust-3_s01",
        "wind-aware_d000_fnone_cgust-3_s02",
        "wind-aware_d000_fmast0-off_cnominal_s01",
    ]
    assert (
        ids[8] == "wind-aware_d090_fnone_cnominal_s01" and ids[-1] == "baseline_d090_fmast0-off_cgust-3_s02"
    )
    assert [f.condition for f in campaign.flights[:4]] == ["nominal", "nominal", "gust-3", "gust-3"]
    assert flight_id("wind-aware", "d000", 3, condition="gust-3") == "wind-aware_d000_cgust-3_s03"
    assert flight_id("wind-aware", "d000", 3) == "wind-aware_d000_s03"
    assert flight_id("b", "d022p5", 101, "fnone") == "b_d022p5_fnone_s101"
    for f in campaign.flights:
        assert condition_of_id(f.id) == f.condition
    assert condition_of_id("wind-aware_d000_s03") == "" and condition_of_id("x_d000_fnone_s01") == ""
    # recorded only where there is one: a campaign without conditions writes what it always did
    plain = load_campaign(_write(tmp_path / "p.toml", SHORT))
    assert "condition" not in plain.flights[0].as_dict() and "conditions" not in plain.as_dict()["spec"]
    assert campaign.flights[0].as_dict()["condition"] == "nominal"
    assert list(campaign.as_dict()["spec"]["conditions"]) == ["nominal", "gust-3"]  # the file's order


def test_condition_overrides_precedence(tmp_path: Path) -> None:
    """campaign overrides < group overrides < the condition's < the direction < the sweep."""
    body = """
name = "order"
controllers = ["heavy", "baseline"]
seeds = [4]
overrides = ["mission.peak_speed_m_s=4", "mission.direction_deg=45", "sim.drag_scale=1.1"]
[groups.heavy]
controller = "wind-aware"
overrides = ["mission.peak_speed_m_s=5", "vehicle.mass_kg=2.0"]
[conditions]
plain = []
strong = ["mission.peak_speed_m_s=7", "sim.mass_scale=0.8"]
side = ["mission.direction_deg=90", "vehicle.mass_kg=1.9"]
[sweep]
mission.gust_time_s = [2.0, 3.0]
"""
    campaign = load_campaign(_write(tmp_path / "order.toml", body))
    by_id = {f.id: f for f in campaign.flights}
    assert list(by_id) == [
        "heavy_d045_cplain_s04",
        "heavy_d045_cstrong_s04",
        "heavy_d090_cside_s04",
        "baseline_d045_cplain_s04",
        "baseline_d045_cstrong_s04",
        "baseline_d090_cside_s04",
    ]
    strong = by_id["heavy_d045_cstrong_s04"]
    assert strong.overrides[:7] == (
        "mission.peak_speed_m_s=4",
        "mission.direction_deg=45",
        "sim.drag_scale=1.1",
        "mission.peak_speed_m_s=5",
        "vehicle.mass_kg=2.0",
        "mission.peak_speed_m_s=7",
        "sim.mass_scale=0.8",
    )
    assert strong.overrides[-1].startswith("mission.gust_time_s=")  # the sweep's draw last
    cfg = strong.load_config()
    assert (cfg.mission.peak_speed_m_s, cfg.sim.mass_scale, cfg.vehicle.mass_kg) == (7.0, 0.8, 2.0)
    assert cfg.sim.drag_scale == 1.1 and 2.0 <= cfg.mission.gust_time_s <= 3.0
    plain = by_id["heavy_d045_cplain_s04"].load_config()
    assert (plain.mission.peak_speed_m_s, plain.mission.direction_deg) == (5.0, 45.0)
    side = by_id["heavy_d090_cside_s04"]
    assert side.direction_deg == 90.0 and side.load_config().vehicle.mass_kg == 1.9  # the condition wins
    base = by_id["baseline_d045_cstrong_s04"].load_config()
    assert (base.mission.peak_speed_m_s, base.vehicle.mass_kg) == (7.0, load_config().vehicle.mass_kg)
    # every flight of a seed draws the same sweep, whatever its condition
    assert len({f.sweep["mission.gust_time_s"] for f in campaign.flights}) == 1
    # conditions without a direction of their own fly every listed direction
    body = SHORT + "directions_deg = [0, 225]\n" + CONDITIONS
    ids = [f.id for f in load_campaign(_write(tmp_path / "dirs.toml", body)).flights]
    assert ids[:4] == [
        "wind-aware_d000_cnominal_s01",
        "wind-aware_d000_cnominal_s02",
        "wind-aware_d000_cgust-3_s01",
        "wind-aware_d000_cgust-3_s02",
    ]
    assert "baseline_d225_cgust-3_s02" in ids and len(ids) == 16


def test_a_bad_condition_exits_2_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from flowdrone_app.campaign.__main__ import main

    path = _write(tmp_path / "bad.toml", SHORT + '[conditions]\n"drag!" = ["sim.drag_scale=0.7"]\n')
    assert main(["campaign", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "conditions" in err and "'drag!'" in err
    assert not (tmp_path / "o").exists()


def test_known_controllers_are_those_flowdrone_flies() -> None:
    """The campaign's list is the application's (core.controllers.CONTROLLERS once it is there)."""
    from flowdrone_app.cli import build_parser

    parser = build_parser()
    fly = parser._subparsers._group_actions[0].choices["fly"]  # type: ignore[union-attr]
    (action,) = [a for a in fly._actions if "--controller" in a.option_strings]
    assert set(action.choices) == set(KNOWN_CONTROLLERS)


def test_the_robustness_campaign() -> None:
    if "disturbance-observer" not in KNOWN_CONTROLLERS:
        pytest.skip("the disturbance-observer controller is not in core.controllers.CONTROLLERS yet")
    camp = load_campaign(CAMPAIGNS / "robustness.toml")
    assert len(camp.flights) == 4 * 12 * 10 == len({f.id for f in camp.flights})
    assert list(camp.spec.conditions or {})[:3] == ["nominal", "nominal-090", "nominal-225"]
    by_id = {f.id: f for f in camp.flights}
    assert by_id["wind-aware_d090_cnominal-090_s03"].direction_deg == 90.0
    assert by_id["baseline_d225_cnominal-225_s09"].direction_deg == 225.0
    cfg = by_id["disturbance-observer_d000_call-mismatch_s00"].load_config()
    assert (cfg.sim.drag_scale, cfg.sim.mass_scale, cfg.sim.thrust_scale) == (1.3, 1.2, 0.9)
    assert (cfg.mission.gust.turbulence_m_s, cfg.mission.peak_speed_m_s) == (1.0, 7.0)


def test_paper_table_matches_the_cli() -> None:
    from flowdrone_app.cli import PAPER_TABLE_I as CLI_TABLE

    assert {c: {m: v[0] for m, v in ms.items()} for c, ms in PAPER_TABLE_I.items()} == CLI_TABLE


# --- the command line -------------------------------------------------------------------------------


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_campaign_parsers(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_parsers() -> None:
    args = _parse(
        ["campaign", "c.toml", "--out", "d", "--jobs", "3", "--executor", "ray", "--ray-address", "auto"]
    )
    assert args.func is cmd_campaign
    assert (args.file, args.out, args.jobs, args.executor, args.ray_address) == (
        Path("c.toml"),
        Path("d"),
        3,
        "ray",
        "auto",
    )
    args = _parse(["report", "d", "--json"])
    assert args.func is cmd_report and args.dir == Path("d") and args.json


def test_bad_arguments_raise_config_error(short_file: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--jobs"):
        cmd_campaign(_parse(["campaign", str(short_file), "--out", str(tmp_path / "o"), "--jobs", "0"]))
    with pytest.raises(ConfigError, match="ray-address"):
        make_executor("local", 1, address="auto")
    with pytest.raises(ConfigError, match="no such campaign folder"):
        cmd_report(_parse(["report", str(tmp_path / "nothing")]))


# --- running, resuming ------------------------------------------------------------------------------


def test_straight_run(short_file: Path, reference: tuple[Path, str]) -> None:
    out, table = reference
    status = json.loads((out / logs.CAMPAIGN_JSON).read_text())
    assert status["status"] == {"state": "complete", "total": 4, "done": 4, "failed": 0, "pending": 0}
    assert [f["id"] for f in status["flights"]] == SHORT_IDS
    assert status["spec"]["name"] == "short"
    for f in status["flights"]:
        assert f["status"] == "done" and f["log"].startswith(f"flights/{f['id']}/")
        assert (out / f["log"]).is_file()
    assert table.splitlines()[0].startswith(
        "direction,direction_deg,group,controller,flights,max_error_m_mean"
    )
    assert len(table.splitlines()) == 3
    # a rerun flies nothing and touches no log
    before = _digest(_finished_files(out))
    again = run_campaign(short_file, out, show_progress=False)
    assert again.flown == 0 and again.already_done == 4
    assert _digest(_finished_files(out)) == before


LONGER = """
name = "longer"
controllers = ["wind-aware", "baseline"]
seeds = [1, 2, 3, 4, 5, 6]
overrides = ["mission.calm_time_s=2", "mission.gust_time_s=10"]
"""


def test_interrupted_then_resumed_gives_the_same_table(tmp_path: Path) -> None:
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) after the first flight, then resume.
    Twelve 12 s flights, so that the interrupt lands while flights remain however fast the machine."""
    longer = _write(tmp_path / "longer.toml", LONGER)
    straight = run_campaign(longer, tmp_path / "straight", jobs=2, show_progress=False)
    assert straight.state == "complete" and straight.flown == 12
    reference_table = (build_report(tmp_path / "straight").report_dir / "table.csv").read_text()
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "flowdrone_app.campaign", "campaign", str(longer), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--jobs", "1"],
        cwd=REPO,
        start_new_session=True,
        # a suite started in the background (`cmd &`) inherits SIGINT ignored, and Python then keeps it
        # ignored: give the campaign the terminal's default, as a user's Ctrl-C meets it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not (out / logs.FLIGHTS_DIR).is_dir() or not _finished_files(out):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no flight finished in 60 s"
            time.sleep(0.01)  # the other eleven take seconds: interrupt well before
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, (proc.returncode, err)
    status = json.loads((out / logs.CAMPAIGN_JSON).read_text())
    assert status["status"]["state"] == "interrupted", status["status"]
    done_before = status["status"]["done"]
    assert 1 <= done_before < 12 and status["status"]["failed"] == 0, status["status"]
    kept = _digest(_finished_files(out))

    run = run_campaign(longer, out, show_progress=False)
    assert run.state == "complete", run.summary()
    assert run.already_done == done_before and run.flown == 12 - done_before, (run.already_done, run.flown)
    assert {k: v for k, v in _digest(_finished_files(out)).items() if k in kept} == kept  # never rewritten
    assert (build_report(out).report_dir / "table.csv").read_text() == reference_table
    runs = json.loads((out / logs.CAMPAIGN_JSON).read_text())["runs"]
    assert [r["state"] for r in runs] == ["interrupted", "complete"]


def test_subset_then_rest(short_file: Path, reference: tuple[Path, str], tmp_path: Path) -> None:
    out = tmp_path / "run"
    first = run_campaign(short_file, out, jobs=2, show_progress=False, only=lambda f: f.group == "baseline")
    assert first.flown == 2 and first.state == "incomplete"
    assert {f.spec.id for f in first.done} == {"baseline_d000_s01", "baseline_d000_s02"}
    kept = _digest(_finished_files(out))
    rest = run_campaign(short_file, out, jobs=2, show_progress=False)
    assert rest.flown == 2 and rest.already_done == 2
    assert {k: v for k, v in _digest(_finished_files(out)).items() if k in kept} == kept
    assert (build_report(out).report_dir / "table.csv").read_text() == reference[1]


def test_partial_and_aborted_logs_are_set_aside_and_flown_again(
    short_file: Path, reference: tuple[Path, str], tmp_path: Path
) -> None:
    out = _copy(reference, tmp_path)
    crashed = logs.finished_log(out / "flights" / "baseline_d000_s02")
    aborted = logs.finished_log(out / "flights" / "wind-aware_d000_s01")
    assert crashed is not None and aborted is not None
    # a flight whose process died mid-air: half its rows, no result in the sidecar
    meta = json.loads(crashed.sidecar.read_text())
    del meta["result"]
    crashed.sidecar.write_text(json.dumps(meta))
    lines = crashed.csv.read_text().splitlines(keepends=True)
    crashed.csv.write_text("".join(lines[: len(lines) // 2]))
    # a flight that failed: marked aborted
    meta = json.loads(aborted.sidecar.read_text())
    meta.update(aborted=True, error="RuntimeError: test")
    aborted.sidecar.write_text(json.dumps(meta))
    old = {p.name: p.read_bytes() for p in crashed.files() + aborted.files()}
    others = _digest(_finished_files(out))

    run = run_campaign(short_file, out, jobs=2, show_progress=False)
    assert run.flown == 2 and run.already_done == 2 and run.state == "complete"
    aside = {}
    for flight in ("baseline_d000_s02", "wind-aware_d000_s01"):
        aside.update(
            {p.name: p.read_bytes() for p in (out / "flights" / flight / logs.INCOMPLETE_DIR).iterdir()}
        )
        assert logs.finished_log(out / "flights" / flight) is not None  # flown again, into a fresh file
    assert aside == old  # CSV, sidecar and DAQ recording of both, kept aside byte for byte
    assert _digest(_finished_files(out)).items() >= others.items()  # the untouched flights stay as they were
    assert (build_report(out).report_dir / "table.csv").read_text() == reference[1]


def test_a_different_campaign_in_the_same_folder_is_refused(
    reference: tuple[Path, str], tmp_path: Path
) -> None:
    out = _copy(reference, tmp_path)
    changed = _write(tmp_path / "short.toml", SHORT.replace("gust_time_s=2", "gust_time_s=2.5"))
    before = _digest(_finished_files(out))
    with pytest.raises(ConfigError, match="different campaign") as err:
        run_campaign(changed, out, show_progress=False)
    assert "flights/wind-aware_d000_s01" in str(err.value) and "mission.gust_time_s" in str(err.value)
    renamed = _write(tmp_path / "other.toml", SHORT.replace('name = "short"', 'name = "other"'))
    with pytest.raises(ConfigError, match="holds campaign 'short'"):
        run_campaign(renamed, out, show_progress=False)
    assert _digest(_finished_files(out)) == before


def test_config_differences_ignore_fields_of_other_versions() -> None:
    old = {"mission": {"gust_time_s": 2.0, "calm_time_s": 1.0}, "gone": {"x": 1}}
    new = {"mission": {"gust_time_s": 2.5, "calm_time_s": 1.0, "added_s": 3.0}, "link": {"y": 2}}
    assert config_differences(old, new) == ["mission.gust_time_s"]
    assert config_differences(new, new) == []


def test_one_folder_one_run_at_a_time(short_file: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    with (out / ".campaign.lock").open("a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        with pytest.raises(ConfigError, match="another campaign run"):
            run_campaign(short_file, out, show_progress=False)


def test_a_failing_flight_is_recorded_and_the_campaign_goes_on(tmp_path: Path, monkeypatch) -> None:
    # a policy folder emptied after the campaign was checked (load_campaign refuses an empty one): each of
    # its flights then fails, and the campaign must go on with the others
    import flowdrone_app.campaign.spec as spec_module

    monkeypatch.setattr(spec_module, "_check_group_policy", lambda *a: None)
    (tmp_path / "empty_policy").mkdir()
    spec = SHORT.replace('["wind-aware", "baseline"]', '["broken", "baseline"]')
    spec += '\n[groups.broken]\ncontroller = "wind-aware"\npolicy = "empty_policy"\n'
    path = _write(tmp_path / "broken.toml", spec)
    out = tmp_path / "run"
    rc = cmd_campaign(_parse(["campaign", str(path), "--out", str(out), "--json"]))
    assert rc == 1
    status = json.loads((out / logs.CAMPAIGN_JSON).read_text())
    by_id = {f["id"]: f for f in status["flights"]}
    assert status["status"]["failed"] == 2 and status["status"]["done"] == 2
    assert by_id["broken_d000_s01"]["status"] == "failed" and by_id["broken_d000_s01"]["error"]
    assert by_id["baseline_d000_s01"]["status"] == "done"
    report = build_report(out)
    assert {f.group for f in report.flights} == {"baseline"}
    assert {f["id"] for f in report.failed} == {"broken_d000_s01", "broken_d000_s02"}
    assert "broken_d000_s01" in (report.report_dir / "report.html").read_text()


def test_a_fault_campaign_flies_each_fault_and_writes_the_reliability_table(tmp_path: Path) -> None:
    spec = SHORT.replace("seeds = [1, 2]", "seeds = [1]") + (
        'faults = ["none", "policy:off@1.5:1", "mast2:stuck@1.2:1"]\n'
    )
    path = _write(tmp_path / "faults.toml", spec)
    campaign = load_campaign(path)
    ids = [f.id for f in campaign.flights]
    assert ids[:3] == [
        "wind-aware_d000_fnone_s01",
        "wind-aware_d000_fpolicy-off_s01",
        "wind-aware_d000_fmast2-stuck_s01",
    ]
    assert campaign.flights[1].faults == ("policy:off@1.5:1",) and campaign.flights[0].faults == ()
    out = tmp_path / "run"
    assert cmd_campaign(_parse(["campaign", str(path), "--out", str(out), "--json"])) == 0
    report = build_report(out)
    # the table and figures are of the unfaulted flights
    assert sorted(f.id for f in report.flights) == ["baseline_d000_fnone_s01", "wind-aware_d000_fnone_s01"]
    table = (report.report_dir / "reliability.md").read_text()
    rows = {tuple(c.strip() for c in line.split("|")[1:3]): line for line in table.splitlines()[2:]}
    assert set(rows) == {
        (fault, group)
        for fault in ("none", "policy:off@1.5:1", "mast2:stuck@1.2:1")
        for group in ("wind-aware", "baseline")
    } - {("policy:off@1.5:1", "baseline")}  # the baseline flies no policy: the drill is not flown for it
    assert campaign.skipped == (("baseline", "policy:off@1.5:1", campaign.skipped[0][2]),)
    policy_off = rows[("policy:off@1.5:1", "wind-aware")]
    assert "| 0 |" in policy_off and policy_off.rstrip().endswith("| met |")  # fell back on the tick
    assert "fallback on detection" in table and "| yes |" in rows[("mast2:stuck@1.2:1", "wind-aware")]


def test_the_reliability_table_compares_within_a_condition() -> None:
    from flowdrone_app.campaign.reliability import FaultFlight, reliability_table

    def flight(fault: str, condition: str, error: float) -> FaultFlight:
        label = "fnone" if not fault else "fpolicy-off"
        return FaultFlight(
            id=flight_id("wind-aware", "d000", 1, label, condition),
            group="wind-aware",
            controller="wind-aware",
            seed=1,
            direction="d000",
            fault_label=label,
            fault=fault,
            condition=condition,
            outcome="ok",
            crashed=False,
            flyaway=False,
            max_error_m=error,
            ticks_to_fallback=0 if fault else None,
            fallback_on_detection=None,
            rows=10,
            ticks=10,
            logging_lost=False,
        )

    flights = [
        flight("", "calm", 0.1),
        flight("", "gusty", 0.5),
        flight("policy:off@1.5:1", "calm", 0.3),
        flight("policy:off@1.5:1", "gusty", 0.6),
    ]
    header, rows = reliability_table(flights)
    assert header[:3] == ["fault", "condition", "controller"]
    deltas = {(r[0], r[1]): r[header.index("vs unfaulted (m)")] for r in rows}
    assert deltas == {
        ("none", "calm"): "-",
        ("none", "gusty"): "-",
        ("policy:off@1.5:1", "calm"): "0.200",
        ("policy:off@1.5:1", "gusty"): "0.100",
    }
    header, _ = reliability_table([flight("", "", 0.1), flight("policy:off@1.5:1", "", 0.3)])
    assert header[:2] == ["fault", "controller"]  # no conditions: the table as it was


# --- the report -------------------------------------------------------------------------------------


def test_report_from_the_logs_alone(reference: tuple[Path, str], tmp_path: Path) -> None:
    out = _copy(reference, tmp_path)
    (out / logs.CAMPAIGN_JSON).unlink()
    for fj in out.glob("flights/*/flight.json"):
        fj.unlink()
    report = build_report(out)
    assert (report.report_dir / "table.csv").read_text() == reference[1]
    assert [p.name for p in report.problems] == [logs.CAMPAIGN_JSON]
    for name in ("table.md", "table.csv", "xy_trajectories.png", "mean_gust_axis.png", "wind_estimate.png"):
        assert (report.report_dir / name).stat().st_size > 0, name
    html = (report.report_dir / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "max error (m)" in html
    md = (report.report_dir / "table.md").read_text()
    assert "0.441 (0.064)" in md and "wind-aware (sim, n=2)" in md


def test_report_metrics_are_the_flights_own(reference: tuple[Path, str]) -> None:
    report = compute(reference[0])
    assert len(report.flights) == 4 and not report.problems
    for f in report.flights:
        side = json.loads((reference[0] / f.csv).with_suffix(".json").read_text())["result"]["metrics"]
        for m, v in side.items():
            assert getattr(f.metrics, m) == pytest.approx(v, abs=1e-5)
    wa = [f for f in report.flights if f.group == "wind-aware"]
    mean = sum(f.metrics.max_error_m for f in wa) / len(wa)
    assert report.stats[0].group == "wind-aware" and report.stats[0].mean["max_error_m"] == pytest.approx(
        mean
    )


def _synthetic_flight(
    fid: str, group: str, onset_s: float, max_error_m: float, wind: bool = True
) -> FlightData:
    """Error along +X: a bump 0.5 s after the gust onset, where the true wind steps to 5 m/s."""
    t = np.arange(0.0, 4.0, 0.025)
    gusting = t >= onset_s
    error = max_error_m * np.exp(-(((t - onset_s - 0.5) / 0.2) ** 2))
    pos = np.column_stack([error, np.zeros_like(t), np.ones_like(t)])
    true = np.column_stack([5.0 * gusting, np.zeros_like(t), np.zeros_like(t)])
    est = true if wind else np.full_like(true, np.nan)
    return FlightData(
        id=fid,
        group=group,
        controller=group,
        seed=1,
        direction_deg=0.0,
        direction_label="d000",
        csv=f"flights/{fid}/log.csv",
        t_s=t,
        pos_enu_m=pos,
        phase=gusting.astype(float),
        wind_est_enu_m_s=est,
        wind_raw_enu_m_s=est,
        wind_true_enu_m_s=true,
        setpoint_enu_m=np.array([0.0, 0.0, 1.0]),
        axis_enu=np.array([1.0, 0.0, 0.0]),
        metrics=AxisMetrics(max_error_m, max_error_m**2 / 10, max_error_m),
        mission={"peak_speed_m_s": 5.0},
    )


def test_statistics_align_the_flights_at_their_gust_onset() -> None:
    curve = aligned_mean(
        [_synthetic_flight(i, "wind-aware", onset, 0.3) for i, onset in (("a", 1.0), ("b", 1.5))]
    )
    assert curve.t_s[0] == pytest.approx(-1.0) and curve.t_s[-1] == pytest.approx(2.475)
    assert curve.mean_m.max() == pytest.approx(0.3) and curve.t_s[curve.mean_m.argmax()] == pytest.approx(0.5)
    assert np.allclose(curve.std_m, 0.0)
    flights = [_synthetic_flight(f"w{i}", "wind-aware", 1.0, e) for i, e in enumerate((0.3, 0.1, 0.2, 0.4))]
    rep = representative_flight(flights)
    assert rep is not None and rep.id == "w2"  # the lower median by max error
    assert representative_flight([_synthetic_flight("b", "baseline", 1.0, 0.5, wind=False)]) is None


def test_tables_set_the_paper_beside_its_controllers() -> None:
    flights = [_synthetic_flight("w", "wind-aware", 1.0, 0.3), _synthetic_flight("b", "baseline", 1.0, 0.6)]
    stats = group_stats(flights)
    assert [(s.group, s.flights) for s in stats] == [("wind-aware", 1), ("baseline", 1)]
    assert stats[0].paper == PAPER_TABLE_I["wind-aware"] and stats[0].paper["range_m"].std == 0.072
    (table,) = tables_by_direction(stats)
    assert table.heading == "gust toward 0 deg from +X (d000)"
    assert table.header == [
        "metric",
        "wind-aware (sim, n=1)",
        "wind-aware (paper, hardware)",
        "baseline (sim, n=1)",
        "baseline (paper, hardware)",
    ]
    assert table.rows[0] == [
        "max error (m)",
        "**0.300 (0.000)**",
        "0.441 (0.064)",
        "0.600 (0.000)",
        "0.780 (0.142)",
    ]
    assert table.rows[-1] == ["max error vs baseline", "-50 %", "-43 %", "+0 %", "+0 %"]
    row = stats_row(stats[1])
    assert (row["max_error_m_mean"], row["paper_max_error_m_mean"], row["paper_max_error_m_std"]) == (
        0.6,
        0.78,
        0.142,
    )


def test_corrupt_and_partial_logs_are_named_and_skipped(reference: tuple[Path, str], tmp_path: Path) -> None:
    out = _copy(reference, tmp_path)
    bad = logs.finished_log(out / "flights" / "baseline_d000_s01")
    assert bad is not None
    lines = bad.csv.read_text().splitlines(keepends=True)
    lines[40] = "1.0,2.0,garbage\n"
    bad.csv.write_text("".join(lines))
    partial = logs.finished_log(out / "flights" / "wind-aware_d000_s02")
    assert partial is not None
    meta = json.loads(partial.sidecar.read_text())
    del meta["result"]
    partial.sidecar.write_text(json.dumps(meta))
    (out / "flights" / "wind-aware_d000_s01" / "junk.json").write_text("{not json")

    args = _parse(["report", str(out), "--json"])
    assert cmd_report(args) == 0
    report = compute(out)
    assert sorted(f.id for f in report.flights) == ["baseline_d000_s02", "wind-aware_d000_s01"]
    why = {p.name: p.why for p in report.problems}
    bad_name = str(bad.csv.relative_to(out))
    assert bad_name in why and why[bad_name].startswith("corrupt: line 41:")
    assert why[str(partial.csv.relative_to(out))].startswith("partial")
    assert why["flights/wind-aware_d000_s01/junk.json"].startswith("corrupt")
    md = (out / logs.REPORT_DIR / "table.md").read_text()
    assert bad_name in md and "n=1" in md
    assert bad_name in (out / logs.REPORT_DIR / "report.html").read_text()


@pytest.fixture(scope="module")
def conditioned(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 conditions x 2 controllers x 2 seeds of the short mission, flown and reported."""
    body = SHORT.replace('name = "short"', 'name = "conditioned"')
    body += (
        '[conditions]\nnominal = []\n"side-3" = ["mission.peak_speed_m_s=3", "mission.direction_deg=90"]\n'
    )
    tmp = tmp_path_factory.mktemp("conditions")
    out = tmp / "run"
    run = run_campaign(_write(tmp / "conditioned.toml", body), out, jobs=2, show_progress=False)
    assert run.state == "complete" and run.flown == 8
    return out


def _mean_std_n(values: list[float]) -> dict[str, float]:
    return {"mean": round(float(np.mean(values)), 6), "std": round(float(np.std(values, ddof=1)), 6), "n": 2}


def test_a_campaign_with_conditions_reports_each_and_their_summary(conditioned: Path) -> None:
    report = build_report(conditioned)
    assert not report.problems and len(report.flights) == 8
    flights = {f.id: f for f in report.flights}
    assert set(flights) == {
        f"{g}_{d}_c{c}_s0{s}"
        for g in ("wind-aware", "baseline")
        for d, c in (("d000", "nominal"), ("d090", "side-3"))
        for s in (1, 2)
    }
    assert flights["baseline_d090_cside-3_s02"].mission["peak_speed_m_s"] == 3.0
    # one Table I per condition, in the file's order, after the summary
    md = (report.report_dir / "table.md").read_text()
    headings = [line for line in md.splitlines() if line.startswith("## ")]
    assert headings == [
        "## condition x controller: mean max error (std)",
        "## condition x controller: mean gust-phase max error (std), from the gust's onset",
        "## condition x controller: mean start-up max error (std), before the gust",
        "## condition nominal: gust toward 0 deg from +X (d000)",
        "## condition side-3: gust toward 90 deg from +X (d090)",
    ]
    assert [(t.heading.split(":")[0], t.header[1]) for t in tables_by_direction(report.stats)] == [
        ("condition nominal", "wind-aware (sim, n=2)"),
        ("condition side-3", "wind-aware (sim, n=2)"),
    ]
    csv_rows = (report.report_dir / "table.csv").read_text().splitlines()
    assert csv_rows[0].startswith("condition,direction,direction_deg,group")
    assert [r.split(",")[:4] for r in csv_rows[1:]] == [
        ["nominal", "d000", "0", "wind-aware"],
        ["nominal", "d000", "0", "baseline"],
        ["side-3", "d090", "90", "wind-aware"],
        ["side-3", "d090", "90", "baseline"],
    ]
    # report.json: per condition and group, each metric's mean, std and n, and the divergences
    data = json.loads((report.report_dir / "report.json").read_text())
    assert [c["condition"] for c in data["conditions"]] == ["nominal", "side-3"]
    assert data["conditions"][1]["overrides"] == ["mission.peak_speed_m_s=3", "mission.direction_deg=90"]
    assert data["conditions"][1]["directions"] == ["d090"]
    summary_rows = {}
    for cond, dlabel in (("nominal", "d000"), ("side-3", "d090")):
        entry = next(c for c in data["conditions"] if c["condition"] == cond)
        groups = {g["group"]: g for g in entry["groups"]}
        assert list(groups) == ["wind-aware", "baseline"]
        base = {s: flights[f"baseline_{dlabel}_c{cond}_s0{s}"].metrics.max_error_m for s in (1, 2)}
        for group, g in groups.items():
            members = [flights[f"{group}_{dlabel}_c{cond}_s0{s}"] for s in (1, 2)]
            for m in ("max_error_m", "mse_m2", "range_m"):
                assert g[m] == _mean_std_n([getattr(f.metrics, m) for f in members]), (cond, group, m)
            mean_max = np.mean([f.metrics.max_error_m for f in members])
            assert g["max_error_vs_baseline_pct"] == round(
                100 * (mean_max / np.mean(list(base.values())) - 1), 3
            )
        wa = groups["wind-aware"]
        worse = sum(
            flights[f"wind-aware_{dlabel}_c{cond}_s0{s}"].metrics.max_error_m > base[s] for s in (1, 2)
        )
        assert (wa["divergences"], wa["paired"]) == (worse, 2)
        assert (groups["baseline"]["divergences"], groups["baseline"]["max_error_vs_baseline_pct"]) == (
            None,
            0.0,
        )
        summary_rows[cond] = (groups, worse)
    # the summary table: the lowest of each row in bold, the change against the baseline
    start = md.index("| condition | overrides |")
    lines = md[start:].splitlines()
    assert lines[0] == "| condition | overrides | wind-aware | baseline | wind-aware vs baseline |"
    for line, cond in zip(lines[2:4], ("nominal", "side-3"), strict=True):
        groups, worse = summary_rows[cond]
        cells = [c.strip() for c in line.strip("|").split("|")]
        wa, ba = groups["wind-aware"]["max_error_m"], groups["baseline"]["max_error_m"]
        expect = [f"{wa['mean']:.3f} ({wa['std']:.3f})", f"{ba['mean']:.3f} ({ba['std']:.3f})"]
        lowest = 0 if wa["mean"] <= ba["mean"] else 1
        expect[lowest] = f"**{expect[lowest]}**"
        pct = f"{groups['wind-aware']['max_error_vs_baseline_pct']:+.0f} %"
        overrides = "(none)" if cond == "nominal" else "mission.peak_speed_m_s=3; mission.direction_deg=90"
        assert cells == [cond, overrides, *expect, f"{pct} ({worse}/2 worse)"]
    # the page and the figures, per condition
    html = (report.report_dir / "report.html").read_text()
    assert "condition x controller: mean max error (std)" in html and "<th>condition</th>" in html
    assert "condition side-3: gust toward 90 deg from +X (d090)" in html
    for name in ("xy_trajectories_cnominal.png", "xy_trajectories_cside-3.png", "mean_gust_axis.png"):
        assert name in report.files and (report.report_dir / name).stat().st_size > 0, name
    assert html.count("data:image/png;base64,") == 4


def test_conditions_from_the_logs_alone(conditioned: Path, tmp_path: Path) -> None:
    """Without campaign.json and flight.json the condition comes from each folder's name."""
    out = tmp_path / "copy"
    shutil.copytree(conditioned, out)
    shutil.rmtree(out / logs.REPORT_DIR, ignore_errors=True)
    expected = compute(conditioned)
    (out / logs.CAMPAIGN_JSON).unlink()
    for fj in out.glob("flights/*/flight.json"):
        fj.unlink()
    report = compute(out)
    assert {f.id: f.condition for f in report.flights} == {f.id: f.condition for f in expected.flights}
    by_key = {(s.condition, s.group): s.mean for s in expected.stats}
    assert {(s.condition, s.group): s.mean for s in report.stats} == by_key
    # no campaign file to give the order: the conditions by name
    assert [(c.condition, c.divergences) for c in report.condition_stats] == [
        (c.condition, c.divergences) for c in expected.condition_stats
    ]


# --- Ray --------------------------------------------------------------------------------------------


def test_ray_missing_gives_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ConfigError, match=r"flowdrone\[ray\]"):
        make_executor("ray", 2)


def test_ray_executor_against_a_local_instance(
    short_file: Path, reference: tuple[Path, str], tmp_path: Path
) -> None:
    ray = pytest.importorskip("ray", reason="ray is not installed (pip install 'flowdrone[ray]')")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "run"
        run = run_campaign(short_file, out, executor="ray", show_progress=False)
        assert run.executor == "ray" and run.flown == 4 and run.state == "complete"
        for fdir in (out / logs.FLIGHTS_DIR).iterdir():
            log = logs.finished_log(fdir)
            assert log is not None and log.csv.with_suffix(".daq.npy").is_file()
        assert (build_report(out).report_dir / "table.csv").read_text() == reference[1]
        assert ray.is_initialized()  # a Ray instance the campaign did not start is left running
    finally:
        ray.shutdown()


def test_the_campaign_command_writes_the_table_figures_and_html(
    short_file: Path, reference: tuple[Path, str], capsys: pytest.CaptureFixture[str]
) -> None:
    out, _ = reference  # finished: the command flies nothing, then writes the report
    assert cmd_campaign(_parse(["campaign", str(short_file), "--out", str(out), "--json"])) == 0
    res = json.loads(capsys.readouterr().out)
    for name in ("table.md", "table.csv", "report.html", "mean_gust_axis.png", "wind_estimate.png"):
        assert Path(res["report"][name]).is_file(), name
    assert res["flown"] == 0 and len(res["table"]) == 2


def test_a_flight_the_app_aborted_is_judged_aborted_as_its_log_writes_it(tmp_path: Path) -> None:
    """``flowdrone fly`` closes an aborted flight's log with ``{"result": {"aborted": true, "error": ...}}``:
    the report must not take its partial trajectory for a finished flight (a PX4 SITL flight the loop
    watchdog ended at 0.3 s had counted in its cell's mean)."""
    sidecar = tmp_path / "f.json"
    (tmp_path / "f.csv").write_text("t_s\n0\n")
    sidecar.write_text(json.dumps({"csv": "f.csv", "result": {"aborted": True, "error": "LoopStalled: x"}}))
    found = logs._judge(sidecar)
    assert found.state == "aborted" and "LoopStalled" in found.why and not found.finished
