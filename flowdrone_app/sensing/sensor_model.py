"""The MAST's neural sensor model (paper Sec. III-C): five voltages -> wind speed and direction.

Two networks, as in the paper: the angle network is fully connected with two hidden ReLU layers and
predicts (cos, sin) of the flow angle, whose ``atan2`` wraps correctly across 0/360 deg; the speed
network has one hidden Tanh layer. Both take the same input features (the five voltages, and their
squares with ``features = "volts_and_squares"``: King's law is linear in E^2), normalized with the
training data's mean and standard deviation. Trained by :mod:`flowdrone_app.sensing.training` (torch);
inference here is plain numpy, with the normalization folded into the first layer, so the flight code
never imports torch; the control loop's per-tick path (:meth:`SensorModel.world_block_stats`) also runs
in C where the install built ``_mast_net.c``, numpy being its reference.

A model is a directory::

    model.npz   weights only, loaded with allow_pickle=False: angle_w0, angle_b0, angle_w1, angle_b1,
                angle_w2, angle_b2, speed_w0, speed_b0, speed_w1, speed_b1; each w of shape (in, out)
    card.json   the model card: format version, architecture, input normalization, the training input
                range, the training data (sha256, rows, source), the recipe, the test metrics of the
                network and of the physical inversion, and the fitted physical MastParams

Angles follow ``mast_model``: the flow moves TOWARD ``angle_rad`` in the MAST frame (= body FLU), from
+x, counter-clockwise, in [0, 2 pi).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from flowdrone_app.sensing.calibration import CalibrationData
from flowdrone_app.sensing.mast_model import N_ELEMENTS, MastParams, angle_error_deg
from flowdrone_app.sensing.physical import FIT_BOUNDS  # the fit's limits per constant
from flowdrone_app.sensing.physical import PhysicalInversion

try:  # the optional C accelerator of world_block_stats (setup.py builds it where a compiler exists)
    from flowdrone_app.sensing import _mast_net
except ImportError:  # pragma: no cover - depends on the build
    _mast_net = None

FORMAT_VERSION = 1
MAST_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(MastParams))
EXCESS_SCALE = 1e6  # see SensorModel._prepare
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

_max = np.maximum.reduce  # the ufunc's own reduction: no Python wrapper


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


def _check_card(card: Any, where: str) -> None:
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


def _check_weights(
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


class SensorModel:
    """The two networks and their card. ``predict`` is pure but reuses scratch buffers: one per thread."""

    def __init__(
        self,
        weights: Mapping[str, np.ndarray],
        card: Mapping[str, Any],
        where: str = "SensorModel",
        *,
        kernel: bool = True,
    ) -> None:
        """``kernel=False``: :meth:`world_block_stats` runs numpy even where the C kernel is built."""
        _check_card(card, where)
        self.card: dict[str, Any] = json.loads(json.dumps(card))  # a plain, private copy
        self.weights = _check_weights(weights, weight_shapes(self.card), where)
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused just below
            self._prepare()
        for name in ("_w0", "_w1", "_w2", "_w2_air"):  # float32 products of the weights and the card
            if not np.isfinite(getattr(self, name)).all():
                raise SensorModelError(
                    f"{where}: the weights folded with the card's normalization overflow float32 "
                    "(weights or input_normalization / output_normalization values far too large)"
                )
        self._attach_kernel(kernel)

    def _attach_kernel(self, kernel: bool) -> None:
        """The C kernel's copy of the folded layers (None: numpy runs)."""
        self._net = None
        if kernel and _mast_net is not None:
            self._net = _mast_net.prepare(self._w0, self._w1, self._w2_air, self._rows[0], self._squares)

    def __getstate__(self) -> dict[str, Any]:  # the kernel's network is a C object: rebuilt on load
        state = self.__dict__.copy()
        state["_net"] = self._net is not None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        kernel = state.pop("_net")
        self.__dict__.update(state)
        self._attach_kernel(kernel)

    # -- inference -------------------------------------------------------------------------------
    def _prepare(self) -> None:
        """Precompute the inference weights (float32, the precision the networks were trained in).

        Activations are laid out one column per sample, so each layer is one product ``W @ h`` with
        transposed weights whose blocks of rows are contiguous. The input and output normalization and
        the biases are folded into the weights: the input carries a row of ones, and the hidden layers a
        unit (weights 0, bias 1: ReLU keeps it at 1) that carries the next layer's biases.

        * layer 0, one product for both networks, rows [angle hidden 1 | unit | range | speed hidden];
          the range rows are ``u_i - 1`` and ``-u_i - 1`` with ``u_i = (v_i - centre_i) / half_width_i``
          of channel i's training range, so that after the ReLU their sum, the "excess", is 0 exactly
          when every channel is in range, > 0 when one is out, NaN when one is NaN;
        * layer 1, rows [angle hidden 2 | unit | excess * 1e6], written above the speed network's tanh
          outputs;
        * output, one product: (-cos, -sin, speed, speed - mid, excess * 1e6), mid the middle of the
          training speed range; ``atan2 + pi`` lies in [0, 2 pi), and a row is in range when
          ``|speed - mid| + excess * 1e6 <= half`` (half the speed range with its margin): every
          channel within its training range (to about 1e-6 of the range) and the speed within its own.
        """
        c, w = self.card, self.weights
        f8, f4 = np.float64, np.float32
        mean = np.asarray(c["input_normalization"]["mean"], f8)
        std = np.asarray(c["input_normalization"]["std"], f8)
        n_feat = len(mean)
        n_a1, n_a2 = w["angle_w1"].shape
        n_s = w["speed_w0"].shape[1]
        n_r = 2 * N_ELEMENTS

        def first(prefix: str) -> np.ndarray:  # (hidden, n_feat + 1): normalization folded, bias last
            w0 = w[f"{prefix}_w0"].astype(f8) / std[:, None]
            b0 = w[f"{prefix}_b0"].astype(f8) - mean @ w0
            return np.concatenate([w0.T, b0[:, None]], axis=1)

        rng = c["training_input_range_v"]
        margin = np.asarray(rng["margin_v"], f8)
        self._lo = np.asarray(rng["min"], f8) - margin
        self._hi = np.asarray(rng["max"], f8) + margin
        half = np.maximum(0.5 * (self._hi - self._lo), 1e-9)
        u_rows = np.zeros((N_ELEMENTS, n_feat + 1))
        u_rows[np.arange(N_ELEMENTS), np.arange(N_ELEMENTS)] = 1.0 / half
        u_rows[:, -1] = -0.5 * (self._hi + self._lo) / half
        unit0 = np.zeros((1, n_feat + 1))
        unit0[0, -1] = 1.0
        w0 = np.concatenate([first("angle"), unit0, u_rows - unit0, -u_rows - unit0, first("speed")], axis=0)

        a = n_a1 + 1 + n_r  # rows of layer 0 that go through the ReLU
        w1 = np.zeros((n_a2 + 2, a))
        w1[:n_a2, :n_a1] = w["angle_w1"].T
        w1[:n_a2, n_a1] = w["angle_b1"]
        w1[n_a2, n_a1] = 1.0  # unit
        w1[n_a2 + 1, n_a1 + 1 :] = EXCESS_SCALE  # excess

        out = c["output_normalization"]
        s_mean, s_std = float(out["speed_mean_m_s"]), float(out["speed_std_m_s"])
        b = n_a2 + 2
        srng = c["training_speed_range_m_s"]
        self._speed_lo = float(srng["min"]) - float(srng["margin_m_s"])
        self._speed_hi = float(srng["max"]) + float(srng["margin_m_s"])
        w2 = np.zeros((5, b + n_s))
        w2[:2, :n_a2] = -w["angle_w2"].T
        w2[:2, n_a2] = -w["angle_b2"]
        w2[2, n_a2] = float(w["speed_b1"][0]) * s_std + s_mean
        w2[2, b:] = w["speed_w1"][:, 0].astype(f8) * s_std
        w2[3] = w2[2]
        w2[3, n_a2] -= 0.5 * (self._speed_lo + self._speed_hi)
        w2[4, n_a2 + 1] = 1.0

        self._w0 = np.ascontiguousarray(w0, f4)
        self._w1 = np.ascontiguousarray(w1, f4)
        self._w2 = np.ascontiguousarray(w2, f4)
        # predict_air_xy's output rows: cos, sin (as they are; predict takes -cos, -sin for atan2),
        # speed, then speed - high + excess and low - speed + excess: a row is in range exactly when
        # both are <= 0, so one reduction over the block decides the common case
        w2_air = np.zeros_like(w2)
        w2_air[:3] = w2[:3]
        w2_air[:2] *= -1.0
        w2_air[3] = w2[2]
        w2_air[3, n_a2] -= self._speed_hi
        w2_air[4] = -w2[2]
        w2_air[4, n_a2] += self._speed_lo
        w2_air[3:, n_a2 + 1] += 1.0
        self._w2_air = np.ascontiguousarray(w2_air, f4)
        self._rows = (a, b)  # the ReLU blocks of layer 0 and of layer 1
        self._squares = c["architecture"]["features"] == "volts_and_squares"
        self._pi = np.float64(math.pi)
        self._scratch: dict[int, tuple[np.ndarray, ...]] = {}

    def _buffers(self, n: int) -> tuple[np.ndarray, ...]:
        buf = self._scratch.get(n)
        if buf is None:
            if len(self._scratch) >= 8:
                self._scratch.clear()
            f4 = np.float32
            a, b = self._rows
            x = np.ones((self._w0.shape[1], n), f4)  # features, then the row of ones
            h0 = np.empty((self._w0.shape[0], n), f4)
            z = np.empty((self._w2.shape[1], n), f4)  # [angle hidden 2 | unit | excess | tanh(speed hidden)]
            out = np.empty((5, n), f4)
            buf = (
                x,
                x[:N_ELEMENTS],
                x[N_ELEMENTS : 2 * N_ELEMENTS],
                h0,
                h0[:a],
                h0[a:],
                np.zeros((a, n), f4),
                z,
                z[:b],
                z[b:],
                np.zeros((b, n), f4),
                out,
                out[0],
                out[1],
                out[2],
                out[3],
                out[4],
                np.full(n, 0.5 * (self._speed_hi - self._speed_lo), f4),
            )
            self._scratch[n] = buf
        return buf

    def predict(self, volts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Speed (n,) m/s, angle (n,) rad in [0, 2 pi) and in_range (n,) bool from volts (n, 5), float64.

        ``in_range`` is False where a voltage is not finite, lies outside its channel's training range
        (min/max with the card's margin), or the predicted speed lies outside the training speed range
        (with its margin; the speed network saturates beyond it): the network is not to be trusted
        there (fall back to the physical inversion). Such rows still get a (possibly NaN) prediction,
        never an exception.
        The networks run in float32 (as trained); the outputs are new float64 arrays.
        """
        v = np.asarray(volts, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != N_ELEMENTS:
            raise ValueError(f"SensorModel.predict: volts must have shape (n, {N_ELEMENTS}), got {v.shape}")
        with np.errstate(invalid="ignore", over="ignore"):
            buf = self._forward(v, self._w2)
            _, mcos, msin, spd, dspd, excess, half = buf
            angle = np.add(np.arctan2(msin, mcos), self._pi, dtype=np.float64)
            speed = spd.astype(np.float64)
            np.abs(dspd, out=dspd)
            np.add(dspd, excess, out=dspd)
            in_range = np.less_equal(dspd, half)  # excess: 0 in range, > 0 out, NaN for NaN inputs
        return speed, angle, in_range

    def _forward(self, volts: np.ndarray, w2: np.ndarray) -> tuple[np.ndarray, ...]:
        """Both networks on volts (n, 5) into the scratch buffers, with the output layer ``w2``
        (:meth:`predict`'s or :meth:`predict_air_xy`'s rows); the output and its row views."""
        x, xv, xsq, h0, h0r, h0s, zeros0, z, zr, zs, zeros1, out, r0, r1, r2, r3, r4, half = self._buffers(
            len(volts)
        )
        xv[...] = volts.T
        if self._squares:
            np.multiply(xv, xv, out=xsq)
        np.matmul(self._w0, x, out=h0)
        np.maximum(h0r, zeros0, out=h0r)
        np.matmul(self._w1, h0r, out=zr)
        np.maximum(zr, zeros1, out=zr)
        np.tanh(h0s, out=zs)
        np.matmul(w2, z, out=out)
        return out, r0, r1, r2, r3, r4, half

    def predict_air_xy(
        self, volts: np.ndarray, out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The control loop's form of :meth:`predict`, for finite volts (n, 5) (the estimator checks):
        the air velocity in the MAST frame, ``speed * (cos, sin)(angle)``, written into rows 0 and 1 of
        ``out`` (float, (>= 2, n); a new (2, n) float32 array when None) and returned, with
        ``in_range``: None when every row is in range (the common case, decided with one reduction),
        else the (n,) mask of :meth:`predict`. The angle network's (cos, sin) outputs are used
        directly, without the atan2 / cos / sin round trip; the result equals :meth:`predict`'s to
        float32 precision. Twelve numpy calls: it runs at 1 kHz worth of samples every 40 Hz tick.
        """
        res, cos, sin, spd, _, _, _ = self._forward(volts, self._w2_air)
        scale = np.hypot(cos, sin)
        np.divide(spd, scale, out=scale)  # a (0, 0) direction gives inf: the estimator rejects it
        air = np.multiply(res[:2], scale, out=None if out is None else out[:2])
        bounds = res[3:]
        if _max(bounds, axis=None) <= 0.0:  # NaN (bad volts) fails this too
            return (air if out is None else out), None
        return (air if out is None else out), _max(bounds, axis=0) <= 0.0

    @property
    def kernel(self) -> str:
        """Which implementation :meth:`world_block_stats` runs: "numpy", or the compiled accelerator and
        its instruction set: "c-avx2", "c-sse2", "c-neon" (:mod:`flowdrone_app.sensing._mast_net`)."""
        return "numpy" if self._net is None else _mast_net.isa(self._net)

    def world_block_stats(
        self,
        volts: np.ndarray,
        affine: tuple[float, float, float, float, float, float],
        window: int,
    ) -> tuple[int, float, float, float, float, float] | None:
        """The control loop's whole per-tick use of the networks, in one call.

        The air velocity of each sample (:meth:`predict_air_xy`), mapped by ``affine`` =
        ``(r00, r01, c0, r10, r11, c1)``: ``(x, y) -> (r00 x + r01 y + c0, r10 x + r11 y + c1)`` (the
        estimator's MAST -> world map), summarized over the newest ``window`` samples of the block as
        ``(samples, max horizontal speed, sum x, sum y, newest x, newest y)``: what the rolling
        maximum keeps per block. None when any sample of ``volts`` (n, 5), float64, is not finite,
        lies outside the network's range or gives a non-finite air velocity: the caller then takes
        the full path (reasons, physical inversion). Runs the compiled kernel where it is built
        (:attr:`kernel`; about 5x faster), else numpy; the two agree to float32
        precision.
        """
        if self._net is not None:
            try:
                return _mast_net.block_stats(self._net, volts, *affine, window)
            except ValueError:  # not float64 (n, 5): numpy converts, or says what is wrong
                pass
        n = len(volts)
        if n == 0 or not np.isfinite(volts).all():
            return None
        with np.errstate(divide="ignore", invalid="ignore"):  # a (0, 0) direction: None below
            air, ok = self.predict_air_xy(volts)
        if ok is not None:
            return None
        if not np.isfinite(air).all():
            return None
        r00, r01, c0, r10, r11, c1 = affine
        first = max(0, n - window)
        ax, ay = air[0, first:].astype(np.float64), air[1, first:].astype(np.float64)
        wx, wy = (r00 * ax + r01 * ay + c0).tolist(), (r10 * ax + r11 * ay + c1).tolist()
        return n - first, max(map(math.hypot, wx, wy)), math.fsum(wx), math.fsum(wy), wx[-1], wy[-1]

    # -- card views --------------------------------------------------------------------------------
    @property
    def physical_params(self) -> MastParams:
        """The physical model fitted to the same training data (for the physical-inversion fallback)."""
        return MastParams.from_dict(self.card["physical_params"])

    @property
    def input_range_v(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-channel (low, high) voltages outside which ``in_range`` is False (margin included)."""
        return self._lo.copy(), self._hi.copy()

    @property
    def speed_range_m_s(self) -> tuple[float, float]:
        """(low, high) predicted speeds outside which ``in_range`` is False (margin included)."""
        return self._speed_lo, self._speed_hi

    # -- files -------------------------------------------------------------------------------------
    def save(self, model_dir: str | Path) -> Path:
        """Write ``model.npz`` and ``card.json`` into ``model_dir`` (created if needed)."""
        model_dir = Path(model_dir)
        model_dir.mkdir(parents=True, exist_ok=True)
        with (model_dir / MODEL_FILE).open("wb") as f:
            np.savez(f, **self.weights)
        (model_dir / CARD_FILE).write_text(json.dumps(self.card, indent=2) + "\n", encoding="utf-8")
        return model_dir

    @classmethod
    def load(cls, model_dir: str | Path = DEFAULT_MODEL_DIR, *, kernel: bool = True) -> SensorModel:
        """Load a model directory; any problem raises :class:`SensorModelError` naming the file.
        ``kernel``: as in the constructor."""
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
            card = json.loads(card_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SensorModelError(f"{card_path}: not a valid JSON model card: {exc}") from None
        _check_card(card, str(card_path))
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
        return cls(weights, card, where=str(npz_path), kernel=kernel)


METRIC_KEYS = ("angle_mean_deg", "angle_p95_deg", "speed_mean_m_s", "speed_p95_m_s")


STILL_AIR_M_S = 0.05  # below this true speed the flow has no direction to find: no angle error counted


def accuracy_metrics(
    speed_m_s: np.ndarray, angle_rad: np.ndarray, true_speed_m_s: np.ndarray, true_angle_rad: np.ndarray
) -> dict[str, float]:
    """Mean and 95th-percentile absolute errors: angle in deg (wrapped across 0/360), speed in m/s.

    The angle errors leave out still air (true speed below :data:`STILL_AIR_M_S`: a tunnel sweep's
    fans-off rows), where the flow has no direction; NaN when every row is still air. The speed errors
    count every row."""
    true_speed = np.asarray(true_speed_m_s)
    moving = true_speed >= STILL_AIR_M_S
    ang = angle_error_deg(np.asarray(angle_rad)[moving], np.asarray(true_angle_rad)[moving])
    spd = np.abs(np.asarray(speed_m_s) - true_speed)
    return {
        "angle_mean_deg": float(np.mean(ang)) if len(ang) else math.nan,
        "angle_p95_deg": float(np.percentile(ang, 95)) if len(ang) else math.nan,
        "speed_mean_m_s": float(np.mean(spd)),
        "speed_p95_m_s": float(np.percentile(spd, 95)),
    }


def evaluate(model: SensorModel, data: CalibrationData, physical: MastParams | None = None) -> dict[str, Any]:
    """The network's and the physical inversion's errors on ``data``, and their ratio (network/physical).

    ``physical`` defaults to the parameters in the model's card. Every row counts, in range or not;
    still-air rows count for the speed errors only (``still_air_rows`` says how many there were).
    """
    speed, angle, in_range = model.predict(data.volts)
    p_speed, p_angle, _ = PhysicalInversion(physical or model.physical_params).predict(data.volts)
    net = accuracy_metrics(speed, angle, data.speed_m_s, data.angle_rad)
    phys = accuracy_metrics(p_speed, p_angle, data.speed_m_s, data.angle_rad)
    return {
        "n_samples": len(data),
        "still_air_rows": int(np.sum(np.asarray(data.speed_m_s) < STILL_AIR_M_S)),
        "in_range_fraction": float(np.mean(in_range)),
        "network": net,
        "physical": phys,
        "ratio": {k: net[k] / phys[k] if phys[k] > 0 else None for k in METRIC_KEYS},
        "source": data.source,
    }
