"""Training: PPO learns, runs resume, the SAC recipe runs, and a policy file flies."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import sim.training.run as run
from flowdrone_app.cli import main
from flowdrone_app.models.policy import PolicyError, ResidualPolicy
from flowdrone_app.runtime.flight_log import read_log
from sim.batched_env import BatchedHoverEnv
from sim.scenario import Scenario
from sim.training.ppo import PpoTrainer


def test_short_ppo_run_improves_on_the_untrained_policy():
    # PPO's learning on a run this short is judged on the plain loop: one update behind (the default's
    # overlap) learns later, and its 16 iterations did not yet beat the untrained policy here (0.327
    # against 0.316 m). The overlapped recipe's learning is judged at full length, on the goals of
    # learning_pays (three seeds: docs/TRAINING.md); its machinery by the tests below.
    recipe = replace(run.RECIPES["ppo-smoke"], total_steps=64 * 50 * 16, overlap=False)
    torch.set_num_threads(1)
    # PPO's learning itself, on the truth: with EKF2's estimate (the default) the evaluation's 3D distance
    # carries the estimate's ~13 cm height offset, which no policy can change and a run this short
    # cannot be told apart under (docs/TRAINING.md)
    truth = Scenario(estimate_errors="none")
    env = BatchedHoverEnv("wind-unaware", recipe.n_envs, seed=3, scenario=truth)
    eval_env = BatchedHoverEnv("wind-unaware", 64, seed=99, scenario=truth)
    trainer = PpoTrainer(env, recipe, seed=3)

    def act(obs):
        with torch.no_grad():
            return trainer.model.actor(
                torch.from_numpy(trainer.norm.normalize(obs).astype(np.float32))
            ).numpy()

    before = eval_env.evaluate_policy(act)["eval_mean_dist_m"]
    trainer.train()
    after = eval_env.evaluate_policy(act)["eval_mean_dist_m"]
    assert after < before, (before, after)


def test_training_is_reproducible_from_the_seed():
    recipe = replace(run.RECIPES["ppo-smoke"], total_steps=64 * 50 * 2)
    weights = []
    for _ in range(2):
        t = PpoTrainer(BatchedHoverEnv("wind-aware", recipe.n_envs, seed=5), recipe, seed=5)
        t.train()
        weights.append(t.export_weights()[0][-1][0])
    assert np.array_equal(weights[0], weights[1])


def test_overlapped_training_is_reproducible_and_one_update_behind():
    """Overlapped, the update runs in a process of its own beside the next rollout: the weights come out
    the same run after run (the processes' timing never enters), and each batch after the first was
    drawn by the weights from before the update running beside it (``lag``: zero without overlap)."""
    recipe = replace(run.RECIPES["ppo-smoke"], total_steps=64 * 50 * 3, overlap=True)
    runs = []
    for _ in range(2):
        t = PpoTrainer(BatchedHoverEnv("wind-aware", recipe.n_envs, seed=7), recipe, seed=7)
        lags: list[float] = []
        t.train(progress=lambda tr, stats, lags=lags: lags.append(stats["lag"]))
        runs.append((np.concatenate([w.ravel() for layer in t.export_weights()[0] for w in layer]), lags))
    assert np.array_equal(runs[0][0], runs[1][0])
    lags = runs[0][1]
    assert lags[0] < 1e-5 and all(lag > 1e-4 for lag in lags[1:]), lags
    plain = replace(recipe, overlap=False)
    t = PpoTrainer(BatchedHoverEnv("wind-aware", plain.n_envs, seed=7), plain, seed=7)
    lags = []
    t.train(progress=lambda tr, stats: lags.append(stats["lag"]))
    assert max(lags) < 1e-5, lags


def test_advantages_taken_again_with_the_same_critic_are_the_rollout_s():
    """Overlapped, the update takes the batch's advantages again with the critic it starts from (the
    rollout's is one update behind); with the rollout's own critic they are what the rollout computed."""
    from sim.training.ppo import fresh_advantages

    recipe = replace(run.RECIPES["ppo-smoke"], overlap=True)
    t = PpoTrainer(BatchedHoverEnv("wind-aware", recipe.n_envs, seed=2), recipe, seed=2)
    batch = t._rollout()
    again = fresh_advantages(t.model, batch, recipe)
    assert torch.allclose(again["adv"], batch["adv"], atol=1e-5)
    assert torch.allclose(again["ret"], batch["ret"], atol=1e-5)


def test_an_update_process_that_fails_stops_the_training_with_its_error():
    # a minibatch of 0 fails only where the update runs (range() with a step of 0), not in the rollout
    recipe = replace(run.RECIPES["ppo-smoke"], total_steps=64 * 50 * 2, overlap=True, minibatch=0)
    t = PpoTrainer(BatchedHoverEnv("wind-aware", recipe.n_envs, seed=7), recipe, seed=7)
    with pytest.raises(RuntimeError, match=r"update process failed(.|\n)*ValueError"):
        t.train()


def test_cli_train_writes_policy_card_curve_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "train",
        "--controller",
        "wind-aware",
        "--recipe",
        "ppo-smoke",
        "--steps",
        str(64 * 50 * 8),
        "--out",
        str(out),
    ]
    assert main(args) == 0
    assert "trained wind-aware" in capsys.readouterr().out
    for f in ("policy.npz", "card.json", "checkpoint.pt", "curve.json", "learning_curve.png"):
        assert (out / f).is_file(), f
    card = json.loads((out / "card.json").read_text())
    assert card["layout"]["name"] == "wind-aware" and card["recipe"]["name"] == "ppo-smoke"
    assert card["env_steps"] == 64 * 50 * 8 and not card["resumed"]
    # twice the steps: resumes from the checkpoint instead of starting over
    assert main([*args[:-4], "--steps", str(64 * 50 * 16), "--out", str(out)]) == 0
    card2 = json.loads((out / "card.json").read_text())
    assert card2["resumed"] and card2["env_steps"] == 64 * 50 * 16
    ResidualPolicy.load(out, expect_layout="wind-aware")


def test_sac_recipe_trains_the_papers_network(tmp_path, monkeypatch):
    tiny = replace(
        run.RECIPES["paper-sac"],
        name="sac-tiny",
        n_envs=10,
        total_steps=10 * 50 * 3,
        learning_starts=500,
        gradient_steps=5,
        eval_every_iters=3,
        checkpoint_every_iters=3,
    )
    monkeypatch.setitem(run.RECIPES, "sac-tiny", tiny)
    card = run.train("wind-unaware", tmp_path, recipe_name="sac-tiny", progress=False)
    assert card["algorithm"] == "SAC"
    policy = ResidualPolicy.load(tmp_path, "wind-unaware")
    assert policy.card["hidden_sizes"] == [512, 256, 128, 128] and policy.activation == "relu"


def test_bad_training_arguments(tmp_path):
    assert main(["train", "--controller", "wind-aware", "--recipe", "magic", "--out", str(tmp_path)]) == 2
    assert main(["train", "--controller", "wind-aware", "--steps", "0", "--out", str(tmp_path)]) == 2


def test_a_nan_policy_is_refused_and_one_that_answers_nan_flies_on_the_baseline(tmp_path, capsys):
    from flowdrone_app.core.observation import LAYOUTS

    size = LAYOUTS["wind-unaware"].size
    rng = np.random.default_rng(0)
    weights = [(rng.normal(size=(8, size)), np.zeros(8)), (np.full((4, 8), np.nan), np.zeros(4))]
    with pytest.raises(PolicyError, match="finite"):  # nothing NaN is ever written as a policy
        ResidualPolicy(LAYOUTS["wind-unaware"], weights, "tanh", np.zeros(size), np.ones(size)).save(
            tmp_path / "nan", {}
        )
    assert not (tmp_path / "nan" / "policy.npz").exists()
    # a policy that answers NaN in flight (an injected fault for the whole flight): the baseline flies
    rc = main(
        [
            "fly",
            "--controller",
            "wind-unaware",
            "--json",
            "--log-dir",
            str(tmp_path / "logs"),
            "--set",
            "mission.calm_time_s=1",
            "--set",
            "mission.gust_time_s=1",
            "--inject-fault",
            "policy:garbage@0:2",
        ]
    )
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["loop"]["fallback_ticks"] == 80
    cols = read_log(Path(res["log_path"]))
    assert set(cols["fallback"]) == {1.0} and set(cols["in_charge"]) == {0.0}  # baseline in charge


@pytest.mark.parametrize("controller", ["wind-aware", "wind-unaware"])
def test_a_policy_for_another_layout_is_refused(tmp_path, capsys, controller):
    other = "wind-unaware" if controller == "wind-aware" else "wind-aware"
    size = __import__("flowdrone_app.core.observation", fromlist=["LAYOUTS"]).LAYOUTS[other].size
    w = [(np.zeros((4, size)), np.zeros(4))]
    ResidualPolicy(
        __import__("flowdrone_app.core.observation", fromlist=["LAYOUTS"]).LAYOUTS[other],
        w,
        "tanh",
        np.zeros(size),
        np.ones(size),
    ).save(tmp_path / "p", {})
    assert main(["fly", "--controller", controller, "--policy", str(tmp_path / "p")]) == 2
    assert "wind" in capsys.readouterr().err


@pytest.mark.parametrize("controller", ["wind-aware", "wind-unaware"])
def test_shipped_policy_loads_with_its_card(controller):
    from flowdrone_app.models.policy import shipped_policy_dir

    policy = ResidualPolicy.load(
        shipped_policy_dir(controller), expect_layout=run.CONTROLLER_LAYOUTS[controller]
    )
    for key in ("recipe", "env_steps", "train_wall_s", "seed", "layout", "evaluation"):
        assert key in policy.card, key


def test_shipped_wind_aware_policy_beats_the_baseline_on_a_seeded_gust_flight(tmp_path, capsys):
    results = {}
    for controller in ("baseline", "wind-aware"):
        assert (
            main(["fly", "--controller", controller, "--seed", "7", "--json", "--log-dir", str(tmp_path)])
            == 0
        )
        results[controller] = json.loads(capsys.readouterr().out)
    assert results["wind-aware"]["loop"]["fallback_ticks"] == 0
    for m in ("max_error_m", "mse_m2", "range_m"):
        assert results["wind-aware"]["metrics"][m] < results["baseline"]["metrics"][m], m


def test_the_update_learns_the_same_on_one_thread_as_on_two():
    """The default recipe picks the update's torch threads by measuring (one or two, whichever is faster
    on the machine as it is loaded): that choice must not change what is learnt."""
    from sim.scenario import ROBUST
    from sim.training.ppo import UPDATE_PROBE_EVERY, PpoRecipe

    def weights(threads: int) -> torch.Tensor:
        torch.manual_seed(0)
        recipe = replace(
            PpoRecipe(), overlap=False, update_threads=threads, n_envs=32, rollout_steps=20, minibatch=160
        )
        tr = PpoTrainer(BatchedHoverEnv("wind-aware-prior", 32, 0, ROBUST), recipe, 0)
        for _ in range(2):
            tr._update(tr._rollout())
            tr.state.iteration += 1
        return torch.cat([p.detach().flatten() for p in tr.model.parameters()])

    before = torch.get_num_threads()
    assert torch.equal(weights(1), weights(2))
    assert torch.equal(weights(0), weights(1))  # measured: the probe's two updates, then the faster
    assert torch.get_num_threads() == before and UPDATE_PROBE_EVERY >= 2
