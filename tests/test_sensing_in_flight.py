"""The MAST pipeline in flight: synthetic voltages -> sensor model -> world wind, recorded and replayed."""

import json
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.backends.daq import load_recording
from flowdrone_app.cli import main
from flowdrone_app.runtime.flight_log import read_log

SHORT = ["--set", "mission.calm_time_s=2", "--set", "mission.gust_time_s=4"]


def _fly(tmp_path, *extra):
    from contextlib import redirect_stdout
    from io import StringIO

    buf = StringIO()
    with redirect_stdout(buf):
        rc = main(["fly", "--json", "--log-dir", str(tmp_path), "--seed", "4", *SHORT, *extra])
    assert rc == 0
    return json.loads(buf.getvalue())


@pytest.fixture(scope="module")
def sensor_flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sensor")
    return tmp, _fly(tmp)


def test_estimate_follows_the_true_wind_and_both_are_logged(sensor_flight):
    _tmp, res = sensor_flight
    cols = {k: np.array(v) for k, v in read_log(Path(res["log_path"])).items()}
    t = cols["t_s"]
    valid = cols["wind_est_valid"] > 0
    assert valid.mean() > 0.95, res["sensing"]
    gust = (t > 3.5) & valid
    err = np.abs(cols["wind_est_enu_x_m_s"][gust] - cols["wind_true_enu_x_m_s"][gust])
    assert err.mean() < 0.35  # the rolling max rides on the top of the turbulence: biased a little high
    assert np.abs(cols["wind_est_enu_y_m_s"][gust]).mean() < 0.2
    calm = (t < 1.8) & valid
    assert np.abs(cols["wind_est_enu_x_m_s"][calm]).mean() < 0.3
    assert res["sensing"]["samples"] == pytest.approx(6000, abs=30)
    assert res["sensing"]["sensor_kernel"] in ("numpy", "c-avx2", "c-sse2", "c-neon", "c")


def test_raw_voltages_are_recorded_at_1khz(sensor_flight):
    _tmp, res = sensor_flight
    rows = load_recording(Path(res["sensing"]["daq_recording"]))
    assert rows.shape[1] == 8 and len(rows) == res["sensing"]["samples"]
    assert np.allclose(np.diff(rows[:, 0]), 0.001)
    assert np.all((rows[:, 2:7] > 0.5) & (rows[:, 2:7] < 5.0))


def test_replay_reproduces_the_recorded_estimates_exactly(sensor_flight, tmp_path):
    _tmp, res = sensor_flight
    replay = _fly(tmp_path, "--daq", f"replay:{res['sensing']['daq_recording']}")
    a = read_log(Path(res["log_path"]))
    b = read_log(Path(replay["log_path"]))
    for col in ("wind_est_enu_x_m_s", "wind_est_enu_y_m_s", "wind_raw_enu_x_m_s", "wind_est_valid"):
        assert np.array_equal(np.array(a[col]), np.array(b[col]), equal_nan=True), col


def test_the_numpy_path_flies_the_same_as_the_kernel(sensor_flight, tmp_path):
    """``--sensor-kernel numpy`` rules the compiled kernel out: the same estimates to float32 precision."""
    _tmp, res = sensor_flight
    other = _fly(tmp_path, "--sensor-kernel", "numpy")
    assert other["sensing"]["sensor_kernel"] == "numpy"
    a = read_log(Path(res["log_path"]))
    b = read_log(Path(other["log_path"]))
    for col in ("wind_est_enu_x_m_s", "wind_est_enu_y_m_s", "pos_enu_x_m"):
        assert np.allclose(np.array(a[col]), np.array(b[col]), atol=1e-4, equal_nan=True), col


def test_truth_source(tmp_path):
    res = _fly(tmp_path, "--wind-source", "truth")
    cols = read_log(Path(res["log_path"]))
    est, true = np.array(cols["wind_est_enu_x_m_s"]), np.array(cols["wind_true_enu_x_m_s"])
    t = np.array(cols["t_s"])
    assert np.abs(est - true)[t > 3.5].mean() < 0.3 and np.all(np.array(cols["wind_est_valid"]) == 1)


def test_missing_sensor_model_is_a_clear_error(tmp_path, capsys):
    rc = main(["fly", "--sensor-model", str(tmp_path / "nope"), "--log-dir", str(tmp_path / "logs")])
    assert rc == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()  # nothing flown, nothing written
