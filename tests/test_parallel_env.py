"""The training env split across processes (sim.parallel_env): the same vehicles as BatchedHoverEnv's,
group by group, and its workers gone when it closes."""

from __future__ import annotations

import numpy as np
import pytest

from sim.batched_env import BatchedHoverEnv
from sim.parallel_env import ParallelHoverEnv
from sim.scenario import ROBUST, Scenario


@pytest.mark.parametrize("scenario", [Scenario(episode_s=0.5), ROBUST], ids=["paper", "robust"])
def test_each_worker_is_the_batched_env_it_holds(scenario):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (30, 7, 4))
    with ParallelHoverEnv("wind-aware", 7, 3, scenario, workers=2) as par:
        a = BatchedHoverEnv("wind-aware", 4, 3, scenario)
        b = BatchedHoverEnv("wind-aware", 3, 3 + 7919, scenario)
        assert par.n_envs == 7 and par.obs_size == a.obs_size and par.residual == a.residual
        assert np.array_equal(par.reset(), np.concatenate([a.reset(), b.reset()]))
        for act in actions:  # episodes of 0.5 s end and auto-reset in there
            got = par.step(act)
            want = [np.concatenate([x, y]) for x, y in zip(a.step(act[:4]), b.step(act[4:]), strict=True)]
            for g, w in zip(got, want, strict=True):
                assert np.array_equal(g, w)
        procs = list(par._procs)
    assert all(not p.is_alive() for p in procs)


def test_workers_must_fit_the_vehicles():
    with pytest.raises(ValueError, match="workers"):
        ParallelHoverEnv("wind-aware", 2, 0, Scenario(), workers=3)
