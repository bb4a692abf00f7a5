"""PPO for the residual policies, on a batched environment (torch, CPU).

Why PPO and not the paper's SAC: SAC with the paper's [512, 256, 128, 128] networks does about 40
gradient updates/s on these 2 cores (docs/TRAINING.md), so 10 M steps take days. PPO on a batched
simulator spends almost all of its time simulating, learns from 10 M steps in minutes, and is stable
with a near-zero initial residual (the actor's last layer starts small, so training starts from the
clipped-PX4 controller rather than from noise).

The environment contract (``sim.batched_env.BatchedHoverEnv``): ``reset() -> obs (N, D)``;
``step(action (N, 4) in [-1, 1]) -> obs, reward (N,), terminated (N,), truncated (N,), final_obs``,
resetting finished episodes itself (``final_obs`` holds their last observation, for bootstrapping
truncated episodes).
"""

from __future__ import annotations

import contextlib
import math
import os
import pickle
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn


UPDATE_PROBE_EVERY = 20  # iterations between measurements of the update on one and on two threads


@dataclass(frozen=True)
class PpoRecipe:
    name: str = "ppo-fast"
    total_steps: int = 6_400_000  # 500 iterations (issue 23: 10 M and 5 epochs gave no better policy)
    n_envs: int = 256
    rollout_steps: int = 50
    epochs: int = 4
    minibatch: int = 3200
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    hidden: tuple[int, ...] = (128, 128)
    activation: str = "tanh"
    log_std_init: float = -1.0
    actor_out_gain: float = 0.01
    eval_every_iters: int = 50
    checkpoint_every_iters: int = 50
    # processes the vehicles are simulated in (sim.parallel_env); 1: in the learner's own process. Two
    # workers were slower than one here (the pipes cost more than the second core gives: docs/TRAINING.md)
    env_workers: int = 1
    # torch threads for the gradient update (during the rollout torch keeps one: its idle threads would
    # spin on the core the simulation needs). 0: measured, every UPDATE_PROBE_EVERY iterations one update
    # on one thread and one on two, and the faster kept: two halve it on a quiet machine and triple it
    # beside another CPU-bound job (OpenMP's threads spin for the core). The weights are the same either
    # way (tests/test_training.py), so the choice does not change what is learnt.
    update_threads: int = 0
    # overlap the rollout with the update: while a process of its own trains on batch k, the learner's
    # process simulates batch k+1 with the weights from before that update (one update behind, which
    # PPO's ratio and clip account for: each batch carries the log-probabilities it was drawn with).
    # Both cores then work at once, each on one torch thread, with no lock between them (a thread in
    # the learner's process measured no faster: the simulation holds Python's GIL). What is learnt
    # depends on the data only, never on the processes' timing (tests/test_training.py).
    overlap: bool = True

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class VecEnv(Protocol):
    n_envs: int
    obs_size: int

    def reset(self) -> np.ndarray: ...

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...


def mlp(sizes: list[int], activation: str, out_gain: float) -> nn.Sequential:
    act = {"tanh": nn.Tanh, "relu": nn.ReLU}[activation]
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, gain=out_gain if last else math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(act())
    return nn.Sequential(*layers)


class RunningNorm:
    """Running mean/std of observations (Chan et al. parallel update), frozen into the saved policy."""

    def __init__(self, size: int) -> None:
        self.mean = np.zeros(size)
        self.var = np.ones(size)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        m, v, n = x.mean(axis=0), x.var(axis=0), len(x)
        delta = m - self.mean
        tot = self.count + n
        self.mean = self.mean + delta * n / tot
        self.var = (self.var * self.count + v * n + delta**2 * self.count * n / tot) / tot
        self.count = tot

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var) + 1e-6

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / self.std, -10.0, 10.0)


class ActorCritic(nn.Module):
    def __init__(self, obs_size: int, recipe: PpoRecipe) -> None:
        super().__init__()
        hidden = list(recipe.hidden)
        self.actor = mlp([obs_size, *hidden, 4], recipe.activation, recipe.actor_out_gain)
        self.critic = mlp([obs_size, *hidden, 1], recipe.activation, 1.0)
        self.log_std = nn.Parameter(torch.full((4,), recipe.log_std_init))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        return torch.distributions.Normal(self.actor(obs), self.log_std.exp())


@dataclass
class TrainState:
    iteration: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    curve: list[dict[str, float]] = field(default_factory=list)


class PpoTrainer:
    def __init__(self, env: VecEnv, recipe: PpoRecipe, seed: int) -> None:
        torch.manual_seed(seed)
        self.env = env
        self.recipe = recipe
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.model = ActorCritic(env.obs_size, recipe)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=recipe.lr, eps=1e-5)
        self.norm = RunningNorm(env.obs_size)
        self.state = TrainState()
        self._obs = env.reset()
        self._fast_threads = 1  # the update's faster thread count, as last measured
        self._probe_s: dict[int, float] = {}
        self.norm.update(self._obs)
        self._ep_return = np.zeros(env.n_envs)
        self._recent_returns: list[float] = []

    # --- checkpoints --------------------------------------------------------------------------
    def save_checkpoint(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp")
        torch.save(
            {
                "model": self.model.state_dict(),
                "opt": self.opt.state_dict(),
                "norm": {"mean": self.norm.mean, "var": self.norm.var, "count": self.norm.count},
                "state": asdict(self.state),
                "recipe": self.recipe.as_dict(),
                "seed": self.seed,
                "torch_rng": torch.get_rng_state(),
                "np_rng": self.rng.bit_generator.state,
            },
            tmp,
        )
        tmp.replace(path)

    def load_checkpoint(self, path: Path) -> None:
        ck = torch.load(path, weights_only=False)
        saved = {k: v for k, v in ck["recipe"].items() if k != "total_steps"}  # more steps may be asked for
        mine = {k: v for k, v in self.recipe.as_dict().items() if k != "total_steps"}
        if saved != mine or ck["seed"] != self.seed:
            diff = sorted(k for k in mine if saved.get(k) != mine[k]) + (
                ["seed"] if ck["seed"] != self.seed else []
            )
            raise ValueError(
                f"{path}: checkpoint of another run ({', '.join(diff)} differ); use another --out"
            )
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["opt"])
        self.norm.mean, self.norm.var, self.norm.count = (
            ck["norm"]["mean"],
            ck["norm"]["var"],
            ck["norm"]["count"],
        )
        self.state = TrainState(**ck["state"])
        torch.set_rng_state(ck["torch_rng"])
        self.rng.bit_generator.state = ck["np_rng"]

    # --- one iteration ---------------------------------------------------------------------------
    def _rollout(self) -> dict[str, torch.Tensor]:
        """One batch, simulated with the learner's weights as they are now."""
        model = self.model
        r = self.recipe
        n, t_len, d = self.env.n_envs, r.rollout_steps, self.env.obs_size
        obs_buf = np.zeros((t_len, n, d), np.float32)
        act_buf = np.zeros((t_len, n, 4), np.float32)
        logp_buf = np.zeros((t_len, n), np.float32)
        rew_buf = np.zeros((t_len, n), np.float32)
        done_buf = np.zeros((t_len, n), np.float32)
        val_buf = np.zeros((t_len + 1, n), np.float32)
        raw_obs = []
        for t in range(t_len):
            o = self.norm.normalize(self._obs).astype(np.float32)
            with torch.no_grad():
                ot = torch.from_numpy(o)
                dist = model.dist(ot)
                raw = dist.sample()
                logp = dist.log_prob(raw).sum(-1)
                val = model.critic(ot).squeeze(-1)
            action = np.tanh(raw.numpy())
            next_obs, rew, term, trunc, final_obs = self.env.step(action)
            rew = rew.astype(np.float64)
            if trunc.any():  # bootstrap truncated episodes from their final observation
                fo = torch.from_numpy(self.norm.normalize(final_obs[trunc]).astype(np.float32))
                with torch.no_grad():
                    rew[trunc] += r.gamma * model.critic(fo).squeeze(-1).numpy()
            self._ep_return += rew
            done = term | trunc
            for ret in self._ep_return[done]:
                self._recent_returns.append(float(ret))
            self._ep_return[done] = 0.0
            obs_buf[t], act_buf[t], logp_buf[t] = o, raw.numpy(), logp.numpy()
            rew_buf[t], done_buf[t], val_buf[t] = rew, done, val.numpy()
            raw_obs.append(next_obs)
            self._obs = next_obs
        last_obs = self.norm.normalize(self._obs).astype(np.float32)
        with torch.no_grad():
            val_buf[t_len] = model.critic(torch.from_numpy(last_obs)).squeeze(-1).numpy()
        self.norm.update(np.concatenate(raw_obs))
        adv = np.zeros((t_len, n), np.float32)
        last = np.zeros(n, np.float32)
        for t in reversed(range(t_len)):
            nonterminal = 1.0 - done_buf[t]
            delta = rew_buf[t] + r.gamma * val_buf[t + 1] * nonterminal - val_buf[t]
            last = delta + r.gamma * r.gae_lambda * nonterminal * last
            adv[t] = last
        ret = adv + val_buf[:-1]
        flat = lambda a: torch.from_numpy(a.reshape(t_len * n, *a.shape[2:]))  # noqa: E731
        return {
            "obs": flat(obs_buf),
            "act": flat(act_buf),
            "logp": flat(logp_buf),
            "adv": flat(adv),
            "ret": flat(ret),
            # for advantages taken again with the critic the update starts from (overlapped)
            "rew": torch.from_numpy(rew_buf),
            "done": torch.from_numpy(done_buf),
            "last_obs": torch.from_numpy(last_obs),
        }

    def _update_threads(self) -> int:
        """This update's torch threads: the recipe's, or (0) the probe's or the faster one measured; one
        when overlapped (the rollout has the other core)."""
        if self.recipe.overlap:
            return 1
        if self.recipe.update_threads > 0:
            return self.recipe.update_threads
        phase = self.state.iteration % UPDATE_PROBE_EVERY
        return (1, 2)[phase] if phase < 2 else self._fast_threads

    def _update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        threads, n = torch.get_num_threads(), self._update_threads()
        torch.set_num_threads(n)
        t0 = time.perf_counter()
        try:
            return self._gradient_steps(batch)
        finally:
            torch.set_num_threads(threads)
            probing = not self.recipe.overlap and self.recipe.update_threads <= 0
            if probing and self.state.iteration % UPDATE_PROBE_EVERY < 2:
                self._probe_s[n] = time.perf_counter() - t0
                if n == 2:
                    self._fast_threads = 2 if self._probe_s[2] < self._probe_s.get(1, math.inf) else 1

    def _gradient_steps(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        return gradient_steps(self.model, self.opt, self.rng, self.recipe, batch)

    def train(
        self,
        *,
        checkpoint: Path | None = None,
        evaluate: Callable[[PpoTrainer], dict[str, float]] | None = None,
        progress: Callable[[PpoTrainer, dict[str, float]], None] | None = None,
    ) -> TrainState:
        r = self.recipe
        per_iter = r.n_envs * r.rollout_steps
        n_iters = math.ceil(r.total_steps / per_iter)
        if self.state.iteration >= n_iters:
            return self.state
        updater = UpdateProcess(self) if r.overlap else None
        try:
            t0 = time.perf_counter()
            batch = self._rollout()
            while self.state.iteration < n_iters:
                last = self.state.iteration + 1 == n_iters
                if updater is not None:  # the update over there, the next batch here, at once
                    updater.submit(batch)
                    next_batch = None if last else self._rollout()
                    stats = updater.result()  # and the learner's weights are the updated ones
                else:
                    stats = self._update(batch)
                    next_batch = None if last else self._rollout()
                self.state.iteration += 1
                self.state.env_steps += per_iter
                self.state.wall_s += time.perf_counter() - t0
                recent = self._recent_returns[-200:]
                stats["mean_return"] = float(np.mean(recent)) if recent else float("nan")
                stats["env_steps"] = self.state.env_steps
                stats["wall_s"] = self.state.wall_s
                if evaluate is not None and (self.state.iteration % r.eval_every_iters == 0 or last):
                    t1 = time.perf_counter()
                    stats.update(evaluate(self))
                    self.state.wall_s += time.perf_counter() - t1
                    self.state.curve.append({k: float(v) for k, v in stats.items()})
                if checkpoint is not None and (self.state.iteration % r.checkpoint_every_iters == 0 or last):
                    if updater is not None:
                        updater.fetch_optimizer()
                    self.save_checkpoint(checkpoint)
                if progress is not None:
                    progress(self, stats)
                t0 = time.perf_counter()
                batch = next_batch
            if updater is not None:
                updater.fetch_optimizer()
        finally:
            if updater is not None:
                updater.close()
        return self.state

    def export_weights(self) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
        """Actor weights (out, in) per layer and the observation normalization, for ``ResidualPolicy``."""
        return export_mlp(self.model.actor, self.norm)


def gradient_steps(
    model: ActorCritic,
    opt: torch.optim.Optimizer,
    rng: np.random.Generator,
    r: PpoRecipe,
    batch: dict[str, torch.Tensor],
) -> dict[str, float]:
    """PPO's epochs over one batch (clipped surrogate, value loss, gradient clip). ``lag`` in the stats:
    how far the weights being trained already are from the ones that drew the batch (the largest
    |log-probability change| over its first 1024 samples, before the first step): 0 without overlap,
    one update's worth with."""
    total = len(batch["obs"])
    with torch.no_grad():  # on the first 1024 samples: the whole batch would cost 5 % of the update
        k = slice(0, 1024)
        logp0 = model.dist(batch["obs"][k]).log_prob(batch["act"][k]).sum(-1)
        lag = float((logp0 - batch["logp"][k]).abs().max())
    if r.overlap:  # the batch's values came from the critic one update behind: take them again
        batch = batch | fresh_advantages(model, batch, r)
    stats = {"pg_loss": 0.0, "v_loss": 0.0, "clipfrac": 0.0}
    n_mb = 0
    for _ in range(r.epochs):
        perm = torch.from_numpy(rng.permutation(total))
        for start in range(0, total, r.minibatch):
            idx = perm[start : start + r.minibatch]
            dist = model.dist(batch["obs"][idx])
            logp = dist.log_prob(batch["act"][idx]).sum(-1)
            ratio = (logp - batch["logp"][idx]).exp()
            adv = batch["adv"][idx]
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg = -torch.min(ratio * adv, ratio.clamp(1 - r.clip, 1 + r.clip) * adv).mean()
            v = model.critic(batch["obs"][idx]).squeeze(-1)
            v_loss = 0.5 * ((v - batch["ret"][idx]) ** 2).mean()
            ent = dist.entropy().sum(-1).mean()
            loss = pg + r.vf_coef * v_loss - r.ent_coef * ent
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), r.max_grad_norm)
            opt.step()
            stats["pg_loss"] += float(pg.detach())
            stats["v_loss"] += float(v_loss.detach())
            stats["clipfrac"] += float(((ratio - 1).abs() > r.clip).float().mean())
            n_mb += 1
    return {k: v / max(n_mb, 1) for k, v in stats.items()} | {"lag": lag}


def fresh_advantages(
    model: ActorCritic, batch: dict[str, torch.Tensor], r: PpoRecipe
) -> dict[str, torch.Tensor]:
    """GAE advantages and returns of ``batch`` with ``model``'s critic (the rewards, ends and the last
    observation are the batch's): what the rollout would have computed with these weights."""
    rew, done = batch["rew"].numpy(), batch["done"].numpy()
    t_len, n = rew.shape
    with torch.no_grad():
        val = model.critic(batch["obs"]).squeeze(-1).numpy().reshape(t_len, n)
        nxt = model.critic(batch["last_obs"]).squeeze(-1).numpy()
    adv = np.zeros((t_len, n), np.float32)  # numpy: a loop of 50 small steps is 6x slower in torch
    last = np.zeros(n, np.float32)
    for t in reversed(range(t_len)):
        nonterminal = 1.0 - done[t]
        delta = rew[t] + r.gamma * nxt * nonterminal - val[t]
        last = delta + r.gamma * r.gae_lambda * nonterminal * last
        adv[t] = last
        nxt = val[t]
    return {"adv": torch.from_numpy(adv.reshape(-1)), "ret": torch.from_numpy((adv + val).reshape(-1))}


def _to_numpy(obj: Any) -> Any:
    """Tensors to numpy arrays, recursively (what crosses the pipe: no torch shared-memory handles)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().numpy().copy()
    if isinstance(obj, dict):
        return {k: _to_numpy(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_numpy(v) for v in obj)
    return obj


def _to_torch(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(obj)
    if isinstance(obj, dict):
        return {k: _to_torch(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_torch(v) for v in obj)
    return obj


class UpdateProcess:
    """The gradient update in a process of its own (``PpoRecipe.overlap``), so that it runs beside the
    next rollout on the other core: ``python -m sim.training.ppo_update``, spoken to in pickles over its
    stdin and stdout (a plain subprocess: multiprocessing's spawn would import the caller's main script
    again in the child, which a script without a ``__main__`` guard does not survive). It starts from the
    trainer's model, optimizer and shuffling state; :meth:`result` puts the updated weights into the
    trainer's model, :meth:`fetch_optimizer` the optimizer's and the shuffling's state (a checkpoint)."""

    def __init__(self, trainer: PpoTrainer) -> None:
        self.trainer = trainer
        root = str(Path(__file__).resolve().parents[2])  # the project: the child imports it as we do
        path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
        env = {**os.environ, "PYTHONPATH": path}
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "sim.training.ppo_update"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )
        init = {
            "obs_size": trainer.env.obs_size,
            "recipe": trainer.recipe,
            "model": _to_numpy(trainer.model.state_dict()),
            "opt": _to_numpy(trainer.opt.state_dict()),
            "rng": trainer.rng.bit_generator.state,
        }
        self._send(("init", init))

    def _send(self, msg: Any) -> None:
        assert self._proc.stdin is not None
        try:
            pickle.dump(msg, self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise RuntimeError(f"the PPO update process died (exit code {self._proc.poll()})") from None

    def _recv(self) -> Any:
        assert self._proc.stdout is not None
        try:
            kind, payload = pickle.load(self._proc.stdout)
        except (EOFError, OSError, pickle.UnpicklingError):
            raise RuntimeError(f"the PPO update process died (exit code {self._proc.wait()})") from None
        if kind == "error":
            raise RuntimeError(f"the PPO update process failed:\n{payload}")
        return payload

    def submit(self, batch: dict[str, torch.Tensor]) -> None:
        self._send(("update", _to_numpy(batch)))

    def result(self) -> dict[str, float]:
        stats, weights = self._recv()
        self.trainer.model.load_state_dict(_to_torch(weights))
        return stats

    def fetch_optimizer(self) -> None:
        self._send(("state", None))
        opt, rng = self._recv()
        self.trainer.opt.load_state_dict(_to_torch(opt))
        self.trainer.rng.bit_generator.state = rng

    def close(self) -> None:
        with contextlib.suppress(RuntimeError):
            self._send(("stop", None))
        try:
            self._proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        for f in (self._proc.stdin, self._proc.stdout):
            if f is not None:
                with contextlib.suppress(OSError):
                    f.close()


def update_worker(inp: Any, out: Any) -> None:
    """The update process's loop (``sim.training.ppo_update``): the same model, optimizer and shuffling
    as the trainer's, one torch thread; pickles in from ``inp``, out to ``out``."""
    torch.set_num_threads(1)
    kind, init = pickle.load(inp)
    assert kind == "init"
    recipe: PpoRecipe = init["recipe"]
    model = ActorCritic(init["obs_size"], recipe)
    opt = torch.optim.Adam(model.parameters(), lr=recipe.lr, eps=1e-5)
    model.load_state_dict(_to_torch(init["model"]))
    opt.load_state_dict(_to_torch(init["opt"]))
    rng = np.random.default_rng()
    rng.bit_generator.state = init["rng"]

    def send(msg: Any) -> None:
        pickle.dump(msg, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()

    try:
        while True:
            kind, payload = pickle.load(inp)
            if kind == "stop":
                return
            if kind == "state":
                send(("ok", (_to_numpy(opt.state_dict()), rng.bit_generator.state)))
                continue
            stats = gradient_steps(model, opt, rng, recipe, _to_torch(payload))
            send(("ok", (stats, _to_numpy(model.state_dict()))))
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        return
    except Exception:
        send(("error", traceback.format_exc()))


def export_mlp(
    net: nn.Sequential, norm: RunningNorm
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """An MLP's (weight (out, in), bias) per layer as float64 arrays, with the normalization it expects."""
    layers = [m for m in net if isinstance(m, nn.Linear)]
    weights = [
        (m.weight.detach().double().numpy().copy(), m.bias.detach().double().numpy().copy()) for m in layers
    ]
    return weights, norm.mean.copy(), norm.std.copy()
