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
from flowdrone_app.campaign.spec import direction_label, draw_sweep, load_campaign, parse_campaign
from flowdrone_app.campaign.statistics import PAPER_TABLE_I, aligned_mean, group_stats, representative_flight
from flowdrone_app.campaign.summary import compute
from flowdrone_app.campaign.tables import stats_row, tables_by_direction
from flowdrone_app.config.loader import ConfigError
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


def test_interrupted_then_resumed_gives_the_same_table(
    short_file: Path, reference: tuple[Path, str], tmp_path: Path
) -> None:
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) after the first flight, then resume."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "flowdrone_app.campaign", "campaign", str(short_file), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--jobs", "1"],
        cwd=REPO,
        start_new_session=True,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not (out / logs.FLIGHTS_DIR).is_dir() or not _finished_files(out):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no flight finished in 60 s"
            time.sleep(0.01)  # the other three flights take about a second: interrupt well before
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, (proc.returncode, err)
    status = json.loads((out / logs.CAMPAIGN_JSON).read_text())
    assert status["status"]["state"] == "interrupted", status["status"]
    done_before = status["status"]["done"]
    assert 1 <= done_before < 4 and status["status"]["failed"] == 0, status["status"]
    kept = _digest(_finished_files(out))

    run = run_campaign(short_file, out, show_progress=False)
    assert run.state == "complete", run.summary()
    assert run.already_done == done_before and run.flown == 4 - done_before, (run.already_done, run.flown)
    assert {k: v for k, v in _digest(_finished_files(out)).items() if k in kept} == kept  # never rewritten
    assert (build_report(out).report_dir / "table.csv").read_text() == reference[1]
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


def test_a_failing_flight_is_recorded_and_the_campaign_goes_on(tmp_path: Path) -> None:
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
    }
    policy_off = rows[("policy:off@1.5:1", "wind-aware")]
    assert "| 0 |" in policy_off and policy_off.rstrip().endswith("| met |")  # fell back on the tick
    assert "fallback on detection" in table and "| yes |" in rows[("mast2:stuck@1.2:1", "wind-aware")]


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
