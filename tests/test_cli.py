"""The whole mission through the CLI, as a user runs it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.cli import main
from flowdrone_app.runtime.flight_log import read_log


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    out = tmp_path_factory.mktemp("fly")
    return out, main_json(
        [
            "fly",
            "--backend",
            "sim",
            "--controller",
            "baseline",
            "--mission",
            "hover-gust",
            "--seed",
            "3",
            "--log-dir",
            str(out),
            "--plot",
            str(out / "f.png"),
        ]
    )


def main_json(argv):
    from contextlib import redirect_stdout
    from io import StringIO

    buf = StringIO()
    with redirect_stdout(buf):
        rc = main([*argv, "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())


def test_json_result_has_the_promised_fields(flown):
    _out, res = flown
    assert res["controller"] == "baseline" and res["seed"] == 3 and res["sim_time_s"] == pytest.approx(30.0)
    for key in ("max_error_m", "mse_m2", "range_m"):
        assert res["metrics"][key] > 0
    assert res["wall_time_s"] > 0 and Path(res["log_path"]).exists()


def test_log_holds_every_tick_and_the_gust_is_felt_and_recovered(flown):
    out, res = flown
    cols = read_log(Path(res["log_path"]))
    t = np.array(cols["t_s"])
    assert len(t) == 1200 and np.allclose(np.diff(t), 0.025)
    x = np.array(cols["pos_enu_x_m"])
    calm, gust = x[t < 12.0], x[t >= 12.0]
    assert np.abs(calm[t[t < 12] > 5]).max() < 0.05  # holds the hover in calm air
    assert gust.max() > 0.3  # the gust pushes it downwind (+X)
    assert abs(x[-1]) < 0.5 * gust.max()  # and it recovers
    assert np.array(cols["wind_true_enu_x_m_s"])[t > 14].mean() == pytest.approx(5.0, abs=0.5)
    sidecar = json.loads(Path(res["log_path"]).with_suffix(".json").read_text())
    assert sidecar["config"]["mission"]["peak_speed_m_s"] == 5.0 and sidecar["result"]["seed"] == 3
    assert (out / "f.png").stat().st_size > 10_000


def test_same_seed_same_flight(tmp_path):
    a = main_json(["fly", "--seed", "1", "--log-dir", str(tmp_path)])
    b = main_json(["fly", "--seed", "1", "--log-dir", str(tmp_path)])
    assert a["metrics"] == b["metrics"] and a["log_path"] != b["log_path"]


def test_gust_from_another_direction(tmp_path):
    res = main_json(["fly", "--gust-direction-deg", "90", "--log-dir", str(tmp_path)])
    cols = read_log(Path(res["log_path"]))
    assert max(cols["pos_enu_y_m"]) > 0.3 and max(abs(v) for v in cols["pos_enu_x_m"]) < 0.1
    assert res["metrics"]["max_error_m"] == pytest.approx(max(abs(v) for v in cols["pos_enu_y_m"]), rel=1e-3)


def test_table_output(tmp_path, capsys):
    assert main(["fly", "--log-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "max error (m)" in out and "paper, hardware" in out and "flight log:" in out


def _run(*args):
    env = {**os.environ, "COLUMNS": "120"}
    return subprocess.run(
        [sys.executable, "-m", "flowdrone_app.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )


def test_bad_config_value_exits_2_naming_field_and_value(tmp_path):
    r = _run("fly", "--set", "vehicle.mass_kg=-2", "--log-dir", str(tmp_path))
    assert r.returncode == 2
    assert "vehicle.mass_kg" in r.stderr and "-2" in r.stderr and "greater than or equal to 0.1" in r.stderr
    assert not list(tmp_path.iterdir())  # nothing flown, nothing written


def test_bad_config_file_exits_2(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("[mission]\ncalm_time_s = 'soon'\n")
    r = _run("fly", "--config", str(f), "--log-dir", str(tmp_path))
    assert r.returncode == 2 and "x.toml: mission.calm_time_s = 'soon'" in r.stderr


def test_unknown_controller_exits_2():
    r = _run("fly", "--controller", "magic")
    assert r.returncode == 2 and "invalid choice: 'magic'" in r.stderr and "baseline" in r.stderr


def test_console_script_runs(tmp_path):
    exe = Path(sys.executable).with_name("flowdrone")
    if not exe.exists():
        pytest.skip("console script not installed in this environment")
    r = subprocess.run(
        [str(exe), "fly", "--json", "--log-dir", str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["controller"] == "baseline"


def test_fly_serves_live_telemetry_and_refuses_a_bad_address(tmp_path, capsys):
    import socket

    from flowdrone_app.cli import main

    base = ["fly", "--log-dir", str(tmp_path), "--no-dashboard", "--daq", "none"]
    assert main([*base, "--serve", "nowhere:http"]) == 2
    assert "--serve" in capsys.readouterr().err
    with socket.socket() as busy:  # a port in use fails before anything flies, exit 2, naming it
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main([*base, "--serve", f"127.0.0.1:{port}"]) == 2
    assert f"127.0.0.1:{port}" in capsys.readouterr().err


def test_mavsdk_options_are_checked_before_flying(tmp_path, capsys):
    from flowdrone_app.cli import main

    assert main(["fly", "--log-dir", str(tmp_path), "--url", "udpin://0.0.0.0:14540"]) == 2
    assert "only --backend mavsdk" in capsys.readouterr().err
    assert main(["fly", "--backend", "mavsdk", "--log-dir", str(tmp_path), "--url", "udp://:14540"]) == 2
    assert "expected one of" in capsys.readouterr().err
    assert main(["fly", "--log-dir", str(tmp_path), "--inject-fault", "stall"]) == 2
    assert "stall@T:S" in capsys.readouterr().err
