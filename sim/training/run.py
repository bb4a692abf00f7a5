"""``flowdrone train``: train a residual policy with a named recipe, evaluate it, save it with its card.

Writes into ``--out``: ``checkpoint.pt`` (resumable: rerunning the same command continues), the policy
(``policy.npz`` + ``card.json``, weights only), ``curve.json`` and ``learning_curve.png``.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from flowdrone_app.models.policy import ResidualPolicy
from sim.parallel_env import ParallelHoverEnv
from sim.scenario import PAPER_X_ONLY, ROBUST, ROBUST_UNAWARE, Scenario
from sim.training.ppo import PpoRecipe, PpoTrainer
from sim.training.sac import SacRecipe, SacTrainer

CONTROLLER_LAYOUTS = {
    # the wind history, as the shipped policy's; "wind-aware-prior" (the prior's state too) was tried and
    # lost on EKF2's estimate (docs/TRAINING.md, issue 23)
    "wind-aware": "wind-aware",
    "wind-unaware": "wind-unaware",
    "wind-aware-x": "wind-aware-x",
}
RECIPES: dict[str, PpoRecipe | SacRecipe] = {
    # default: ~4 minutes on these 2 cores alone, ~7 beside another CPU-bound job (docs/TRAINING.md)
    "ppo-fast": PpoRecipe(),
    # a short run for tests and smoke checks
    "ppo-smoke": PpoRecipe(
        name="ppo-smoke",
        total_steps=64 * 50 * 12,
        n_envs=64,
        minibatch=800,
        eval_every_iters=4,
        checkpoint_every_iters=4,
        env_workers=1,
    ),
    # the paper's SAC with its [512, 256, 128, 128] ReLU networks and the authors' settings: days here
    "paper-sac": SacRecipe(),
}


def scenario_for(controller: str) -> Scenario:
    """The paper's faithful comparison (wind-aware-x): +X gusts only, over PX4 alone; the shipped
    wind-aware: a residual over the model prior, on wider gusts, turbulence and airframes
    (``sim.scenario.ROBUST``); the wind-unaware: the paper's residual over PX4 alone on those
    (``ROBUST_UNAWARE``)."""
    return {"wind-aware-x": PAPER_X_ONLY, "wind-aware": ROBUST, "wind-unaware": ROBUST_UNAWARE}.get(
        controller, Scenario()
    )


def plot_curve(curve: list[dict[str, float]], out_png: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [c["env_steps"] / 1e6 for c in curve]
    fig, ax = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    ax[0].plot(steps, [c["eval_mean_dist_m"] for c in curve], "o-", label="mean distance")
    ax[0].plot(steps, [c["eval_gust_max_m"] for c in curve], "s-", label="max distance in the gust")
    ax[0].set_ylabel("evaluation, m")
    ax[0].legend()
    ax[0].grid(alpha=0.3)
    ax[1].plot(steps, [c["mean_return"] for c in curve], "-")
    ax[1].set_ylabel("training return")
    ax[1].set_xlabel("environment steps (millions)")
    ax[1].grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def train(
    controller: str,
    out_dir: Path,
    *,
    recipe_name: str = "ppo-fast",
    steps: int | None = None,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    from sim.batched_env import BatchedHoverEnv

    if controller not in CONTROLLER_LAYOUTS:
        raise ValueError(f"unknown controller {controller!r}; trainable: {', '.join(CONTROLLER_LAYOUTS)}")
    if recipe_name not in RECIPES:
        raise ValueError(f"unknown recipe {recipe_name!r}; known: {', '.join(RECIPES)}")
    recipe = RECIPES[recipe_name]
    if steps is not None:
        recipe = replace(recipe, total_steps=steps)
    workers = getattr(recipe, "env_workers", 1)
    # one thread: torch's idle OpenMP threads spin and would take the core the simulation's workers need
    torch.set_num_threads(1)
    out_dir.mkdir(parents=True, exist_ok=True)
    layout = CONTROLLER_LAYOUTS[controller]
    scenario = scenario_for(controller)
    env: BatchedHoverEnv | ParallelHoverEnv = (
        ParallelHoverEnv(layout, recipe.n_envs, seed, scenario, workers)
        if workers > 1
        else BatchedHoverEnv(layout, recipe.n_envs, seed, scenario)
    )
    try:
        return _train(controller, out_dir, recipe, seed, progress, layout, scenario, env)
    finally:
        if isinstance(env, ParallelHoverEnv):
            env.close()


def _train(
    controller: str,
    out_dir: Path,
    recipe: PpoRecipe | SacRecipe,
    seed: int,
    progress: bool,
    layout: str,
    scenario: Scenario,
    env: Any,
) -> dict[str, Any]:
    from sim.batched_env import BatchedHoverEnv

    eval_env = BatchedHoverEnv(layout, 128, seed + 1_000_003, scenario)
    ckpt = out_dir / "checkpoint.pt"
    trainer: PpoTrainer | SacTrainer
    resumed = False
    if isinstance(recipe, SacRecipe):
        trainer = SacTrainer(env, recipe, seed)  # no resume: the 2 M-sample replay buffer is not saved
        act = trainer.act_mean
    else:
        ppo = trainer = PpoTrainer(env, recipe, seed)
        resumed = ckpt.is_file()
        if resumed:
            ppo.load_checkpoint(ckpt)

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                o = torch.from_numpy(ppo.norm.normalize(obs).astype(np.float32))
                return ppo.model.actor(o).numpy()

    def evaluate(_t: object) -> dict[str, float]:
        return eval_env.evaluate_policy(act)

    t_start = time.perf_counter()
    if progress:
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

        bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
        )
        with bar:
            task = bar.add_task(
                f"train {controller}", total=recipe.total_steps, completed=trainer.state.env_steps, info=""
            )

            def show(t: PpoTrainer | SacTrainer, stats: dict[str, float]) -> None:
                info = f"return {stats['mean_return']:.1f}"
                if "eval_mean_dist_m" in stats:
                    info += (
                        f" | eval mean {stats['eval_mean_dist_m']:.3f} m, "
                        f"gust max {stats['eval_gust_max_m']:.3f} m"
                    )
                bar.update(task, completed=t.state.env_steps, info=info)

            state = trainer.train(checkpoint=ckpt, evaluate=evaluate, progress=show)
    else:
        state = trainer.train(checkpoint=ckpt, evaluate=evaluate)

    weights, mean, std = trainer.export_weights()
    policy = ResidualPolicy(
        env.layout, weights, recipe.activation, mean, std, env.residual, prior=scenario.prior
    )
    card = {
        "controller": controller,
        "recipe": recipe.as_dict(),
        "algorithm": "SAC" if isinstance(recipe, SacRecipe) else "PPO",
        "seed": seed,
        "env_steps": state.env_steps,
        "train_wall_s": round(state.wall_s, 1),
        "resumed": resumed,
        "scenario": scenario.as_dict(),
        "final_eval": state.curve[-1] if state.curve else {},
        "trained_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    policy.save(out_dir, card)
    (out_dir / "curve.json").write_text(json.dumps(state.curve, indent=1) + "\n")
    if state.curve:
        plot_curve(state.curve, out_dir / "learning_curve.png", f"{controller}, {recipe.name}, seed {seed}")
    card["session_wall_s"] = round(time.perf_counter() - t_start, 1)
    return card
