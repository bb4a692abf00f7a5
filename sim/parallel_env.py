"""``BatchedHoverEnv`` split across worker processes, so that a training run uses every core.

The trainer steps N vehicles at once; numpy on arrays of a few hundred runs on one core, so the
vehicles are split into ``workers`` groups, each a ``BatchedHoverEnv`` in its own process (seeded
``seed + 7919 * i``), stepped at the same time: while the workers simulate, the trainer's process
waits, and while the trainer learns, the workers wait. Same interface as ``BatchedHoverEnv`` for the
trainer (``n_envs``, ``obs_size``, ``layout``, ``residual``, ``reset()``, ``step(action)``);
``close()`` (or the context manager) stops the workers.

Processes are started with ``spawn`` (a fork of a process that has loaded torch can deadlock).
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing.connection import Connection
from types import TracebackType
from typing import Any

import numpy as np

from flowdrone_app.core.observation import LAYOUTS
from sim.scenario import Scenario


def _worker(conn: Connection, layout: str, n_envs: int, seed: int, scenario: Scenario) -> None:
    from sim.batched_env import BatchedHoverEnv

    env = BatchedHoverEnv(layout, n_envs, seed, scenario)
    while True:
        cmd, data = conn.recv()
        if cmd == "step":
            conn.send(env.step(data))
        elif cmd == "reset":
            conn.send(env.reset())
        else:
            conn.close()
            return


class ParallelHoverEnv:
    def __init__(self, layout: str, n_envs: int, seed: int, scenario: Scenario, workers: int = 2) -> None:
        if not 1 <= workers <= n_envs:
            raise ValueError(f"workers = {workers}: must be in [1, n_envs = {n_envs}]")
        self.layout = LAYOUTS[layout]
        self.n_envs = n_envs
        self.obs_size = self.layout.size
        self.scenario = scenario
        self.residual = scenario.residual_spec  # each worker's BatchedHoverEnv's
        sizes = [n_envs // workers + (i < n_envs % workers) for i in range(workers)]
        self._bounds = np.cumsum([0, *sizes])
        ctx = mp.get_context("spawn")
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        for i, size in enumerate(sizes):
            here, there = ctx.Pipe()
            proc = ctx.Process(
                target=_worker, args=(there, layout, size, seed + 7919 * i, scenario), daemon=True
            )
            proc.start()
            there.close()
            self._conns.append(here)
            self._procs.append(proc)

    def reset(self) -> np.ndarray:
        return np.concatenate(self._ask([("reset", None)] * len(self._conns)))

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        a = np.asarray(action)
        parts = self._ask(
            [("step", a[self._bounds[i] : self._bounds[i + 1]]) for i in range(len(self._conns))]
        )
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(5))  # type: ignore[return-value]

    def _ask(self, messages: list[tuple[str, Any]]) -> list[Any]:
        try:
            for c, msg in zip(self._conns, messages, strict=True):
                c.send(msg)
            return [c.recv() for c in self._conns]
        except (EOFError, OSError) as exc:
            codes = [p.exitcode for p in self._procs]
            raise RuntimeError(
                f"a simulation worker of the training env stopped (exit codes {codes}: {exc!r}). A script "
                "that trains must start under `if __name__ == '__main__':` (the workers are spawned and "
                "import the main module); `flowdrone train` does"
            ) from exc

    def close(self) -> None:
        for c in self._conns:
            try:
                c.send(("close", None))
                c.close()
            except OSError:
                pass
        for p in self._procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
        self._conns, self._procs = [], []

    def __enter__(self) -> ParallelHoverEnv:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
