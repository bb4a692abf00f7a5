"""SAC, the paper's algorithm, with its network and the authors' public settings (recipe ``paper-sac``).

Available for the faithful comparison, not the default: with the [512, 256, 128, 128] networks it does
about 40 gradient updates/s on these 2 cores, so the paper's 10-20 M steps at the authors' update ratio
(300 gradient steps every 50 env steps of 50 envs) take days (docs/TRAINING.md). Same environment
contract and policy export as ``sim.training.ppo``, so ``flowdrone train --recipe paper-sac`` produces a
policy ``flowdrone fly`` can load.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sim.training.ppo import RunningNorm, TrainState, VecEnv, export_mlp, mlp


@dataclass(frozen=True)
class SacRecipe:
    name: str = "paper-sac"
    total_steps: int = 20_000_000
    n_envs: int = 50
    batch: int = 128
    buffer: int = 2_000_000
    lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    train_freq: int = 50  # env steps (of all envs) between training phases
    gradient_steps: int = 300
    ent_coef: float = 0.003
    learning_starts: int = 10_000
    hidden: tuple[int, ...] = (512, 256, 128, 128)
    activation: str = "relu"
    eval_every_iters: int = 20
    checkpoint_every_iters: int = 20

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Actor(nn.Module):
    def __init__(self, obs_size: int, hidden: list[int], activation: str) -> None:
        super().__init__()
        self.mean = mlp([obs_size, *hidden, 4], activation, 0.01)
        self.log_std = mlp([obs_size, *hidden, 4], activation, 0.01)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mu = self.mean(obs)
        std = self.log_std(obs).clamp(-5, 2).exp()
        raw = mu + std * torch.randn_like(mu)
        logp = torch.distributions.Normal(mu, std).log_prob(raw).sum(-1)
        logp = logp - (2 * (math.log(2) - raw - nn.functional.softplus(-2 * raw))).sum(-1)  # tanh Jacobian
        return raw, torch.tanh(raw), logp


class SacTrainer:
    def __init__(self, env: VecEnv, recipe: SacRecipe, seed: int) -> None:
        torch.manual_seed(seed)
        self.env, self.recipe, self.seed = env, recipe, seed
        self.rng = np.random.default_rng(seed)
        h = list(recipe.hidden)
        d = env.obs_size
        self.actor = _Actor(d, h, recipe.activation)
        self.q = nn.ModuleList([mlp([d + 4, *h, 1], recipe.activation, 1.0) for _ in range(2)])
        self.q_targ = nn.ModuleList([mlp([d + 4, *h, 1], recipe.activation, 1.0) for _ in range(2)])
        self.q_targ.load_state_dict(self.q.state_dict())
        self.opt_pi = torch.optim.Adam(self.actor.parameters(), lr=recipe.lr)
        self.opt_q = torch.optim.Adam(self.q.parameters(), lr=recipe.lr)
        self.norm = RunningNorm(d)
        size = min(recipe.buffer, max(recipe.total_steps, 1))
        self._obs = np.zeros((size, d), np.float32)
        self._next = np.zeros((size, d), np.float32)
        self._act = np.zeros((size, 4), np.float32)
        self._rew = np.zeros(size, np.float32)
        self._done = np.zeros(size, np.float32)
        self._ptr, self._full = 0, False
        self.state = TrainState()
        self._o = env.reset()
        self.norm.update(self._o)

    def _store(self, o, a, r, o2, d) -> None:  # type: ignore[no-untyped-def]
        n = len(o)
        idx = (self._ptr + np.arange(n)) % len(self._rew)
        self._obs[idx], self._act[idx], self._rew[idx], self._next[idx], self._done[idx] = o, a, r, o2, d
        self._ptr = int((self._ptr + n) % len(self._rew))
        self._full = self._full or self._ptr < n

    def _train_step(self) -> None:
        r = self.recipe
        high = len(self._rew) if self._full else self._ptr
        i = self.rng.integers(0, high, r.batch)
        o = torch.from_numpy(self.norm.normalize(self._obs[i]).astype(np.float32))
        o2 = torch.from_numpy(self.norm.normalize(self._next[i]).astype(np.float32))
        a, rew, done = (
            torch.from_numpy(self._act[i]),
            torch.from_numpy(self._rew[i]),
            torch.from_numpy(self._done[i]),
        )
        with torch.no_grad():
            _, a2, logp2 = self.actor.sample(o2)
            q2 = torch.min(*(q(torch.cat([o2, a2], -1)).squeeze(-1) for q in self.q_targ))
            target = rew + r.gamma * (1 - done) * (q2 - r.ent_coef * logp2)
        q_loss = sum(((q(torch.cat([o, a], -1)).squeeze(-1) - target) ** 2).mean() for q in self.q)
        self.opt_q.zero_grad()
        q_loss.backward()  # type: ignore[union-attr]
        self.opt_q.step()
        _, a_new, logp = self.actor.sample(o)
        q_new = torch.min(*(q(torch.cat([o, a_new], -1)).squeeze(-1) for q in self.q))
        pi_loss = (r.ent_coef * logp - q_new).mean()
        self.opt_pi.zero_grad()
        pi_loss.backward()
        self.opt_pi.step()
        with torch.no_grad():
            for p, pt in zip(self.q.parameters(), self.q_targ.parameters(), strict=True):
                pt.mul_(1 - r.tau).add_(r.tau * p)

    def train(
        self,
        *,
        checkpoint: Path | None = None,
        evaluate: Callable[[Any], dict[str, float]] | None = None,
        progress: Callable[[Any, dict[str, float]], None] | None = None,
    ) -> TrainState:
        r = self.recipe
        steps_per_iter = r.train_freq * r.n_envs
        n_iters = math.ceil(r.total_steps / steps_per_iter)
        while self.state.iteration < n_iters:
            t0 = time.perf_counter()
            for _ in range(r.train_freq):
                with torch.no_grad():
                    o = torch.from_numpy(self.norm.normalize(self._o).astype(np.float32))
                    raw, _, _ = self.actor.sample(o)
                a = np.tanh(raw.numpy())
                o2, rew, term, _trunc, final = self.env.step(a)
                self._store(self._o, a, rew, final, term.astype(np.float32))
                self._o = o2
            self.norm.update(self._o)
            self.state.env_steps += steps_per_iter
            if self.state.env_steps >= r.learning_starts:
                for _ in range(r.gradient_steps):
                    self._train_step()
            self.state.iteration += 1
            self.state.wall_s += time.perf_counter() - t0
            stats: dict[str, float] = {
                "env_steps": self.state.env_steps,
                "wall_s": self.state.wall_s,
                "mean_return": float("nan"),
            }
            last = self.state.iteration == n_iters
            if evaluate is not None and (self.state.iteration % r.eval_every_iters == 0 or last):
                stats.update(evaluate(self))
                self.state.curve.append({k: float(v) for k, v in stats.items()})
            if checkpoint is not None and (self.state.iteration % r.checkpoint_every_iters == 0 or last):
                torch.save(
                    {
                        "actor": self.actor.state_dict(),
                        "q": self.q.state_dict(),
                        "state": asdict(self.state),
                        "recipe": r.as_dict(),
                        "seed": self.seed,
                    },
                    checkpoint,
                )
            if progress is not None:
                progress(self, stats)
        return self.state

    def act_mean(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.actor.mean(torch.from_numpy(self.norm.normalize(obs).astype(np.float32))).numpy()

    def export_weights(self) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
        """The actor's mean network: the deterministic policy ``flowdrone fly`` runs."""
        return export_mlp(self.actor.mean, self.norm)
