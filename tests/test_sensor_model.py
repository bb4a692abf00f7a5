"""The neural sensor model: training, accuracy, save/load, in_range, bad model files, shipped model, CLI."""

import argparse
import json
import math
import warnings

import numpy as np
import pytest

from flowdrone_app.sensing.calibration import CalibrationError, write_calibration_csv
from flowdrone_app.sensor_cli import PAPER_TARGETS, add_sensor_parser
from flowdrone_app.sensing.mast_model import angle_error_deg, element_volts
from flowdrone_app.sensing.sensor_card import CARD_FILE, DEFAULT_MODEL_DIR, MODEL_FILE, SensorModelError
from flowdrone_app.sensing.sensor_eval import METRIC_KEYS, accuracy_metrics, evaluate
from flowdrone_app.sensing.sensor_model import SensorModel
from flowdrone_app.sensor_training import TrainingRecipe, train_sensor_model
from sim.mast import SyntheticMast
from sim.tunnel import TunnelGrid, grid_sweep, random_sweep

SMALL_GRID = TunnelGrid(
    speeds_m_s=tuple(np.linspace(1.3, 5.0, 10)), angles_deg=tuple(range(0, 360, 5)), samples_per_point=10
)  # 7200 samples
TINY_GRID = TunnelGrid(speeds_m_s=(1.3, 3.0, 5.0), angles_deg=tuple(range(0, 360, 20)), samples_per_point=4)


@pytest.fixture(scope="module")
def trained():
    """A small sweep and the default recipe, shortened: about 8 s on one core."""
    data = grid_sweep(np.random.default_rng(11), grid=SMALL_GRID)
    model, report = train_sensor_model(data, seed=0, recipe=TrainingRecipe(epochs=80, batch_size=128))
    return data, model, report


@pytest.fixture(scope="module")
def test_sweep():
    return random_sweep(np.random.default_rng(12), n_points=300, samples_per_point=5)


@pytest.fixture
def saved(tmp_path, trained):
    return trained[1].save(tmp_path / "model")


def _reference_forward(model, volts):
    """The networks as trained (unfolded float64 numpy), to check the folded float32 inference against."""
    w, c = model.weights, model.card
    v = np.asarray(volts, float)
    x = np.concatenate([v, v * v], axis=1)
    x = (x - np.asarray(c["input_normalization"]["mean"])) / np.asarray(c["input_normalization"]["std"])
    f = {k: a.astype(float) for k, a in w.items()}
    h = np.maximum(x @ f["angle_w0"] + f["angle_b0"], 0)
    h = np.maximum(h @ f["angle_w1"] + f["angle_b1"], 0)
    o = h @ f["angle_w2"] + f["angle_b2"]
    angle = np.arctan2(o[:, 1], o[:, 0]) % (2 * math.pi)
    hs = np.tanh(x @ f["speed_w0"] + f["speed_b0"])
    out = c["output_normalization"]
    speed = (hs @ f["speed_w1"] + f["speed_b1"])[:, 0] * out["speed_std_m_s"] + out["speed_mean_m_s"]
    return speed, angle


# -- metrics -------------------------------------------------------------------------------------------
def test_angle_error_wraps_around():
    assert angle_error_deg(np.radians(359.0), np.radians(1.0)) == pytest.approx(2.0)
    assert angle_error_deg(np.radians(1.0), np.radians(359.0)) == pytest.approx(2.0)
    assert angle_error_deg(np.radians(180.0), np.radians(0.0)) == pytest.approx(180.0)
    m = accuracy_metrics(
        np.array([3.0, 3.1]), np.radians([359.0, 0.5]), np.array([3.0, 3.0]), np.radians([1.0, 0.0])
    )
    assert m["angle_mean_deg"] == pytest.approx(1.25) and m["speed_mean_m_s"] == pytest.approx(0.05)
    assert set(m) == set(METRIC_KEYS)


def test_still_air_has_no_angle_error_but_a_speed_error():
    """A sweep's fans-off rows have no flow direction: left out of the angle errors, kept for speed."""
    m = accuracy_metrics(
        np.array([0.1, 3.0]), np.radians([90.0, 10.0]), np.array([0.0, 3.0]), np.radians([0.0, 12.0])
    )
    assert m["angle_mean_deg"] == pytest.approx(2.0) and m["angle_p95_deg"] == pytest.approx(2.0)
    assert m["speed_mean_m_s"] == pytest.approx(0.05)
    calm = accuracy_metrics(np.array([0.1]), np.array([1.0]), np.array([0.0]), np.array([0.0]))
    assert math.isnan(calm["angle_mean_deg"]) and calm["speed_mean_m_s"] == pytest.approx(0.1)
    still = random_sweep(
        np.random.default_rng(3), n_points=10, samples_per_point=2, speed_range_m_s=(0.0, 0.04)
    )
    r = evaluate(SensorModel.load(DEFAULT_MODEL_DIR), still)
    assert r["still_air_rows"] == r["n_samples"] == 20 and r["ratio"]["angle_mean_deg"] is None
    assert math.isnan(r["network"]["angle_mean_deg"]) and r["network"]["speed_mean_m_s"] < 0.1


# -- training and accuracy -------------------------------------------------------------------------
def test_small_sweep_reaches_the_stated_accuracy(trained, test_sweep):
    _, model, report = trained
    r = evaluate(model, test_sweep)
    net, phys = r["network"], r["physical"]
    # measured over training seeds 0-2: network 0.62-0.68 / 1.57-1.73 deg, 0.027-0.029 / 0.064-0.067 m/s;
    # physical 0.47 / 1.19 deg, 0.021 / 0.049 m/s; ratios 1.28-1.45 with this shortened recipe
    assert net["angle_mean_deg"] < 1.0 and net["angle_p95_deg"] < 2.6
    assert net["speed_mean_m_s"] < 0.042 and net["speed_p95_m_s"] < 0.095
    assert all(net[k] < PAPER_TARGETS[k] for k in METRIC_KEYS)
    assert all(r["ratio"][k] < 2.0 for k in METRIC_KEYS)
    assert phys["angle_mean_deg"] < 0.7 and r["in_range_fraction"] == 1.0
    # the training report holds the same kind of metrics on its own held-out split
    assert report["n_samples"] == 1440 and report["n_train"] == 5760
    assert report["network"]["angle_mean_deg"] < 1.0 and report["ratio"]["speed_mean_m_s"] < 2.0


def test_numpy_inference_matches_the_trained_networks(trained, test_sweep):
    _, model, _ = trained
    speed, angle, _ = model.predict(test_sweep.volts)
    ref_speed, ref_angle = _reference_forward(model, test_sweep.volts)
    assert np.max(angle_error_deg(angle, ref_angle)) < 0.01
    assert np.max(np.abs(speed - ref_speed)) < 1e-3
    assert speed.dtype == angle.dtype == np.float64
    assert angle.min() >= 0.0 and angle.max() < 2 * math.pi


def test_control_loop_form_equals_predict(trained, test_sweep):
    """predict_air_xy (the estimator's fast form) gives predict's air velocity and range verdict."""
    _, model, _ = trained
    p = SyntheticMast.unit_params(1)
    volts = np.vstack(
        [test_sweep.volts[:200], element_volts(p, np.array([0.3, 8.0]), np.radians([0.0, 90.0]))]
    )
    speed, angle, in_range = model.predict(volts)
    out = np.ones((3, len(volts)))
    air, mask = model.predict_air_xy(volts, out=out)
    assert air is out and (out[2] == 1.0).all()  # the row of ones is left alone
    assert np.allclose(air[0], speed * np.cos(angle), atol=2e-4)
    assert np.allclose(air[1], speed * np.sin(angle), atol=2e-4)
    assert mask is not None and np.array_equal(mask, in_range) and not mask[-2:].any()
    air2, mask2 = model.predict_air_xy(test_sweep.volts[:25])
    assert mask2 is None and air2.shape == (2, 25)  # None: every row in range


def test_predictions_are_fresh_arrays(trained, test_sweep):
    _, model, _ = trained
    s1, a1, r1 = model.predict(test_sweep.volts[:25])
    keep = s1.copy(), a1.copy(), r1.copy()
    model.predict(test_sweep.volts[25:50])
    assert all(np.array_equal(k, x) for k, x in zip(keep, (s1, a1, r1), strict=True))


def test_training_is_deterministic_for_a_seed():
    data = grid_sweep(np.random.default_rng(0), grid=TINY_GRID)
    recipe = TrainingRecipe(epochs=3, batch_size=64)
    a, _ = train_sensor_model(data, seed=4, recipe=recipe)
    b, _ = train_sensor_model(data, seed=4, recipe=recipe)
    c, _ = train_sensor_model(data, seed=5, recipe=recipe)
    assert all(np.array_equal(a.weights[k], b.weights[k]) for k in a.weights)
    assert not np.array_equal(a.weights["angle_w1"], c.weights["angle_w1"])


def test_training_rejects_unusable_data():
    one_speed = TunnelGrid(speeds_m_s=(3.0,), angles_deg=tuple(range(0, 360, 10)), samples_per_point=2)
    data = grid_sweep(np.random.default_rng(0), grid=one_speed)
    with pytest.raises(CalibrationError, match="one speed"):
        train_sensor_model(data, seed=0, epochs=1)


def test_card_holds_what_the_estimator_and_a_reviewer_need(trained):
    data, model, _ = trained
    c = model.card
    assert c["format_version"] == 1
    assert c["architecture"]["angle_net"]["layers"] == [10, 64, 64, 2]
    assert c["architecture"]["angle_net"]["activation"] == "relu"
    assert c["architecture"]["speed_net"]["layers"] == [10, 32, 1]
    assert c["architecture"]["speed_net"]["activation"] == "tanh"
    assert len(c["input_normalization"]["mean"]) == 10
    assert len(c["training_input_range_v"]["min"]) == 5
    assert c["training_speed_range_m_s"]["min"] == pytest.approx(1.3)
    assert c["training_data"]["rows"] == len(data) and len(c["training_data"]["sha256"]) == 64
    assert c["training_data"]["source"] == data.source
    assert c["training"]["seed"] == 0 and c["training"]["epochs"] == 80 and c["training"]["wall_time_s"] > 0
    assert set(c["test_metrics"]["network"]) == set(METRIC_KEYS) == set(c["test_metrics"]["physical"])
    assert np.allclose(model.physical_params.king_b, SyntheticMast.unit_params(1).king_b, rtol=0.05)


# -- save and load --------------------------------------------------------------------------------------
def test_saved_and_loaded_model_predicts_identically(trained, saved, test_sweep):
    _, model, _ = trained
    assert sorted(p.name for p in saved.iterdir()) == [CARD_FILE, MODEL_FILE]
    loaded = SensorModel.load(saved)
    for x, y in zip(model.predict(test_sweep.volts), loaded.predict(test_sweep.volts), strict=True):
        assert np.array_equal(x, y)
    assert loaded.card == model.card
    with np.load(saved / MODEL_FILE, allow_pickle=False) as npz:
        assert set(npz.files) == set(model.weights)


# -- in_range -------------------------------------------------------------------------------------------
def test_training_data_is_in_range(trained):
    data, model, _ = trained
    assert model.predict(data.volts)[2].all()


def test_nan_and_inf_give_in_range_false_never_an_exception(trained, test_sweep):
    _, model, _ = trained
    v = test_sweep.volts[:8].copy()
    v[1, 0] = np.nan
    v[2, 4] = np.inf
    v[3, 2] = -np.inf
    v[4] = np.nan
    v[5, 1] = 1e30
    v[6, 3] = -1e300
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        speed, angle, ok = model.predict(v)
    assert ok.tolist() == [True, False, False, False, False, False, False, True]
    clean_s, clean_a, _ = model.predict(test_sweep.volts[:8])  # bad rows leave the others untouched
    assert np.array_equal(speed[[0, 7]], clean_s[[0, 7]]) and np.array_equal(angle[[0, 7]], clean_a[[0, 7]])
    pair_s, pair_a, _ = model.predict(test_sweep.volts[[0, 7]])  # float32 BLAS: ulps with the batch size
    assert np.allclose(speed[[0, 7]], pair_s, atol=1e-5) and np.allclose(angle[[0, 7]], pair_a, atol=1e-5)


def test_out_of_range_voltages_give_in_range_false(trained):
    _, model, _ = trained
    lo, hi = model.input_range_v
    p = SyntheticMast.unit_params(1)
    v = element_volts(p, np.full(6, 3.0), np.radians([0.0, 60.0, 120.0, 180.0, 240.0, 300.0]))
    assert model.predict(v)[2].all()
    for ch in range(5):
        up, down = v.copy(), v.copy()
        up[:, ch] = hi[ch] + 0.01
        down[:, ch] = lo[ch] - 0.01
        assert not model.predict(up)[2].any()
        assert not model.predict(down)[2].any()


def test_speeds_outside_the_tunnel_range_are_flagged(trained):
    _, model, _ = trained
    p = SyntheticMast.unit_params(1)
    theta = np.radians(np.arange(0.0, 360.0, 10.0))
    for speed in (0.3, 7.0, 10.0):
        v = element_volts(p, np.full(len(theta), speed), theta)
        assert not model.predict(v)[2].any(), speed
    lo, hi = model.speed_range_m_s
    assert lo < 1.3 and 5.0 < hi < 5.5


def test_wrong_shape_is_a_usage_error(trained):
    with pytest.raises(ValueError, match="shape"):
        trained[1].predict(np.ones((4, 3)))


# -- model files that are not a model --------------------------------------------------------------------
def _corrupt_card(saved, edit):
    card = json.loads((saved / CARD_FILE).read_text())
    edit(card)
    (saved / CARD_FILE).write_text(json.dumps(card))


def _del(path):
    def edit(card):
        node = card
        *parents, last = path.split(".")
        for key in parents:
            node = node[key]
        del node[last]

    return edit


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (_del("format_version"), "missing field 'format_version'"),
        (lambda c: c.update(format_version=2), "format_version 2 is not supported"),
        (_del("architecture.angle_net.layers"), "missing field 'architecture.angle_net.layers'"),
        (_del("input_normalization"), "missing field 'input_normalization.mean'"),
        (_del("physical_params"), "missing field 'physical_params'"),
        (_del("training_data.sha256"), "missing field 'training_data.sha256'"),
        (lambda c: c["architecture"]["angle_net"].update(layers=[10, 64, 64, 64, 2]), "angle_net.layers"),
        (lambda c: c["architecture"]["speed_net"].update(activation="relu"), "speed_net.activation"),
        (lambda c: c["architecture"].update(features="cubes"), "architecture.features"),
        (lambda c: c["input_normalization"].update(std=[0.0] * 10), "std must be > 0"),
        (lambda c: c["input_normalization"].update(mean=[1.0] * 3), "input_normalization.mean must be 10"),
        (lambda c: c["physical_params"].pop("king_b"), "physical_params"),
        (lambda c: c["training_speed_range_m_s"].update(min=-1.0), "training_speed_range_m_s"),
    ],
)
def test_bad_card_gives_sensor_model_error_naming_the_file(saved, edit, needle):
    _corrupt_card(saved, edit)
    with pytest.raises(SensorModelError) as exc:
        SensorModel.load(saved)
    assert needle in str(exc.value)
    assert str(saved / CARD_FILE) in str(exc.value)


def test_card_not_json(saved):
    (saved / CARD_FILE).write_text("{not json")
    with pytest.raises(SensorModelError, match="not a valid JSON model card") as exc:
        SensorModel.load(saved)
    assert CARD_FILE in str(exc.value)
    (saved / CARD_FILE).write_text("[1, 2]")
    with pytest.raises(SensorModelError, match="must be a JSON object"):
        SensorModel.load(saved)


def test_missing_dir_file_or_parts(tmp_path, saved):
    with pytest.raises(SensorModelError, match="no such directory"):
        SensorModel.load(tmp_path / "nowhere")
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(SensorModelError, match="not a directory"):
        SensorModel.load(f)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SensorModelError, match=f"{CARD_FILE}: missing"):
        SensorModel.load(empty)
    (saved / MODEL_FILE).unlink()
    with pytest.raises(SensorModelError, match=f"{MODEL_FILE}: missing"):
        SensorModel.load(saved)


def test_npz_that_is_not_an_npz(saved):
    (saved / MODEL_FILE).write_bytes(b"this is not a zip archive at all")
    with pytest.raises(SensorModelError, match="not a readable npz archive") as exc:
        SensorModel.load(saved)
    assert str(saved / MODEL_FILE) in str(exc.value)
    with (saved / MODEL_FILE).open("wb") as f:
        np.save(f, np.ones(3))  # a single .npy array under the npz's name
    with pytest.raises(SensorModelError, match="not an npz archive"):
        SensorModel.load(saved)


def test_npz_with_pickled_objects_is_refused(saved, trained):
    weights = dict(trained[1].weights)
    weights["angle_w1"] = np.array([{"evil": 1}], dtype=object)
    with (saved / MODEL_FILE).open("wb") as f:
        np.savez(f, **weights)
    with pytest.raises(SensorModelError, match="cannot be read"):
        SensorModel.load(saved)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda w: w.pop("speed_w1"), "missing array 'speed_w1'"),
        (lambda w: w.update(angle_w1=np.ones((64, 63), np.float32)), "'angle_w1' has shape (64, 63)"),
        (lambda w: w.update(angle_b0=np.full(64, np.nan, np.float32)), "'angle_b0' holds non-finite"),
        (lambda w: w.update(speed_b1=np.ones(1, np.int64)), "'speed_b1' must be floating point"),
    ],
)
def test_bad_weights(saved, trained, change, needle):
    weights = dict(trained[1].weights)
    change(weights)
    with (saved / MODEL_FILE).open("wb") as f:
        np.savez(f, **weights)
    with pytest.raises(SensorModelError) as exc:
        SensorModel.load(saved)
    assert needle in str(exc.value) and MODEL_FILE in str(exc.value)


def test_sensor_model_error_is_a_value_error():
    assert issubclass(SensorModelError, ValueError)


# -- the shipped model -------------------------------------------------------------------------------
def test_shipped_model_loads_and_meets_the_paper_targets():
    model = SensorModel.load(DEFAULT_MODEL_DIR)
    assert DEFAULT_MODEL_DIR.name == "mast_unit1" and DEFAULT_MODEL_DIR.parent.name == "sensor"
    assert sum(p.stat().st_size for p in DEFAULT_MODEL_DIR.iterdir()) < 200_000
    c = model.card
    assert c["training_data"]["rows"] == 108000 and c["training"]["seed"] == 0
    assert all(c["test_metrics"]["ratio"][k] <= 1.2 for k in METRIC_KEYS)
    # trained 0-7 m/s: still air (hover before the gust) and the gust plus motion stay in range
    calm_and_fast = random_sweep(
        np.random.default_rng(7), n_points=50, samples_per_point=2, speed_range_m_s=(0.0, 6.8)
    )
    assert model.predict(calm_and_fast.volts)[2].mean() > 0.95
    fresh = random_sweep(np.random.default_rng(2024), n_points=400, samples_per_point=5)
    r = evaluate(model, fresh)
    assert all(r["network"][k] <= PAPER_TARGETS[k] for k in METRIC_KEYS)
    assert all(r["ratio"][k] <= 1.2 for k in METRIC_KEYS), r["ratio"]


# -- the CLI handlers -------------------------------------------------------------------------------
def _cli(argv):
    parser = argparse.ArgumentParser(prog="flowdrone")
    add_sensor_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_synth_train_evaluate(tmp_path, capsys):
    grid_csv, test_csv, model_dir = tmp_path / "grid.csv", tmp_path / "test.csv", tmp_path / "m"
    assert _cli(["sensor", "synth", "--out", str(grid_csv), "--seed", "3", "--samples-per-point", "1"]) == 0
    assert (
        _cli(
            [
                "sensor",
                "synth",
                "--out",
                str(test_csv),
                "--seed",
                "3",
                "--test",
                "--points",
                "50",
                "--samples-per-point",
                "2",
            ]
        )
        == 0
    )
    grid_lines = grid_csv.read_text().splitlines()
    assert grid_lines[0] == "speed_m_s,angle_deg,v1,v2,v3,v4,v5" and len(grid_lines) == 1 + 24 * 120
    assert len(test_csv.read_text().splitlines()) == 1 + 100
    assert (
        _cli(
            [
                "sensor",
                "train",
                str(grid_csv),
                "--out",
                str(model_dir),
                "--epochs",
                "2",
                "--seed",
                "1",
                "--source",
                "a test sweep",
            ]
        )
        == 0
    )
    assert "speed error, p95" in capsys.readouterr().out
    assert SensorModel.load(model_dir).card["training"]["epochs"] == 2
    assert _cli(["sensor", "evaluate", str(model_dir), str(test_csv), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_samples"] == 100
    for key in ("network", "physical", "ratio"):
        assert set(out[key]) == {"angle_mean_deg", "angle_p95_deg", "speed_mean_m_s", "speed_p95_m_s"}
    assert out["physical"]["angle_mean_deg"] < 1.5  # the card's physical params are a real fit
    assert _cli(["sensor", "evaluate", str(model_dir), str(test_csv)]) == 0
    assert "angle error" in capsys.readouterr().out


def test_cli_synth_streams_differ(tmp_path):
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    _cli(["sensor", "synth", "--out", str(a), "--seed", "0", "--samples-per-point", "1"])
    _cli(["sensor", "synth", "--out", str(b), "--seed", "1", "--samples-per-point", "1"])
    assert a.read_text() != b.read_text()


def test_cli_errors_are_raised_for_main_to_report(tmp_path, saved):
    csv = write_calibration_csv(
        random_sweep(np.random.default_rng(0), n_points=5, samples_per_point=1), tmp_path / "ok.csv"
    )
    with pytest.raises(SensorModelError, match="no such directory"):
        _cli(["sensor", "evaluate", str(tmp_path / "nomodel"), str(csv)])
    with pytest.raises(CalibrationError, match="no such file"):
        _cli(["sensor", "evaluate", str(saved), str(tmp_path / "missing.csv")])
    with pytest.raises(CalibrationError, match="no such file"):
        _cli(["sensor", "train", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "m")])
    with pytest.raises(SystemExit):
        _cli(["sensor", "synth", "--out", str(tmp_path / "x.csv"), "--seed", "-1"])


def test_cli_synth_speed_range(tmp_path):
    out = tmp_path / "wide.csv"
    assert (
        _cli(["sensor", "synth", "--out", str(out), "--samples-per-point", "1", "--speed-range", "0", "7"])
        == 0
    )
    speeds = [float(line.split(",")[0]) for line in out.read_text().splitlines()[1:]]
    assert min(speeds) == 0.0 and max(speeds) == 7.0
    with pytest.raises(CalibrationError, match="speed-range"):
        _cli(["sensor", "synth", "--out", str(out), "--speed-range", "3", "1"])
