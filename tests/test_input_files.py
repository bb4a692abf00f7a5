"""Bad policy and sensor-model files are refused before a flight, with an error naming file and field.

Each case writes a corrupted copy of a shipped policy (``policies/wind-aware``) or of the shipped sensor
model (``policies/sensor/mast_unit1``) into ``tmp_path`` and checks that loading raises the specific
error (:class:`PolicyError` / :class:`SensorModelError`) and that its message names the file and the
field. The end-to-end cases run ``flowdrone fly`` on such a copy: exit 2, the message on stderr, and no
flight log written.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flowdrone_app.cli import main
from flowdrone_app.core.observation import LAYOUTS
from flowdrone_app.models.policy import (
    OBS_STD_MIN,
    PolicyError,
    ResidualPolicy,
    shipped_policy_dir,
)
from flowdrone_app.sensing.sensor_card import CARD_FILE, DEFAULT_MODEL_DIR, MODEL_FILE, SensorModelError
from flowdrone_app.sensing.sensor_model import SensorModel

Card = dict[str, Any]
Arrays = dict[str, np.ndarray]


# --- helpers ---------------------------------------------------------------------------------------
def _copy_policy(tmp_path: Path, controller: str = "wind-aware") -> Path:
    return Path(shutil.copytree(shipped_policy_dir(controller), tmp_path / f"policy-{controller}"))


def _copy_sensor(tmp_path: Path) -> Path:
    return Path(shutil.copytree(DEFAULT_MODEL_DIR, tmp_path / "sensor"))


def _edit_json(path: Path, edit: Callable[[Card], Any]) -> None:
    card = json.loads(path.read_text(encoding="utf-8"))
    replaced = edit(card)
    path.write_text(json.dumps(card if replaced is None else replaced), encoding="utf-8")


def _edit_npz(path: Path, edit: Callable[[Arrays], None]) -> None:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    with path.open("wb") as f:
        np.savez(f, **arrays)


def _set(array: str, index: tuple[int, ...], value: float) -> Callable[[Arrays], None]:
    def edit(a: Arrays) -> None:
        a[array] = a[array].copy()
        a[array][index] = value

    return edit


def _put(**new: np.ndarray) -> Callable[[Arrays], None]:
    return lambda a: a.update(new)


def _drop(*names: str) -> Callable[[Arrays], None]:
    def edit(a: Arrays) -> None:
        for n in names:
            del a[n]

    return edit


def _policy_error(policy_dir: Path, expect_layout: str | None = None) -> str:
    with pytest.raises(PolicyError) as exc:
        ResidualPolicy.load(policy_dir, expect_layout=expect_layout)
    assert "Traceback" not in str(exc.value)
    return str(exc.value)


def _sensor_error(model_dir: Path) -> str:
    with pytest.raises(SensorModelError) as exc:
        SensorModel.load(model_dir)
    return str(exc.value)


# --- the shipped files load ------------------------------------------------------------------------
@pytest.mark.parametrize("controller", ["wind-aware", "wind-unaware"])
def test_shipped_policies_load_with_their_training_metadata(controller):
    from sim.training.run import CONTROLLER_LAYOUTS

    layout = CONTROLLER_LAYOUTS[controller]  # what `flowdrone train --controller` trains: the shipped one's
    policy = ResidualPolicy.load(shipped_policy_dir(controller), expect_layout=layout)
    assert policy.layout is LAYOUTS[layout]
    assert [w.shape for w, _ in policy.weights] == [(128, LAYOUTS[layout].size), (128, 128), (4, 128)]
    assert policy.obs_std.min() >= OBS_STD_MIN
    for key in ("controller", "recipe", "scenario", "final_eval", "seed", "evaluation", "shipped_from"):
        assert key in policy.card, key
    action = policy.act(np.zeros(LAYOUTS[layout].size))
    assert action.shape == (4,) and np.isfinite(action).all()


def test_shipped_sensor_model_loads():
    model = SensorModel.load(DEFAULT_MODEL_DIR)
    speed, angle, in_range = model.predict(np.full((1, 5), 1.9))
    assert np.isfinite(speed).all() and np.isfinite(angle).all() and in_range.all()


def test_a_saved_policy_round_trips_and_new_metadata_keys_load(tmp_path):
    shipped = ResidualPolicy.load(shipped_policy_dir("wind-unaware"))
    shipped.save(tmp_path / "p", {**shipped.card, "operator_note": "flown at the field on day 3"})
    again = ResidualPolicy.load(tmp_path / "p", expect_layout="wind-unaware")
    obs = np.random.default_rng(0).normal(size=(20, 12))
    assert np.array_equal(again.act(obs), shipped.act(obs))
    assert again.card["operator_note"] == "flown at the field on day 3"


def test_integer_weights_are_cast_to_float(tmp_path):
    d = _copy_policy(tmp_path, "wind-unaware")
    _edit_npz(d / "policy.npz", lambda a: a.update(b2=np.zeros(4, np.int64)))
    policy = ResidualPolicy.load(d)
    assert policy.weights[2][1].dtype == np.float64 and not policy.weights[2][1].any()


# --- policy cards ----------------------------------------------------------------------------------
def _del_key(*path: str) -> Callable[[Card], None]:
    def edit(card: Card) -> None:
        node = card
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return edit


def _update(section: str | None = None, **values: Any) -> Callable[[Card], None]:
    return lambda card: (card[section] if section else card).update(values)


@pytest.mark.parametrize(
    ("edit", "field", "why"),
    [
        pytest.param(lambda c: [c], "JSON list", "must be an object", id="card-is-a-list"),
        pytest.param(lambda c: "policy", "JSON string", "must be an object", id="card-is-a-string"),
        pytest.param(_update(format_version=2), "format_version = 2", "reads format 1", id="format-2"),
        pytest.param(_update(format_version=True), "format_version = True", "format 1", id="format-bool"),
        pytest.param(
            _update("residual", rate_scal=1), "residual.rate_scal = 1", "unknown key", id="residual-typo"
        ),
        pytest.param(
            _update("residual", rate_scale_rad_s=5.0),
            "residual.rate_scale_rad_s = 5.0",
            "must be finite, in [0.0, 0.5]",
            id="residual-too-large",
        ),
        pytest.param(
            _update("residual", thrust_scale_n=float("nan")),
            "residual.thrust_scale_n = nan",
            "must be finite",
            id="residual-nan",
        ),
        pytest.param(
            _update("residual", px4_rate_clip_rad_s="0.1"),
            "residual.px4_rate_clip_rad_s = '0.1'",
            "valid number",
            id="residual-string",
        ),
        pytest.param(
            _del_key("residual", "thrust_scale_n"),
            "residual.thrust_scale_n",
            "missing",
            id="residual-key-gone",
        ),
        pytest.param(_del_key("residual"), "residual", "missing", id="no-residual"),
        pytest.param(_update(residual=[0.3, 1, 0.1]), "residual = [0.3, 1, 0.1]", "dict", id="residual-list"),
        pytest.param(
            _update("layout", fields="pos,vel"), "layout.fields = 'pos,vel'", "list", id="fields-str"
        ),
        pytest.param(
            lambda c: c["layout"]["fields"].__setitem__(0, "pos_err_enu_m"),
            "layout.fields[0] = 'pos_err_enu_m'",
            "tuple",
            id="field-not-a-list",
        ),
        pytest.param(
            lambda c: c["layout"]["fields"][0].__setitem__(1, 3.5),
            "layout.fields[0][1] = 3.5",
            "integer",
            id="field-width-float",
        ),
        pytest.param(_update("layout", fieldz=[]), "layout.fieldz = []", "unknown key", id="layout-typo"),
        pytest.param(
            _update("layout", name="wind-aware-z"),
            "layout.name = 'wind-aware-z'",
            "unknown",
            id="layout-name",
        ),
        pytest.param(_update("layout", size=23), "layout.size = 23", "has 22 inputs", id="layout-size"),
        pytest.param(
            lambda c: c["layout"]["fields"][4].__setitem__(2, 4.0),
            "layout.fields",
            "trained for another observation",
            id="layout-scale-changed",
        ),
        pytest.param(_del_key("layout"), "layout", "missing", id="no-layout"),
        pytest.param(_update(activation="gelu"), "activation = 'gelu'", "'tanh' or 'relu'", id="activation"),
        pytest.param(_del_key("activation"), "activation", "missing", id="no-activation"),
        pytest.param(
            _update(hidden_sizes=[64, 64]), "hidden_sizes = [64, 64]", "[128, 128]", id="hidden-sizes"
        ),
        pytest.param(
            _update(hidden_sizes=[128, 0]), "hidden_sizes[1] = 0", "greater than 0", id="hidden-zero"
        ),
    ],
)
def test_a_bad_policy_card_is_refused_naming_the_field(tmp_path, edit, field, why):
    d = _copy_policy(tmp_path)
    _edit_json(d / "card.json", edit)
    msg = _policy_error(d)
    assert str(d / "card.json") in msg
    assert field in msg and why in msg, msg


def test_the_controller_s_layout_is_enforced(tmp_path):
    msg = _policy_error(_copy_policy(tmp_path), expect_layout="wind-unaware")
    assert "layout.name = 'wind-aware'" in msg and "needs 'wind-unaware'" in msg


def test_a_card_that_is_not_json_is_refused(tmp_path):
    d = _copy_policy(tmp_path)
    (d / "card.json").write_text("{'format_version': 1", encoding="utf-8")
    assert f"{d / 'card.json'}: not a JSON model card" in _policy_error(d)


def test_every_card_problem_is_listed_one_per_line(tmp_path):
    d = _copy_policy(tmp_path)
    _edit_json(d / "card.json", _update("residual", rate_scal=1, thrust_scale=2))
    lines = _policy_error(d).splitlines()
    assert len(lines) == 2 and all(line.startswith(str(d / "card.json")) for line in lines)
    assert "residual.rate_scal = 1" in lines[0] and "residual.thrust_scale = 2" in lines[1]


# --- policy arrays ---------------------------------------------------------------------------------
H = 128  # the shipped hidden size


@pytest.mark.parametrize(
    ("edit", "field", "why"),
    [
        pytest.param(_set("b0", (5,), np.inf), "b0[5] = inf", "must be finite", id="inf-bias"),
        pytest.param(_set("w1", (3, 7), np.nan), "w1[3, 7] = nan", "must be finite", id="nan-weight"),
        pytest.param(_set("w2", (0, 0), -np.inf), "w2[0, 0] = -inf", "must be finite", id="inf-weight"),
        pytest.param(
            _put(w1=np.zeros((H, 64)), b1=np.zeros(H)),
            "w1: shape (128, 64)",
            "w0 gives 128 outputs",
            id="w1-in",
        ),
        pytest.param(_put(b1=np.zeros(64)), "b1: shape (64,)", "w1 has 128 outputs", id="b1-length"),
        pytest.param(_put(w0=np.zeros((H, 21))), "w0: shape (128, 21)", "gives 22 inputs", id="w0-in"),
        pytest.param(
            _put(w2=np.zeros((3, H)), b2=np.zeros(3)), "w2: shape (3, 128)", "4 outputs", id="last-out"
        ),
        pytest.param(_put(w1=np.zeros(H * H)), "w1: shape (16384,)", "must be 2-D", id="w-1d"),
        pytest.param(_put(b0=np.zeros((H, 1))), "b0: shape (128, 1)", "must be 1-D", id="b-2d"),
        pytest.param(_drop("w1", "b1"), "w1: missing", "without gaps", id="gap"),
        pytest.param(_drop("b2"), "b2: missing", "without gaps", id="no-bias"),
        pytest.param(_put(w3=np.zeros((4, 4))), "b3: missing", "without gaps", id="extra-layer-no-bias"),
        pytest.param(
            _drop("w0", "b0", "w1", "b1", "w2", "b2"), "w0, b0: missing", "no layers", id="no-layers"
        ),
        pytest.param(_put(dropout=np.zeros(3)), "array 'dropout'", "unexpected", id="extra-array"),
        pytest.param(_put(w01=np.zeros(3)), "array 'w01'", "unexpected", id="odd-name"),
        pytest.param(_drop("obs_std"), "obs_std: missing", "normalization", id="no-obs-std"),
        pytest.param(_set("obs_std", (4,), 0.0), "obs_std[4] = 0.0", f">= {OBS_STD_MIN}", id="std-zero"),
        pytest.param(
            _set("obs_std", (4,), -0.5), "obs_std[4] = -0.5", f">= {OBS_STD_MIN}", id="std-negative"
        ),
        pytest.param(_set("obs_std", (4,), 1e-9), "obs_std[4] = 1e-09", f">= {OBS_STD_MIN}", id="std-tiny"),
        pytest.param(_set("obs_std", (2,), np.nan), "obs_std[2] = nan", "must be finite", id="std-nan"),
        pytest.param(_set("obs_std", (2,), np.inf), "obs_std[2] = inf", "must be finite", id="std-inf"),
        pytest.param(_set("obs_mean", (0,), np.nan), "obs_mean[0] = nan", "must be finite", id="mean-nan"),
        pytest.param(_put(obs_mean=np.zeros(12)), "obs_mean: shape (12,)", "has 22 inputs", id="mean-shape"),
        pytest.param(
            _put(w0=np.zeros((H, 22), np.complex128)), "w0: dtype complex128", "real numbers", id="complex"
        ),
        pytest.param(_put(b0=np.array(["0.1"] * H)), "b0: dtype <U3", "real numbers", id="strings"),
        pytest.param(_put(b0=np.zeros(H, bool)), "b0: dtype bool", "real numbers", id="bools"),
        pytest.param(_put(w0=np.full((H, 22), 1e307)), "w0, b0", "overflow", id="finite-but-overflowing"),
    ],
)
def test_bad_policy_arrays_are_refused_naming_the_array(tmp_path, edit, field, why):
    d = _copy_policy(tmp_path)
    _edit_npz(d / "policy.npz", edit)
    msg = _policy_error(d)
    assert str(d / "policy.npz") in msg
    assert field in msg and why in msg, msg


def test_hidden_sizes_must_match_the_arrays(tmp_path):
    d = _copy_policy(tmp_path)
    _edit_npz(d / "policy.npz", _put(w0=np.zeros((64, 22)), b0=np.zeros(64), w1=np.zeros((H, 64))))
    msg = _policy_error(d)
    assert str(d / "card.json") in msg and "hidden_sizes = [128, 128]" in msg and "[64, 128]" in msg


def test_pickled_arrays_and_non_npz_files_are_refused(tmp_path):
    d = _copy_policy(tmp_path)
    _edit_npz(d / "policy.npz", _put(w0=np.array([{"evil": 1}], dtype=object)))
    msg = _policy_error(d)
    assert str(d / "policy.npz") in msg and "array 'w0' cannot be read" in msg
    with (d / "policy.npz").open("wb") as f:
        np.save(f, np.ones(3))  # one .npy array under the npz's name
    assert f"{d / 'policy.npz'}: not a weights file" in _policy_error(d)


def test_save_refuses_a_policy_that_load_would_refuse_and_writes_nothing(tmp_path):
    size = LAYOUTS["wind-unaware"].size
    weights = [(np.zeros((8, size)), np.zeros(8)), (np.full((4, 8), np.nan), np.zeros(4))]
    policy = ResidualPolicy(LAYOUTS["wind-unaware"], weights, "tanh", np.zeros(size), np.ones(size))
    with pytest.raises(PolicyError, match=r"policy\.npz: w1\[0, 0\] = nan: must be finite"):
        policy.save(tmp_path / "out")
    assert not (tmp_path / "out").exists()


# --- flowdrone fly on a bad policy: exit 2, the message, no flight log -------------------------------
def _fly(policy_dir: Path, log_dir: Path, *extra: str) -> int:
    return main(
        [
            "fly",
            "--controller",
            "wind-aware",
            "--policy",
            str(policy_dir),
            "--no-dashboard",
            "--log-dir",
            str(log_dir),
            "--json",
            *extra,
        ]
    )


@pytest.mark.parametrize(
    ("corrupt", "file", "field"),
    [
        pytest.param(
            lambda d: _edit_npz(d / "policy.npz", _set("b0", (0,), np.inf)),
            "policy.npz",
            "b0[0] = inf",
            id="inf",
        ),
        pytest.param(
            lambda d: _edit_json(d / "card.json", _update("residual", rate_scal=1)),
            "card.json",
            "residual.rate_scal",
            id="residual-typo",
        ),
        pytest.param(
            lambda d: _edit_json(d / "card.json", lambda c: [c]), "card.json", "JSON list", id="list"
        ),
    ],
)
def test_fly_with_a_bad_policy_exits_2_and_writes_no_log(tmp_path, capsys, monkeypatch, corrupt, file, field):
    monkeypatch.setenv("COLUMNS", "1000")  # the CLI's console wraps at 80 columns: paths would break
    d = _copy_policy(tmp_path)
    corrupt(d)
    logs = tmp_path / "logs"
    assert _fly(d, logs) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("flowdrone: error: ") and "Traceback" not in captured.err
    assert str(d / file) in captured.err and field in captured.err
    assert captured.out == ""
    assert not logs.exists() or not any(logs.iterdir())


def test_fly_with_a_bad_sensor_model_exits_2_and_writes_no_log(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")
    d = _copy_sensor(tmp_path)
    _edit_json(d / CARD_FILE, lambda c: c["input_normalization"]["std"].__setitem__(3, 0.0))
    logs = tmp_path / "logs"
    rc = _fly(shipped_policy_dir("wind-aware"), logs, "--sensor-model", str(d))
    assert rc == 2
    err = capsys.readouterr().err
    assert str(d / CARD_FILE) in err and "input_normalization.std[3] = 0.0" in err
    assert not logs.exists() or not any(logs.iterdir())


# --- sensor-model cards ----------------------------------------------------------------------------
def _sensor_set(path: str, value: Any) -> Callable[[Card], None]:
    """Set a dotted path; a trailing ``[i]`` sets one element of a list."""

    def edit(card: Card) -> None:
        *parents, last = path.split(".")
        node = card
        for key in parents:
            node = node[key]
        if last.endswith("]"):
            key, index = last[:-1].split("[")
            node[key][int(index)] = value
        else:
            node[last] = value

    return edit


NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("edit", "field", "why"),
    [
        pytest.param(lambda c: [c], "JSON object", "got list", id="card-is-a-list"),
        pytest.param(_sensor_set("format_version", 3), "format_version 3", "not supported", id="format"),
        pytest.param(
            _del_key("output_normalization"), "'output_normalization.speed_mean_m_s'", "missing", id="missing"
        ),
        pytest.param(
            _sensor_set("input_normalization.stdev", [1.0] * 10),
            "input_normalization.stdev = [1.0",
            "unknown key",
            id="unknown-key",
        ),
        pytest.param(
            _sensor_set("architecture.angle_net.dropout", 0.1),
            "architecture.angle_net.dropout = 0.1",
            "unknown key",
            id="unknown-key-nested",
        ),
        pytest.param(
            _sensor_set("physical_params.king_c", [1.0] * 5),
            "physical_params.king_c",
            "unknown key",
            id="param-key",
        ),
        pytest.param(
            _sensor_set("architecture", [10, 64]), "architecture = [10, 64]", "JSON object", id="section"
        ),
        pytest.param(
            _sensor_set("input_normalization.std[3]", 0.0),
            "input_normalization.std[3] = 0.0",
            "> 0",
            id="std-zero",
        ),
        pytest.param(
            _sensor_set("input_normalization.std[3]", -0.2),
            "input_normalization.std[3] = -0.2",
            "> 0",
            id="std-neg",
        ),
        pytest.param(
            _sensor_set("input_normalization.std[3]", 1e-12),
            "input_normalization.std[3] = 1e-12",
            "1e-06",
            id="tiny",
        ),
        pytest.param(
            _sensor_set("input_normalization.std[0]", NAN), "input_normalization.std", "finite", id="std-nan"
        ),
        pytest.param(
            _sensor_set("input_normalization.mean[0]", INF),
            "input_normalization.mean",
            "finite",
            id="mean-inf",
        ),
        pytest.param(
            _sensor_set("input_normalization.mean[0]", True),
            "input_normalization.mean",
            "finite",
            id="mean-bool",
        ),
        pytest.param(
            _sensor_set("output_normalization.speed_std_m_s", 0.0),
            "output_normalization.speed_std_m_s = 0.0",
            "> 0",
            id="speed-std-zero",
        ),
        pytest.param(
            _sensor_set("output_normalization.speed_std_m_s", NAN),
            "output_normalization.speed_std_m_s = nan",
            "finite",
            id="speed-std-nan",
        ),
        pytest.param(
            _sensor_set("output_normalization.speed_mean_m_s", INF),
            "output_normalization.speed_mean_m_s = inf",
            "finite",
            id="speed-mean-inf",
        ),
        pytest.param(
            _sensor_set("training_input_range_v.min[2]", 2.5),
            "training_input_range_v.min[2] = 2.5",
            "exceeds max",
            id="range-swapped",
        ),
        pytest.param(
            lambda c: c["training_input_range_v"]["min"].__setitem__(
                1, c["training_input_range_v"]["max"][1]
            ),
            "training_input_range_v.min[1]",
            "equals it",
            id="range-empty",
        ),
        pytest.param(
            _sensor_set("training_input_range_v.max[4]", NAN),
            "training_input_range_v.max",
            "finite",
            id="range-nan",
        ),
        pytest.param(
            _sensor_set("training_input_range_v.margin_v[0]", -0.1),
            "training_input_range_v.margin_v[0] = -0.1",
            ">= 0",
            id="margin-negative",
        ),
        pytest.param(
            _sensor_set("training_speed_range_m_s.max", INF),
            "training_speed_range_m_s.max = inf",
            "finite",
            id="speed-range-inf",
        ),
        pytest.param(
            _sensor_set("physical_params.king_b[1]", NAN), "physical_params.king_b", "finite", id="params-nan"
        ),
        pytest.param(
            _sensor_set("physical_params.pitch_h[0]", INF),
            "physical_params.pitch_h",
            "finite",
            id="params-inf",
        ),
        pytest.param(
            _sensor_set("physical_params.king_n[2]", -0.4),
            "physical_params.king_n[2] = -0.4",
            "physical limits",
            id="params-unphysical",
        ),
        pytest.param(
            _sensor_set("physical_params.yaw_k", [0.3] * 4),
            "physical_params.yaw_k",
            "5 finite",
            id="params-len",
        ),
        pytest.param(
            _del_key("physical_params", "lee_factor"),
            "physical_params.lee_factor",
            "missing",
            id="param-gone",
        ),
    ],
)
def test_a_bad_sensor_card_is_refused_naming_the_field(tmp_path, edit, field, why):
    d = _copy_sensor(tmp_path)
    _edit_json(d / CARD_FILE, edit)
    msg = _sensor_error(d)
    assert str(d / CARD_FILE) in msg
    assert field in msg and why in msg, msg


def test_normalization_that_overflows_the_folded_weights_is_refused(tmp_path):
    d = _copy_sensor(tmp_path)
    _edit_json(d / CARD_FILE, _sensor_set("input_normalization.mean", [1e300] * 10))
    msg = _sensor_error(d)
    assert str(d) in msg and "input_normalization" in msg and "overflow float32" in msg


# --- sensor-model weights --------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("edit", "field", "why"),
    [
        pytest.param(_set("angle_w0", (2, 3), np.nan), "angle_w0[2, 3] = nan", "non-finite", id="nan"),
        pytest.param(_set("speed_b0", (7,), np.inf), "speed_b0[7] = inf", "non-finite", id="inf"),
        pytest.param(
            _put(angle_w1=np.full((64, 64), 1e39)),
            "angle_w1[0, 0] = 1e+39",
            "non-finite values (in float32)",
            id="overflows-float32",
        ),
        pytest.param(
            _put(speed_w0=np.zeros((10, 31), np.float32)),
            "'speed_w0' has shape (10, 31)",
            "expected",
            id="shape",
        ),
        pytest.param(
            _put(angle_b2=np.zeros((2, 1), np.float32)), "'angle_b2' has shape (2, 1)", "expected", id="ndim"
        ),
        pytest.param(_drop("angle_b1"), "missing array 'angle_b1'", "expected shape", id="missing"),
        pytest.param(
            _put(angle_w3=np.zeros((2, 2), np.float32)), "array 'angle_w3'", "unexpected", id="extra"
        ),
        pytest.param(
            _put(speed_w1=np.zeros((32, 1), np.complex64)),
            "'speed_w1' must be floating point",
            "complex",
            id="complex",
        ),
    ],
)
def test_bad_sensor_weights_are_refused_naming_the_array(tmp_path, edit, field, why):
    d = _copy_sensor(tmp_path)
    _edit_npz(d / MODEL_FILE, edit)
    msg = _sensor_error(d)
    assert str(d / MODEL_FILE) in msg
    assert field in msg and why in msg, msg


def test_a_bad_replay_file_is_refused_before_anything_is_written(tmp_path, capsys):
    from flowdrone_app.cli import main

    bad = tmp_path / "five_columns.daq.npy"
    np.save(bad, np.zeros((100, 5)))
    logs = tmp_path / "logs"
    rc = main(["fly", "--no-dashboard", "--log-dir", str(logs), "--daq", f"replay:{bad}"])
    err = capsys.readouterr().err
    assert rc == 2 and str(bad) in err.replace("\n", "") and "Traceback" not in err
    assert not logs.exists() or not list(logs.iterdir())


@pytest.mark.parametrize(
    ("spec", "why"),
    [
        ("bogus", "unknown DAQ 'bogus'"),
        ("udp:xx", "expected udp://HOST:PORT"),
        ("mcc118:abc", "must be an integer"),
        ("replay:", "needs a file"),
    ],
)
def test_a_bad_daq_spec_is_refused_before_anything_is_written(tmp_path, capsys, spec, why):
    from flowdrone_app.cli import main

    logs = tmp_path / "logs"
    assert main(["fly", "--no-dashboard", "--log-dir", str(logs), "--daq", spec]) == 2
    assert why in capsys.readouterr().err
    assert not logs.exists() or not list(logs.iterdir())
