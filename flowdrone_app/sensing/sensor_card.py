"""The sensor model's directory: the model card's schema, its checks, and reading and writing the files.

A model is a directory::

    model.npz   weights only, loaded with allow_pickle=False: angle_w0, angle_b0, angle_w1, angle_b1,
                angle_w2, angle_b2, speed_w0, speed_b0, speed_w1, speed_b1; each w of shape (in, out)
    card.json   the model card: format version, architecture, input normalization, the training input
                range, the training data (sha256, rows, source), the recipe, the test metrics of the
                network and of the physical inversion, and the fitted physical MastParams

Every problem raises :class:`SensorModelError` naming the file, the field or array, and the value. The
networks themselves are :class:`flowdrone_app.sensing.sensor_model.SensorModel`.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from flowdrone_app.config.loader import parse_json_text
from flowdrone_app.sensing.mast_model import N_ELEMENTS, MastParams
from flowdrone_app.sensing.physical import FIT_BOUNDS  # the fit's limits per constant

FORMAT_VERSION = 1
MAST_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(MastParams))
MODEL_FILE = "model.npz"
CARD_FILE = "card.json"
FEATURES = {"volts": N_ELEMENTS, "volts_and_squares": 2 * N_ELEMENTS}  # name -> number of input features
DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[2] / "policies" / "sensor" / "mast_unit1"

# Card fields every model must carry (dotted paths), with the JSON type each must have.
REQUIRED_CARD_FIELDS: dict[str, type | tuple[type, ...]] = {
    "format_version": int,
    "architecture.features": str,
    "architecture.angle_net.layers": list,
    "architecture.angle_net.activation": str,
    "architecture.speed_net.layers": list,
    "architecture.speed_net.activation": str,
    "input_normalization.mean": list,
    "input_normalization.std": list,
    "output_normalization.speed_mean_m_s": (int, float),
    "output_normalization.speed_std_m_s": (int, float),
    "training_input_range_v.min": list,
    "training_input_range_v.max": list,
    "training_input_range_v.margin_v": list,
    "training_speed_range_m_s.min": (int, float),
    "training_speed_range_m_s.max": (int, float),
    "training_speed_range_m_s.margin_m_s": (int, float),
    "training_data.sha256": str,
    "training_data.rows": int,
    "training_data.source": str,
    "physical_params": dict,
}


# The card's own sections (dotted paths) and the keys each may hold: anything else in them is refused
# (a misspelt key would otherwise be ignored). Other top-level keys are metadata: kind, created_utc,
# training_data's extras, training, test_metrics, notes.
CARD_SECTIONS: dict[str, frozenset[str]] = {
    "architecture": frozenset({"features", "angle_net", "speed_net", "angle_convention"}),
    "architecture.angle_net": frozenset({"layers", "activation", "output"}),
    "architecture.speed_net": frozenset({"layers", "activation", "output"}),
    "input_normalization": frozenset({"mean", "std"}),
    "output_normalization": frozenset({"speed_mean_m_s", "speed_std_m_s"}),
    "training_input_range_v": frozenset({"min", "max", "margin_v"}),
    "training_speed_range_m_s": frozenset({"min", "max", "margin_m_s"}),
    "physical_params": frozenset(MAST_PARAM_FIELDS),
}
NORM_STD_MIN = 1e-6  # smallest input scale accepted (the shipped model's smallest is about 0.17)


class SensorModelError(ValueError):
    """A model directory, file or card that cannot be used; the message names the file and the problem."""


def _field(card: Mapping[str, Any], dotted: str) -> Any:
    node: Any = card
    for key in dotted.split("."):
        if not isinstance(node, Mapping) or key not in node:
            raise KeyError(dotted)
        node = node[key]
    return node


def _show(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _vector(where: str, name: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise SensorModelError(f"{where}: {name} must be a list of {n} numbers, got {_show(value)}") from None
    if arr.shape != (n,) or not np.isfinite(arr).all() or any(isinstance(x, bool) for x in value):
        raise SensorModelError(f"{where}: {name} must be {n} finite numbers, got {_show(value)}")
    return arr


def _scalar(where: str, name: str, value: float) -> float:
    if not math.isfinite(value):
        raise SensorModelError(f"{where}: {name} = {value!r}: must be a finite number")
    return float(value)


def _first_bad(where: str, name: str, arr: np.ndarray, ok: np.ndarray, why: str) -> None:
    """SensorModelError naming the first element of ``arr`` where ``ok`` is False."""
    bad = np.flatnonzero(~ok)
    if bad.size:
        i = int(bad[0])
        raise SensorModelError(f"{where}: {name}[{i}] = {arr[i].item()!r}: {why}")


def check_card(card: Any, where: str) -> None:
    """Everything the networks read from ``card`` is there, of its type and usable; ``where`` names the
    file in the messages."""
    if not isinstance(card, Mapping):
        raise SensorModelError(f"{where}: the card must be a JSON object, got {type(card).__name__}")
    if "format_version" not in card:
        raise SensorModelError(f"{where}: missing field 'format_version' (expected {FORMAT_VERSION})")
    if card["format_version"] != FORMAT_VERSION:
        raise SensorModelError(
            f"{where}: format_version {card['format_version']!r} is not supported (expected {FORMAT_VERSION})"
        )
    _check_sections(card, where)
    for dotted, kind in REQUIRED_CARD_FIELDS.items():
        try:
            value = _field(card, dotted)
        except KeyError:
            raise SensorModelError(f"{where}: missing field {dotted!r}") from None
        if not isinstance(value, kind) or isinstance(value, bool):
            raise SensorModelError(f"{where}: field {dotted!r} has the wrong type: {_show(value)}")
    _check_architecture(card["architecture"], where)
    _check_vectors(card, where)
    _check_physical(card["physical_params"], where)


def _check_sections(card: Mapping[str, Any], where: str) -> None:
    """The card's own sections are JSON objects that hold only the keys this code knows."""
    for section, known in CARD_SECTIONS.items():
        try:
            node = _field(card, section)
        except KeyError:  # a missing section: the required fields say which
            continue
        if not isinstance(node, Mapping):
            raise SensorModelError(f"{where}: {section} = {_show(node)}: must be a JSON object")
        for key in node:
            if key not in known:
                raise SensorModelError(
                    f"{where}: {section}.{key} = {_show(node[key])}: unknown key "
                    f"(known: {', '.join(sorted(known))})"
                )


def _check_architecture(arch: Mapping[str, Any], where: str) -> None:
    if arch["features"] not in FEATURES:
        raise SensorModelError(
            f"{where}: architecture.features {arch['features']!r} is not one of {sorted(FEATURES)}"
        )
    n_in = FEATURES[arch["features"]]
    for net, n_layers, act, n_out in (("angle_net", 4, "relu", 2), ("speed_net", 3, "tanh", 1)):
        layers = arch[net]["layers"]
        ok = len(layers) == n_layers and all(
            isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in layers
        )
        if not ok or layers[0] != n_in or layers[-1] != n_out:
            raise SensorModelError(
                f"{where}: architecture.{net}.layers must be {n_layers} positive integers from {n_in} inputs "
                f"to {n_out} outputs, got {layers!r}"
            )
        if arch[net]["activation"] != act:
            raise SensorModelError(f"{where}: architecture.{net}.activation must be {act!r}")


def _check_vectors(card: Mapping[str, Any], where: str) -> None:
    n_in = FEATURES[card["architecture"]["features"]]
    _vector(where, "input_normalization.mean", card["input_normalization"]["mean"], n_in)
    std = _vector(where, "input_normalization.std", card["input_normalization"]["std"], n_in)
    _first_bad(
        where,
        "input_normalization.std",
        std,
        std >= NORM_STD_MIN,
        f"std must be > 0 (at least {NORM_STD_MIN}): the inputs are divided by it",
    )
    rng = card["training_input_range_v"]
    lo = _vector(where, "training_input_range_v.min", rng["min"], N_ELEMENTS)
    hi = _vector(where, "training_input_range_v.max", rng["max"], N_ELEMENTS)
    margin = _vector(where, "training_input_range_v.margin_v", rng["margin_v"], N_ELEMENTS)
    empty = np.flatnonzero(~(lo < hi))
    if empty.size:
        i = int(empty[0])
        raise SensorModelError(
            f"{where}: training_input_range_v.min[{i}] = {lo[i].item()!r}: min exceeds max or equals it "
            f"(training_input_range_v.max[{i}] = {hi[i].item()!r}): a channel's range must have a width"
        )
    _first_bad(where, "training_input_range_v.margin_v", margin, margin >= 0, "must be >= 0")
    srng = card["training_speed_range_m_s"]
    for key in ("min", "max", "margin_m_s"):
        _scalar(where, f"training_speed_range_m_s.{key}", srng[key])
    if not 0 <= srng["min"] <= srng["max"] or srng["margin_m_s"] < 0:
        raise SensorModelError(
            f"{where}: training_speed_range_m_s: need 0 <= min <= max and margin_m_s >= 0, got {srng}"
        )
    out = card["output_normalization"]
    _scalar(where, "output_normalization.speed_mean_m_s", out["speed_mean_m_s"])
    if not _scalar(where, "output_normalization.speed_std_m_s", out["speed_std_m_s"]) > 0:
        raise SensorModelError(
            f"{where}: output_normalization.speed_std_m_s = {out['speed_std_m_s']!r}: must be > 0 "
            "(the speed network's output is scaled by it)"
        )


def _check_physical(params: Mapping[str, Any], where: str) -> None:
    """``physical_params``: every MastParams field, 5 finite numbers each, the fitted ones within the
    limits the fit holds them to (``physical.fit_mast_params``)."""
    missing = [name for name in MAST_PARAM_FIELDS if name not in params]
    if missing:
        raise SensorModelError(
            f"{where}: physical_params.{missing[0]}: missing field (one number per element)"
        )
    for name in MAST_PARAM_FIELDS:
        value = _vector(where, f"physical_params.{name}", params[name], N_ELEMENTS)
        if name in FIT_BOUNDS:
            low, high = FIT_BOUNDS[name]
            _first_bad(
                where,
                f"physical_params.{name}",
                value,
                (value >= low) & (value <= high),
                f"outside the physical limits [{low}, {high}] the fit holds it within",
            )
    try:
        MastParams.from_dict(params)
    except (TypeError, ValueError) as exc:
        raise SensorModelError(f"{where}: physical_params: {exc}") from None


def weight_shapes(card: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """The arrays ``model.npz`` must hold for ``card``'s architecture, and their shapes."""
    shapes: dict[str, tuple[int, ...]] = {}
    for prefix, net in (("angle", "angle_net"), ("speed", "speed_net")):
        layers = card["architecture"][net]["layers"]
        for i, (n_in, n_out) in enumerate(itertools.pairwise(layers)):
            shapes[f"{prefix}_w{i}"] = (n_in, n_out)
            shapes[f"{prefix}_b{i}"] = (n_out,)
    return shapes


def check_weights(
    weights: Mapping[str, np.ndarray], shapes: Mapping[str, tuple[int, ...]], where: str
) -> dict[str, np.ndarray]:
    """The arrays of ``shapes`` as float32: each present, floating point, of its shape and finite (also
    once in float32); no other array."""
    for name in weights:
        if name not in shapes:
            raise SensorModelError(
                f"{where}: array {name!r}: unexpected; the card's architecture has {', '.join(shapes)}"
            )
    out: dict[str, np.ndarray] = {}
    for name, shape in shapes.items():
        if name not in weights:
            raise SensorModelError(f"{where}: missing array {name!r} (expected shape {shape})")
        arr = np.asarray(weights[name])
        if arr.dtype.kind != "f":
            raise SensorModelError(f"{where}: array {name!r} must be floating point, got {arr.dtype}")
        if arr.shape != shape:
            raise SensorModelError(f"{where}: array {name!r} has shape {arr.shape}, expected {shape}")
        with np.errstate(over="ignore"):
            f4 = arr.astype(np.float32)
        bad = ~np.isfinite(f4)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            at = "[" + ", ".join(map(str, idx)) + "]"
            raise SensorModelError(
                f"{where}: array {name!r} holds non-finite values (in float32): "
                f"{name}{at} = {arr[idx].item()!r}, {int(bad.sum())} of {arr.size} values"
            )
        out[name] = f4
    return out


class ModelFiles(NamedTuple):
    """A model directory as read: the weights, the card (checked) and the weights' file, for the
    messages of the weights' own checks (:func:`check_weights`, against the card)."""

    weights: dict[str, np.ndarray]
    card: dict[str, Any]
    weights_file: str


def read_model_dir(model_dir: str | Path) -> ModelFiles:
    """Read a model directory; the card is checked, any problem raises :class:`SensorModelError` naming
    the file."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        what = "not a directory" if model_dir.exists() else "no such directory"
        raise SensorModelError(f"{model_dir}: cannot load a sensor model: {what}")
    card_path, npz_path = model_dir / CARD_FILE, model_dir / MODEL_FILE
    for path in (card_path, npz_path):
        if not path.is_file():
            raise SensorModelError(
                f"{path}: missing: a sensor model directory holds {CARD_FILE} and {MODEL_FILE}"
            )
    try:
        text = card_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SensorModelError(f"{card_path}: not a valid JSON model card: {exc}") from None
    card = parse_json_text(text, str(card_path), SensorModelError, "a valid JSON model card")
    check_card(card, str(card_path))
    try:
        npz = np.load(npz_path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise SensorModelError(f"{npz_path}: not a readable npz archive of weights: {exc}") from None
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise SensorModelError(f"{npz_path}: not an npz archive (a single .npy array?)")
    try:
        weights = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise SensorModelError(f"{npz_path}: an array cannot be read: {exc}") from None
    finally:
        npz.close()
    return ModelFiles(weights, card, str(npz_path))


def write_model_dir(
    model_dir: str | Path, weights: Mapping[str, np.ndarray], card: Mapping[str, Any]
) -> Path:
    """Write ``model.npz`` and ``card.json`` into ``model_dir`` (created if needed)."""
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    with (model_dir / MODEL_FILE).open("wb") as f:
        np.savez(f, **weights)
    (model_dir / CARD_FILE).write_text(json.dumps(card, indent=2) + "\n", encoding="utf-8")
    return model_dir
