"""``flowdrone check``: each piece a job needs, loaded for real, and what to do when one is missing."""

import json
import sys
import types
from contextlib import redirect_stdout
from io import StringIO

from flowdrone_app.cli import main
from flowdrone_app.install_check import Check, failures, run_checks

NAMES = [
    "python",
    "configuration",
    "sensor model",
    "sensor kernel",
    "log formatter",
    "controllers",
    "pybullet",
    "simulator kernel",
    "mavsdk",
    "daqhats",
]


def _check_json(*args: str) -> tuple[int, dict]:
    buf = StringIO()
    with redirect_stdout(buf):
        rc = main(["check", "--json", *args])
    return rc, json.loads(buf.getvalue())


def test_this_installation_is_ready_for_simulated_flights_and_the_vehicle():
    rc, doc = _check_json()
    assert rc == 0 and doc["ok"] and doc["role"] == "sim"
    by_name = {c["name"]: c for c in doc["checks"]}
    assert list(by_name) == NAMES  # torch only when training is asked about
    kernels = ("sensor kernel", "log formatter", "simulator kernel")
    assert all(by_name[n]["status"] == "ok" for n in NAMES if n not in (*kernels, "daqhats"))
    assert all(by_name[n]["status"] in ("ok", "warn") for n in kernels)
    assert "wind-aware" in by_name["controllers"]["detail"]
    rc, doc = _check_json("--for", "vehicle")
    assert rc == 0, doc  # daqhats missing is a warning: only --daq mcc118 needs it
    assert {c["name"]: c for c in doc["checks"]}["mavsdk"]["detail"].startswith("mavsdk 4.1.0")


def test_a_broken_sensor_model_fails_the_check_and_names_the_problem(tmp_path):
    rc, doc = _check_json("--sensor-model", str(tmp_path / "nope"))
    model = {c["name"]: c for c in doc["checks"]}["sensor model"]
    assert rc == 1 and not doc["ok"]
    assert model["status"] == "fail" and "nope" in model["detail"] and "no such directory" in model["detail"]
    buf = StringIO()
    with redirect_stdout(buf):
        assert main(["check", "--sensor-model", str(tmp_path / "nope")]) == 1
    assert "not ready for sim: sensor model" in buf.getvalue()


def test_daqhats_present_is_ok(monkeypatch):
    """The Pi's DAQ library is outside this machine: a stand-in module shows the other answer."""
    monkeypatch.setitem(sys.modules, "daqhats", types.ModuleType("daqhats"))
    daq = {c.name: c for c in run_checks(with_torch=False)}["daqhats"]
    assert daq.status == "ok" and "--daq mcc118 available" in daq.detail


def test_a_failure_counts_only_for_the_jobs_that_need_it():
    checks = [
        Check("torch", "fail", "ModuleNotFoundError", frozenset({"training"})),
        Check("daqhats", "warn", "not installed", frozenset({"vehicle"})),
        Check("mavsdk", "fail", "no library", frozenset({"vehicle"})),
    ]
    assert failures(checks, "sim") == []
    assert [c.name for c in failures(checks, "vehicle")] == ["mavsdk"]
    assert [c.name for c in failures(checks, "all")] == ["torch", "mavsdk"]


def test_a_c_extension_that_does_not_load_is_a_warning_that_says_why(monkeypatch):
    """A broken or missing build: the Python paths run, and the check names the import error."""
    from flowdrone_app.runtime import log_format
    from sim import sim_kernel

    monkeypatch.setattr(sim_kernel, "_kernel", None)
    monkeypatch.setattr(sim_kernel, "import_error", "invalid ELF header")
    monkeypatch.setattr(log_format, "_c", None)
    monkeypatch.setattr(log_format, "import_error", "No module named '_log_format'")
    rows = {c.name: c for c in run_checks(with_torch=False)}
    sim_row, log_row = rows["simulator kernel"], rows["log formatter"]
    assert (
        sim_row.status == "warn"
        and "invalid ELF header" in sim_row.detail
        and "Python/numpy" in sim_row.detail
    )
    assert log_row.status == "warn" and "No module named" in log_row.detail and "same bytes" in log_row.detail
    assert failures(list(rows.values()), "sim") == []  # slower, not unfit to fly
