"""Train the MAST sensor model on tunnel data (torch, CPU, one thread), judged against the physical model.

The recipe (the defaults of :class:`TrainingRecipe`; measured results in ``docs/SENSOR.md``): the data
are split at random by row into train and test (``test_fraction``); the inputs are the five voltages and
their squares, standardized with the training split's mean and std; the angle network (two hidden ReLU
layers of 64) regresses (cos, sin) of the angle, the speed network (one hidden Tanh layer of 32) the
standardized speed, both by mean squared error; Adam, the learning rate warmed up linearly over the
first 10 % of the steps to 3e-3, then cosine-decayed to 3e-6; batch 512, 150 epochs. Deterministic for
a seed: ``torch.manual_seed``, a seeded torch generator for the batches, ``numpy.random.default_rng(seed)``
for the split, one thread.

The physical model (:func:`flowdrone_app.sensing.physical.fit_mast_params`) is fitted on the same
training split and both are scored on the same test split; its fitted parameters go into the model card,
so the in-loop estimator can fall back to the physical inversion with no tunnel data at hand.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from flowdrone_app.sensing.calibration import CalibrationData, CalibrationError, sha256_data
from flowdrone_app.sensing.physical import fit_mast_params
from flowdrone_app.sensing.sensor_card import FEATURES, FORMAT_VERSION
from flowdrone_app.sensing.sensor_eval import evaluate
from flowdrone_app.sensing.sensor_model import SensorModel


@dataclass(frozen=True)
class TrainingRecipe:
    """Sizes and optimizer settings (the defaults are the shipped model's recipe)."""

    epochs: int = 150
    angle_hidden: tuple[int, int] = (64, 64)  # paper: two hidden ReLU layers
    speed_hidden: int = 32  # paper: one hidden Tanh layer
    features: str = "volts_and_squares"  # or "volts"
    batch_size: int = 512
    learning_rate: float = 3e-3  # peak: linear warm-up, then cosine decay
    warmup_fraction: float = 0.1
    input_margin_fraction: float = 0.05  # of each channel's training span, either side, for in_range
    speed_margin_fraction: float = 0.05  # of the training speed span, either side, for in_range

    def __post_init__(self) -> None:
        if self.features not in FEATURES:
            raise ValueError(f"TrainingRecipe.features: {self.features!r} is not one of {sorted(FEATURES)}")
        if self.epochs < 1 or self.batch_size < 1 or self.speed_hidden < 1 or min(self.angle_hidden) < 1:
            raise ValueError(f"TrainingRecipe: sizes and epochs must be >= 1: {self}")
        if len(self.angle_hidden) != 2:
            raise ValueError(f"TrainingRecipe.angle_hidden: two hidden layers, got {self.angle_hidden}")
        if not 0 < self.learning_rate < 1 or min(self.input_margin_fraction, self.speed_margin_fraction) < 0:
            raise ValueError(f"TrainingRecipe: learning_rate in (0, 1), margin >= 0: {self}")


def features_of(volts: np.ndarray, features: str) -> np.ndarray:
    """The network's input features (before normalization) for volts (n, 5)."""
    v = np.asarray(volts, dtype=float)
    return np.concatenate([v, v * v], axis=1) if features == "volts_and_squares" else v


def _networks(n_in: int, recipe: TrainingRecipe) -> tuple[torch.nn.Sequential, torch.nn.Sequential]:
    h1, h2 = recipe.angle_hidden
    angle_net = torch.nn.Sequential(
        torch.nn.Linear(n_in, h1),
        torch.nn.ReLU(),
        torch.nn.Linear(h1, h2),
        torch.nn.ReLU(),
        torch.nn.Linear(h2, 2),
    )
    speed_net = torch.nn.Sequential(
        torch.nn.Linear(n_in, recipe.speed_hidden), torch.nn.Tanh(), torch.nn.Linear(recipe.speed_hidden, 1)
    )
    return angle_net, speed_net


def _weights(prefix: str, net: torch.nn.Sequential) -> dict[str, np.ndarray]:
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    out: dict[str, np.ndarray] = {}
    for i, lin in enumerate(linears):
        out[f"{prefix}_w{i}"] = lin.weight.detach().numpy().T.astype(np.float32)  # (in, out)
        out[f"{prefix}_b{i}"] = lin.bias.detach().numpy().astype(np.float32)
    return out


def _fit(
    angle_net: torch.nn.Sequential,
    speed_net: torch.nn.Sequential,
    x: torch.Tensor,
    y_angle: torch.Tensor,
    y_speed: torch.Tensor,
    recipe: TrainingRecipe,
    seed: int,
    progress: bool,
    console: Console | None,
) -> list[float]:
    """Adam with warm-up and cosine decay over shuffled minibatches; returns each epoch's mean loss."""
    params = [*angle_net.parameters(), *speed_net.parameters()]
    opt = torch.optim.Adam(params, lr=recipe.learning_rate)
    n = len(x)
    steps_per_epoch = math.ceil(n / recipe.batch_size)
    total_steps = recipe.epochs * steps_per_epoch
    warmup = max(1, round(recipe.warmup_fraction * total_steps))

    def lr_factor(step: int) -> float:  # linear warm-up, then cosine decay to 1e-3 of the peak
        if step < warmup:
            return (step + 1) / warmup
        done = min(1.0, (step - warmup) / max(1, total_steps - warmup))
        return 1e-3 + (1.0 - 1e-3) * 0.5 * (1.0 + math.cos(math.pi * done))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    gen = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    bar = Progress(
        TextColumn("training sensor model"),
        BarColumn(),
        TextColumn("epoch {task.completed}/{task.total}"),
        TextColumn("loss {task.fields[loss]:.2e}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console or Console(stderr=True),
        disable=not progress,
        transient=False,
    )
    with bar:
        task = bar.add_task("train", total=recipe.epochs, loss=float("nan"))
        for _ in range(recipe.epochs):
            perm = torch.randperm(n, generator=gen)
            loss_sum = 0.0
            for i in range(0, n, recipe.batch_size):
                idx = perm[i : i + recipe.batch_size]
                xb = x[idx]
                angle_loss = ((angle_net(xb) - y_angle[idx]) ** 2).mean()
                loss = angle_loss + ((speed_net(xb) - y_speed[idx]) ** 2).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                loss_sum += float(loss.detach()) * len(idx)
            losses.append(loss_sum / n)
            bar.update(task, advance=1, loss=losses[-1])
    return losses


def train_sensor_model(
    data: CalibrationData,
    *,
    seed: int,
    test_fraction: float = 0.2,
    recipe: TrainingRecipe | None = None,
    epochs: int | None = None,
    angle_hidden: tuple[int, int] | None = None,
    speed_hidden: int | None = None,
    progress: bool = False,
    console: Console | None = None,
) -> tuple[SensorModel, dict[str, Any]]:
    """Train the two networks on ``data`` (split by ``test_fraction``); returns the model and a report.

    The report (also the card's ``test_metrics``) holds the test-split errors of the network and of the
    physical inversion fitted on the training split, and their ratios (network / physical).
    ``epochs``, ``angle_hidden`` and ``speed_hidden``, when given, override the recipe's.
    """
    recipe = recipe or TrainingRecipe()
    overrides = {"epochs": epochs, "angle_hidden": angle_hidden, "speed_hidden": speed_hidden}
    overrides = {k: v for k, v in overrides.items() if v is not None}
    if overrides:
        recipe = TrainingRecipe(**{**asdict(recipe), **overrides})
    if seed < 0:
        raise ValueError(f"train_sensor_model: seed must be >= 0, got {seed}")
    train, test = data.split(np.random.default_rng(seed), test_fraction)
    if np.ptp(train.speed_m_s) <= 0:
        raise CalibrationError(f"{data.source}: all rows have one speed; a speed model needs several")
    t0 = time.perf_counter()
    n_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(seed)
        feats = features_of(train.volts, recipe.features)
        mean, std = feats.mean(axis=0), feats.std(axis=0)
        std = np.where(std > 1e-12, std, 1.0)
        speed_mean, speed_std = float(train.speed_m_s.mean()), float(train.speed_m_s.std())
        x = torch.tensor((feats - mean) / std, dtype=torch.float32)
        theta = train.angle_rad
        y_angle = torch.tensor(np.stack([np.cos(theta), np.sin(theta)], axis=1), dtype=torch.float32)
        y_speed = torch.tensor((train.speed_m_s - speed_mean) / speed_std, dtype=torch.float32)[:, None]
        angle_net, speed_net = _networks(x.shape[1], recipe)
        losses = _fit(angle_net, speed_net, x, y_angle, y_speed, recipe, seed, progress, console)
    finally:
        torch.set_num_threads(n_threads)
    train_s = time.perf_counter() - t0
    physical = fit_mast_params(train)
    wall_s = time.perf_counter() - t0

    lo, hi = train.volts.min(axis=0), train.volts.max(axis=0)
    n_in = x.shape[1]
    card: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "kind": "flowdrone MAST sensor model (paper Sec. III-C)",
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "architecture": {
            "features": recipe.features,
            "angle_net": {
                "layers": [n_in, *recipe.angle_hidden, 2],
                "activation": "relu",
                "output": "cos, sin of the angle",
            },
            "speed_net": {
                "layers": [n_in, recipe.speed_hidden, 1],
                "activation": "tanh",
                "output": "standardized speed",
            },
            "angle_convention": "flow moves TOWARD angle, MAST frame (body FLU), from +x counter-clockwise",
        },
        "input_normalization": {"mean": mean.tolist(), "std": std.tolist()},
        "output_normalization": {"speed_mean_m_s": speed_mean, "speed_std_m_s": speed_std},
        "training_input_range_v": {
            "min": lo.tolist(),
            "max": hi.tolist(),
            "margin_v": (recipe.input_margin_fraction * (hi - lo)).tolist(),
        },
        "training_speed_range_m_s": {
            "min": float(train.speed_m_s.min()),
            "max": float(train.speed_m_s.max()),
            "margin_m_s": recipe.speed_margin_fraction * float(np.ptp(train.speed_m_s)),
        },
        "training_data": {
            "sha256": sha256_data(data),
            "rows": len(data),
            "source": data.source,
            "train_rows": len(train),
            "test_rows": len(test),
            "speed_range_m_s": [float(data.speed_m_s.min()), float(data.speed_m_s.max())],
        },
        "training": {
            "seed": seed,
            "test_fraction": test_fraction,
            **asdict(recipe),
            "optimizer": "Adam, linear warm-up then cosine decay of the lr",
            "loss": "MSE(cos, sin) + MSE(standardized speed)",
            "final_loss": losses[-1],
            "train_wall_time_s": round(train_s, 2),
            "wall_time_s": round(wall_s, 2),
            "torch_version": torch.__version__,
            "numpy_version": np.__version__,
        },
        "physical_params": physical.to_dict(),
        "physical_params_note": "fitted on the training split by fit_mast_params; pitch_h not identified",
    }
    weights = {**_weights("angle", angle_net), **_weights("speed", speed_net)}
    model = SensorModel(weights, {**card, "test_metrics": {}})
    report = {"split": "random rows of the training data, held out", **evaluate(model, test)}
    model.card["test_metrics"] = report
    report = {
        **report,
        "wall_time_s": round(wall_s, 2),
        "train_wall_time_s": round(train_s, 2),
        "final_loss": losses[-1],
        "epochs": recipe.epochs,
        "n_train": len(train),
    }
    return model, report
