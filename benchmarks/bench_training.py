"""Throughput of the training pieces on this machine: why the default recipe is PPO on the batched twin.

    .venv/bin/python benchmarks/bench_training.py [--split]

Measures (one thread each): vehicle control steps per second of the pybullet Gymnasium env and of the
batched env at 256 vehicles, PPO iterations (rollout + update) per second with the default recipe, and
SAC gradient updates per second with the paper's [512, 256, 128, 128] networks at the authors' batch of
128, and what 10 M steps would cost each way. Then (``--split``) one PPO iteration of the default recipe
cut in two, rollout and update, with the vehicles in the learner's process or in two workers and the
update on one thread or two, and the default: the update in a process of its own beside the next rollout (what
``PpoRecipe.env_workers``, ``update_threads`` and ``overlap`` were chosen on: docs/TRAINING.md,
issue 23). Run it twice at once to see the update beside another CPU-bound job.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from sim.batched_env import BatchedHoverEnv
from sim.gym_env import HoverGustEnv
from sim.training.ppo import PpoRecipe, PpoTrainer
from sim.training.sac import SacRecipe, SacTrainer


def split() -> None:
    """Seconds per iteration of the default recipe: rollout and update, by workers and update threads."""
    from sim.parallel_env import ParallelHoverEnv
    from sim.scenario import ROBUST

    torch.set_num_threads(1)
    print("| vehicles in | update threads | rollout (s) | update (s) | iteration (s) |")
    print("| --- | --- | --- | --- | --- |")
    for workers in (1, 2):
        for threads in (1, 2):
            r = replace(PpoRecipe(), overlap=False, update_threads=threads, env_workers=workers)
            env = (
                BatchedHoverEnv("wind-aware-prior", r.n_envs, 0, ROBUST)
                if workers == 1
                else ParallelHoverEnv("wind-aware-prior", r.n_envs, 0, ROBUST, workers)
            )
            tr = PpoTrainer(env, r, 0)
            roll = upd = 0.0
            for i in range(8):
                t0 = time.perf_counter()
                batch = tr._rollout()
                t1 = time.perf_counter()
                tr._update(batch)
                if i >= 2:  # the first two warm up
                    roll, upd = roll + t1 - t0, upd + time.perf_counter() - t1
            where = "the learner's process" if workers == 1 else f"{workers} worker processes"
            print(f"| {where} | {threads} | {roll / 6:.3f} | {upd / 6:.3f} | {(roll + upd) / 6:.3f} |")
            if workers > 1:
                env.close()
    # the default: the update in a process of its own beside the next rollout (one torch thread each)
    r = PpoRecipe()
    tr = PpoTrainer(BatchedHoverEnv("wind-aware", r.n_envs, 0, ROBUST), r, 0)
    per_iter = r.n_envs * r.rollout_steps
    tr.recipe = replace(r, total_steps=2 * per_iter)
    tr.train()  # warm-up
    tr.recipe = replace(r, total_steps=10 * per_iter)
    t0 = time.perf_counter()
    tr.train()  # 8 iterations, the update process started afresh as each training starts
    per = (time.perf_counter() - t0) / 8
    print(f"| the learner's process, the update in its own beside it | 1 + 1 | - | - | {per:.3f} |")


def main() -> None:
    import sys

    if "--split" in sys.argv[1:]:
        split()
        return
    torch.set_num_threads(1)
    env = HoverGustEnv("wind-aware")
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(400):
        env.step(np.zeros(4))
    gym_sps = 400 / (time.perf_counter() - t0)
    env.close()

    benv = BatchedHoverEnv("wind-aware", 256, 0)
    benv.reset()
    t0 = time.perf_counter()
    for _ in range(50):
        benv.step(np.zeros((256, 4)))
    batched_sps = 256 * 50 / (time.perf_counter() - t0)

    recipe = replace(PpoRecipe(), total_steps=256 * 50 * 4)
    ppo = PpoTrainer(BatchedHoverEnv("wind-aware", 256, 1), recipe, 1)
    t0 = time.perf_counter()
    ppo.train()
    ppo_sps = recipe.total_steps / (time.perf_counter() - t0)

    sac = SacTrainer(BatchedHoverEnv("wind-aware", 50, 2), replace(SacRecipe(), total_steps=5000), 2)
    for _ in range(20):
        o = sac.env.step(np.zeros((50, 4)))
        sac._store(sac._o, np.zeros((50, 4), np.float32), o[1], o[4], o[2].astype(np.float32))
        sac._o = o[0]
    t0 = time.perf_counter()
    for _ in range(50):
        sac._train_step()
    sac_ups = 50 / (time.perf_counter() - t0)
    ratio = SacRecipe().gradient_steps / (SacRecipe().train_freq * SacRecipe().n_envs)

    print("| what | rate | 10 M steps |")
    print("| --- | --- | --- |")
    print(f"| pybullet Gymnasium env, 1 vehicle | {gym_sps:,.0f} steps/s | {1e7 / gym_sps / 3600:.1f} h |")
    print(f"| batched env, 256 vehicles | {batched_sps:,.0f} steps/s | {1e7 / batched_sps / 60:.1f} min |")
    print(f"| PPO ppo-fast (rollout + update) | {ppo_sps:,.0f} steps/s | {1e7 / ppo_sps / 60:.1f} min |")
    print(
        f"| SAC paper-sac gradient updates (batch 128) | {sac_ups:,.1f} updates/s | "
        f"{1e7 * ratio / sac_ups / 3600:.1f} h at the authors' {ratio:.2f} updates per step |"
    )


if __name__ == "__main__":
    main()
