"""Residual policies on disk and in flight: weights only (``policy.npz``) plus a model card (``card.json``).

Inference is numpy (no torch on the flight path): observations are normalized with the training run's
statistics, pass an MLP, and give the raw action (4,) whose tanh the residual composition scales.
Loading checks that the card's observation layout is the one this code builds, field by field, and
refuses a policy that does not match with a message that says what differs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flowdrone_app.core.observation import LAYOUTS, ObservationLayout
from flowdrone_app.core.residual import ResidualSpec

FORMAT_VERSION = 1
POLICIES_DIR = Path(__file__).resolve().parents[2] / "policies"


class PolicyError(ValueError):
    """A policy file that cannot be used; the message names the file and the problem."""


_ACTIVATIONS = {"tanh": np.tanh, "relu": lambda x: np.maximum(x, 0.0)}


@dataclass
class ResidualPolicy:
    layout: ObservationLayout
    weights: list[tuple[np.ndarray, np.ndarray]]
    activation: str
    obs_mean: np.ndarray
    obs_std: np.ndarray
    residual: ResidualSpec = field(default_factory=ResidualSpec)
    card: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._act = _ACTIVATIONS[self.activation]
        self._wt = [(np.ascontiguousarray(w.T), b) for w, b in self.weights]  # (in, out) for x @ W
        self._inv_std = 1.0 / self.obs_std

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic raw action (..., 4) for observations (..., layout.size)."""
        x = (np.asarray(obs, dtype=np.float64) - self.obs_mean) * self._inv_std
        x = np.clip(x, -10.0, 10.0)
        for i, (w, b) in enumerate(self._wt):
            x = x @ w + b
            if i < len(self._wt) - 1:
                x = self._act(x)
        return x

    # --- files ---------------------------------------------------------------------------------
    def save(self, out_dir: Path, card: dict[str, Any] | None = None) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        arrays = {"obs_mean": self.obs_mean, "obs_std": self.obs_std}
        for i, (w, b) in enumerate(self.weights):
            arrays[f"w{i}"] = w
            arrays[f"b{i}"] = b
        np.savez(out_dir / "policy.npz", **arrays)
        full = {
            **(card or self.card),
            "format_version": FORMAT_VERSION,
            "layout": self.layout.as_dict(),
            "activation": self.activation,
            "hidden_sizes": [w.shape[0] for w, _ in self.weights[:-1]],
            "residual": self.residual.as_dict(),
        }
        (out_dir / "card.json").write_text(json.dumps(full, indent=2) + "\n", encoding="utf-8")
        self.card = full

    @classmethod
    def load(cls, policy_dir: Path, expect_layout: str | None = None) -> ResidualPolicy:
        policy_dir = Path(policy_dir)
        card_path, npz_path = policy_dir / "card.json", policy_dir / "policy.npz"
        for p in (card_path, npz_path):
            if not p.is_file():
                raise PolicyError(f"{p} does not exist: a policy directory holds policy.npz and card.json")
        try:
            card = json.loads(card_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise PolicyError(f"{card_path}: not a JSON model card: {exc}") from None
        if card.get("format_version") != FORMAT_VERSION:
            raise PolicyError(
                f"{card_path}: format_version {card.get('format_version')!r}, expected {FORMAT_VERSION}"
            )
        layout = _check_layout(card_path, card.get("layout"), expect_layout)
        try:
            with np.load(npz_path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as exc:
            raise PolicyError(f"{npz_path}: not a weights file: {exc}") from None
        n_layers = len([k for k in arrays if k.startswith("w")])
        try:
            weights = [
                (arrays[f"w{i}"].astype(float), arrays[f"b{i}"].astype(float)) for i in range(n_layers)
            ]
            mean, std = arrays["obs_mean"].astype(float), arrays["obs_std"].astype(float)
        except KeyError as exc:
            raise PolicyError(f"{npz_path}: missing array {exc}") from None
        if not weights or weights[0][0].shape[1] != layout.size or weights[-1][0].shape[0] != 4:
            raise PolicyError(
                f"{npz_path}: network shape does not fit layout {layout.name!r} "
                f"({layout.size} inputs, 4 outputs)"
            )
        if mean.shape != (layout.size,) or std.shape != (layout.size,) or (std <= 0).any():
            raise PolicyError(f"{npz_path}: observation normalization does not fit the layout")
        activation = card.get("activation", "tanh")
        if activation not in _ACTIVATIONS:
            raise PolicyError(f"{card_path}: unknown activation {activation!r}")
        spec = ResidualSpec(**card.get("residual", {}))
        return cls(layout, weights, activation, mean, std, spec, card)


def _check_layout(card_path: Path, saved: Any, expect: str | None) -> ObservationLayout:
    if not isinstance(saved, dict) or "name" not in saved:
        raise PolicyError(f"{card_path}: the card has no observation layout")
    name = saved["name"]
    if name not in LAYOUTS:
        raise PolicyError(f"{card_path}: unknown observation layout {name!r} (known: {', '.join(LAYOUTS)})")
    if expect is not None and name != expect:
        raise PolicyError(f"{card_path}: policy observes {name!r}, but this controller needs {expect!r}")
    current = LAYOUTS[name]
    if [list(f) for f in saved.get("fields", [])] != [list(f) for f in current.fields]:
        raise PolicyError(
            f"{card_path}: layout {name!r} was saved as {saved.get('fields')} but this code builds "
            f"{[list(f) for f in current.fields]}: the policy was trained for another observation"
        )
    return current


def shipped_policy_dir(controller: str) -> Path:
    return POLICIES_DIR / controller
