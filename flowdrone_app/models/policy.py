"""Residual policies on disk and in flight: weights only (``policy.npz``) plus a model card (``card.json``).

Inference is numpy (no torch on the flight path): observations are normalized with the training run's
statistics, pass an MLP, and give the raw action (4,) whose tanh the residual composition scales.

A policy directory::

    policy.npz  weights only, loaded with allow_pickle=False: w0, b0, w1, b1, ... (layer i's weights of
                shape (out, in) and bias (out,), numbered from 0 without gaps, the last with 4 outputs)
                and obs_mean, obs_std (layout.size,): the observation normalization
    card.json   the model card (:class:`PolicyCard`): format_version, the observation layout, the
                activation, the hidden sizes and the residual's scales; besides them, whatever training
                metadata the trainer wrote (controller, recipe, algorithm, seed, scenario, final_eval,
                evaluation, ...), kept as it is and not checked

Every file is checked before it can fly, in :meth:`ResidualPolicy.load` (``flowdrone fly`` loads the
policy before it creates the flight log) and in :meth:`ResidualPolicy.save` (a policy that load would
refuse is not written). A bad file raises :class:`PolicyError`, whose message names the file, the field,
the value and what is wrong with it (``<file>: <field> = <value>: <why>``): the card's own sections are
a pydantic schema with unknown keys forbidden; the observation layout must be the one this code builds,
field by field; the residual's scales are bounded by :class:`~flowdrone_app.core.residual.ResidualSpec`;
the arrays must be numeric, finite, chained in shape from ``layout.size`` inputs to 4 outputs and agree
with the card's ``hidden_sizes``; the observation scales must be finite and at least
:data:`OBS_STD_MIN`. A policy built in memory (tests, the trainer) is not checked until it is saved.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, Strict, StrictInt, StrictStr, ValidationError

from flowdrone_app.core.observation import LAYOUTS, ObservationLayout
from flowdrone_app.core.residual import ResidualSpec
from flowdrone_app.config.loader import parse_json_text

FORMAT_VERSION = 1
POLICIES_DIR = Path(__file__).resolve().parents[2] / "policies"
CARD_FILE = "card.json"
WEIGHTS_FILE = "policy.npz"
N_ACTIONS = 4  # 3 body-rate residuals and a thrust residual
OBS_STD_MIN = 1e-6  # smallest observation scale accepted (the shipped policies' smallest is about 0.026)
OBS_CLIP = 10.0  # normalized observations are clipped to +-OBS_CLIP before the network


class PolicyError(ValueError):
    """A policy file that cannot be used; the message names the file and the problem."""


_ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}


# --- the model card --------------------------------------------------------------------------------
_Number = Annotated[float, Strict()]  # a JSON number: int or float, not a bool or a string


class _Section(BaseModel):
    """A section of the card that is ours: every key known, none unknown."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class LayoutCard(_Section):
    """``layout``: the observation the policy was trained on (``ObservationLayout.as_dict``)."""

    name: StrictStr
    fields: list[tuple[StrictStr, StrictInt, _Number]]  # [field name, width, scale] each
    size: StrictInt | None = None


class ResidualCard(_Section):
    """``residual``: the scales of the policy's residual; :class:`ResidualSpec` bounds their values."""

    rate_scale_rad_s: _Number
    thrust_scale_n: _Number
    px4_rate_clip_rad_s: _Number


class PolicyCard(BaseModel):
    """``card.json``. The fields below are required and checked; any other top-level key is training
    metadata (see ``sim.training.run.train`` and the shipped cards), kept unchecked in ``model_extra``."""

    model_config = ConfigDict(extra="allow", frozen=True)

    format_version: Literal[1]
    layout: LayoutCard
    activation: Literal["tanh", "relu"]
    hidden_sizes: list[Annotated[StrictInt, Field(gt=0)]]
    residual: ResidualCard
    # the model prior the residual was trained over (core.wind_prior): "none", over PX4 alone
    prior: Literal["none", "wind-model-observer"] = "none"


_SECTIONS: dict[tuple[str, ...], type[BaseModel]] = {("layout",): LayoutCard, ("residual",): ResidualCard}
_JSON_TYPES = {
    list: "list",
    str: "string",
    int: "number",
    float: "number",
    bool: "boolean",
    type(None): "null",
}


def _show(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _dotted(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _card_errors(card_path: Path, exc: ValidationError) -> str:
    """One line per problem: ``<file>: <field> = <value>: <why>``."""
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        where = _dotted(loc)
        if err["type"] == "missing":
            lines.append(f"{card_path}: {where}: missing: the card must give it")
        elif err["type"] == "extra_forbidden":
            section = _SECTIONS.get(loc[:-1])
            known = f" (known: {', '.join(section.model_fields)})" if section is not None else ""
            lines.append(f"{card_path}: {where} = {_show(err['input'])}: unknown key{known}")
        else:
            why = err["msg"].replace("Input should be", "should be")
            lines.append(f"{card_path}: {where} = {_show(err['input'])}: {why}")
    return "\n".join(lines)


def read_card(card_path: Path) -> tuple[PolicyCard, dict[str, Any]]:
    """The card's schema and its raw JSON object, or :class:`PolicyError` saying what is wrong."""
    try:
        text = card_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PolicyError(f"{card_path}: not a JSON model card: {exc}") from None
    raw = parse_json_text(text, str(card_path), PolicyError, "a JSON model card")
    if not isinstance(raw, dict):
        raise PolicyError(
            f"{card_path}: the card is a JSON {_JSON_TYPES.get(type(raw), type(raw).__name__)} "
            f"({_show(raw, 40)}): it must be an object"
        )
    version = raw.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:  # checked first: another format, another card
        raise PolicyError(
            f"{card_path}: format_version = {_show(version)}: this code reads format {FORMAT_VERSION}"
        )
    try:
        card = PolicyCard.model_validate(raw)
    except ValidationError as exc:
        raise PolicyError(_card_errors(card_path, exc)) from None
    return card, raw


def _check_layout(card_path: Path, saved: LayoutCard, expect: str | None) -> ObservationLayout:
    name = saved.name
    if name not in LAYOUTS:
        raise PolicyError(
            f"{card_path}: layout.name = {name!r}: unknown observation layout (known: {', '.join(LAYOUTS)})"
        )
    if expect is not None and name != expect:
        raise PolicyError(
            f"{card_path}: layout.name = {name!r}: policy observes {name!r}, but this controller needs "
            f"{expect!r}"
        )
    current = LAYOUTS[name]
    if [list(f) for f in saved.fields] != [list(f) for f in current.fields]:
        raise PolicyError(
            f"{card_path}: layout.fields: layout {name!r} was saved as {[list(f) for f in saved.fields]} "
            f"but this code builds {[list(f) for f in current.fields]}: the policy was trained for another "
            "observation"
        )
    if saved.size is not None and saved.size != current.size:
        raise PolicyError(
            f"{card_path}: layout.size = {saved.size}: layout {name!r} has {current.size} inputs"
        )
    return current


def _check_residual(card_path: Path, residual: ResidualCard) -> ResidualSpec:
    try:
        return ResidualSpec(**residual.model_dump())
    except ValueError as exc:  # "residual.<key> = <value>: must be finite, in [lo, hi]"
        raise PolicyError(f"{card_path}: {exc}") from None


# --- the arrays --------------------------------------------------------------------------------------
_LAYER_ARRAY = re.compile(r"([wb])(0|[1-9][0-9]*)")
_NORM_ARRAYS = ("obs_mean", "obs_std")


def _read_arrays(npz_path: Path) -> dict[str, np.ndarray]:
    try:
        z = np.load(npz_path, allow_pickle=False)
    except Exception as exc:
        raise PolicyError(f"{npz_path}: not a weights file: {exc}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise PolicyError(f"{npz_path}: not a weights file: a single array, not an npz archive of arrays")
    arrays: dict[str, np.ndarray] = {}
    with z:
        for name in z.files:
            try:
                arrays[name] = z[name]
            except Exception as exc:  # object arrays (pickles) are refused by allow_pickle=False
                raise PolicyError(f"{npz_path}: array {name!r} cannot be read: {exc}") from None
    return arrays


def _as_float(npz_path: Path, name: str, arr: np.ndarray, ndim: int) -> np.ndarray:
    """A real-valued array of ``ndim`` dimensions as finite float64, or PolicyError."""
    if arr.dtype.kind not in "fiu":  # bool, complex, strings, bytes, structured, dates: not weights
        raise PolicyError(f"{npz_path}: {name}: dtype {arr.dtype}: must be real numbers (float or int)")
    if arr.ndim != ndim:
        raise PolicyError(f"{npz_path}: {name}: shape {arr.shape}: must be {ndim}-D")
    out = arr.astype(np.float64)
    bad = ~np.isfinite(out)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        at = "[" + ", ".join(map(str, idx)) + "]"
        raise PolicyError(
            f"{npz_path}: {name}{at} = {out[idx].item()!r}: must be finite "
            f"({int(bad.sum())} of {out.size} values are not)"
        )
    return out


def _layer_count(npz_path: Path, names: list[str]) -> int:
    """The number of layers, from w0.. and b0..: both numbered from 0 without gaps, nothing else."""
    index: dict[str, set[int]] = {"w": set(), "b": set()}
    for name in names:
        m = _LAYER_ARRAY.fullmatch(name)
        if m is None and name not in _NORM_ARRAYS:
            raise PolicyError(
                f"{npz_path}: array {name!r}: unexpected; a policy holds w0, b0, w1, b1, ... "
                "and obs_mean, obs_std"
            )
        if m is not None:
            index[m.group(1)].add(int(m.group(2)))
    for norm in _NORM_ARRAYS:
        if norm not in names:
            raise PolicyError(f"{npz_path}: {norm}: missing array (the observation normalization)")
    n = max(index["w"] | index["b"], default=-1) + 1
    if n == 0:
        raise PolicyError(f"{npz_path}: w0, b0: missing: the file holds no layers")
    for i in range(n):
        for kind in "wb":
            if i not in index[kind]:
                raise PolicyError(
                    f"{npz_path}: {kind}{i}: missing array: layers are numbered from 0 without gaps, and "
                    f"this file has layers up to {n - 1}"
                )
    return n


def _check_arrays(
    npz_path: Path, arrays: Mapping[str, np.ndarray], layout: ObservationLayout, activation: str
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """The layers (w (out, in), b (out,)) and the normalization (mean, std), float64, checked."""
    n = _layer_count(npz_path, list(arrays))
    weights = []
    n_in = layout.size
    for i in range(n):
        w = _as_float(npz_path, f"w{i}", arrays[f"w{i}"], 2)
        b = _as_float(npz_path, f"b{i}", arrays[f"b{i}"], 1)
        if w.shape[1] != n_in:
            fed = (
                f"layout {layout.name!r} gives {n_in} inputs" if i == 0 else f"w{i - 1} gives {n_in} outputs"
            )
            raise PolicyError(f"{npz_path}: w{i}: shape {w.shape} (out, in): {fed}, so in must be {n_in}")
        if b.shape != (w.shape[0],):
            raise PolicyError(f"{npz_path}: b{i}: shape {b.shape}: w{i} has {w.shape[0]} outputs")
        weights.append((w, b))
        n_in = w.shape[0]
    if n_in != N_ACTIONS:
        raise PolicyError(
            f"{npz_path}: w{n - 1}: shape {weights[-1][0].shape} (out, in): the last layer must give "
            f"{N_ACTIONS} outputs (the raw action)"
        )
    mean = _as_float(npz_path, "obs_mean", arrays["obs_mean"], 1)
    std = _as_float(npz_path, "obs_std", arrays["obs_std"], 1)
    for name, arr in (("obs_mean", mean), ("obs_std", std)):
        if arr.shape != (layout.size,):
            raise PolicyError(
                f"{npz_path}: {name}: shape {arr.shape}: layout {layout.name!r} has {layout.size} inputs"
            )
    small = np.flatnonzero(~(std >= OBS_STD_MIN))
    if small.size:
        i = int(small[0])
        raise PolicyError(
            f"{npz_path}: obs_std[{i}] = {std[i].item()!r}: must be >= {OBS_STD_MIN} (the observation is "
            "divided by it: a zero, negative or tiny scale breaks the normalization)"
        )
    _check_output_bound(npz_path, weights, activation)
    return weights, mean, std


def _check_output_bound(
    npz_path: Path, weights: list[tuple[np.ndarray, np.ndarray]], activation: str
) -> None:
    """Finite weights can still overflow: bound every layer's output over the whole clipped input box
    (|x| <= OBS_CLIP) and refuse a network whose bound is not finite."""
    bound = np.full(weights[0][0].shape[1], OBS_CLIP)
    with np.errstate(over="ignore", invalid="ignore"):
        for i, (w, b) in enumerate(weights):
            bound = np.abs(w) @ bound + np.abs(b)
            if not np.isfinite(bound).all():
                raise PolicyError(
                    f"{npz_path}: w{i}, b{i}: so large that the layer's output can overflow float64 for "
                    "observations within the normalization's clip: not a usable policy"
                )
            if activation == "tanh" and i < len(weights) - 1:
                bound = np.minimum(bound, 1.0)


# --- the policy ------------------------------------------------------------------------------------
@dataclass
class ResidualPolicy:
    layout: ObservationLayout
    weights: list[tuple[np.ndarray, np.ndarray]]
    activation: str
    obs_mean: np.ndarray
    obs_std: np.ndarray
    residual: ResidualSpec = field(default_factory=ResidualSpec)
    card: dict[str, Any] = field(default_factory=dict)
    prior: str = "none"  # what the residual was trained over: "none" (PX4 alone) or core.wind_prior's

    def __post_init__(self) -> None:
        self._act = _ACTIVATIONS[self.activation]
        self._wt = [(np.ascontiguousarray(w.T), b) for w, b in self.weights]  # (in, out) for x @ W
        self._inv_std = 1.0 / self.obs_std

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic raw action (..., 4) for observations (..., layout.size)."""
        x = (np.asarray(obs, dtype=np.float64) - self.obs_mean) * self._inv_std
        x = np.clip(x, -OBS_CLIP, OBS_CLIP)
        for i, (w, b) in enumerate(self._wt):
            x = x @ w + b
            if i < len(self._wt) - 1:
                x = self._act(x)
        return x

    # --- files ---------------------------------------------------------------------------------
    def save(self, out_dir: Path, card: dict[str, Any] | None = None) -> None:
        """Write ``policy.npz`` and ``card.json``; a policy that :meth:`load` would refuse (non-finite
        weights, shapes that do not chain, bad scales) raises :class:`PolicyError` and writes nothing."""
        out_dir = Path(out_dir)
        arrays = {"obs_mean": self.obs_mean, "obs_std": self.obs_std}
        for i, (w, b) in enumerate(self.weights):
            arrays[f"w{i}"] = w
            arrays[f"b{i}"] = b
        checked = {k: np.asarray(v) for k, v in arrays.items()}
        _check_arrays(out_dir / WEIGHTS_FILE, checked, self.layout, self.activation)
        full = {
            **(card or self.card),
            "format_version": FORMAT_VERSION,
            "layout": self.layout.as_dict(),
            "activation": self.activation,
            "hidden_sizes": [w.shape[0] for w, _ in self.weights[:-1]],
            "residual": self.residual.as_dict(),
            "prior": self.prior,
        }
        out_dir.mkdir(parents=True, exist_ok=True)
        np.savez(out_dir / WEIGHTS_FILE, **arrays)
        (out_dir / CARD_FILE).write_text(json.dumps(full, indent=2) + "\n", encoding="utf-8")
        self.card = full

    @classmethod
    def load(cls, policy_dir: Path, expect_layout: str | None = None) -> ResidualPolicy:
        """Load and check a policy directory (see the module docstring); ``expect_layout``: the
        observation layout the controller builds, refused if the card's is another."""
        policy_dir = Path(policy_dir)
        card_path, npz_path = policy_dir / CARD_FILE, policy_dir / WEIGHTS_FILE
        for p in (card_path, npz_path):
            if not p.is_file():
                raise PolicyError(f"{p} does not exist: a policy directory holds policy.npz and card.json")
        card, raw = read_card(card_path)
        layout = _check_layout(card_path, card.layout, expect_layout)
        spec = _check_residual(card_path, card.residual)
        weights, mean, std = _check_arrays(npz_path, _read_arrays(npz_path), layout, card.activation)
        hidden = [w.shape[0] for w, _ in weights[:-1]]
        if hidden != card.hidden_sizes:
            raise PolicyError(
                f"{card_path}: hidden_sizes = {card.hidden_sizes}: the layers in {npz_path.name} have "
                f"hidden sizes {hidden}"
            )
        return cls(layout, weights, card.activation, mean, std, spec, raw, card.prior)


def shipped_policy_dir(controller: str) -> Path:
    return POLICIES_DIR / controller
