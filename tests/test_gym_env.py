"""The Gymnasium env and its batched twin: the API, the task, and the same dynamics."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from flowdrone_app.core.residual import MAX_PX4_RATE_CLIP_RAD_S, ResidualSpec
from sim.batched_env import BatchedHoverEnv
from sim.gym_env import HoverGustEnv
from sim.scenario import Scenario


@pytest.mark.parametrize("layout", ["wind-aware", "wind-unaware", "wind-aware-x"])
def test_check_env(layout):
    env = HoverGustEnv(layout)
    check_env(env, skip_render_check=True)
    env.close()


def test_episode_is_10s_and_reward_is_minus_distance_yaw_and_effort():
    env = HoverGustEnv("wind-aware", Scenario(estimate_errors="none"))
    obs, info = env.reset(seed=3)
    assert obs.shape == (22,) and 0.7 <= info["drag_scale"] <= 1.3
    steps, done = 0, False
    while not done:
        obs, reward, term, trunc, info = env.step(np.zeros(4))
        yaw = env._sim.state().euler_rad[2]
        assert reward == pytest.approx(-info["distance_m"] - 0.5 * abs(yaw))
        steps += 1
        done = term or trunc
    assert steps == 400 and trunc and not term
    env.close()


def test_batched_env_matches_the_gym_env_on_a_shared_episode():
    """Same gust (no turbulence, no sensor noise), same start: the two envs give the same observations."""
    sc = Scenario(
        turbulence_m_s=0.0,
        wind_noise_m_s=0.0,
        drag_scale=(1.0, 1.0),
        random_direction=True,
        estimate_errors="none",
    )
    gym_env = HoverGustEnv("wind-aware", sc)
    obs_g, _ = gym_env.reset(seed=11)
    batched = BatchedHoverEnv("wind-aware", 2, seed=0, scenario=sc)
    batched.reset()
    gust = gym_env._gust
    batched.gusts.set_from_step_gust(None, gust)
    st = gym_env._sim.state()
    batched.sim.reset(None, pos_enu_m=st.pos_enu_m, quat_enu_flu=st.quat_enu_flu)
    batched.px4.reset()
    batched._fill_wind(np.ones(2, dtype=bool))
    batched._estimate()
    rng = np.random.default_rng(0)
    obs_b = batched.observe()
    assert np.allclose(obs_b[0], obs_g, atol=1e-5)
    for _ in range(200):
        a = rng.uniform(-1, 1, 4)
        obs_g, r_g, *_ = gym_env.step(a)
        obs_b, r_b, *_ = batched.step(np.tile(a, (2, 1)))
    assert np.allclose(obs_b[0], obs_g, atol=1e-4)
    assert r_b[0] == pytest.approx(r_g, abs=1e-6)
    gym_env.close()


def test_batched_env_auto_resets_and_bootstraps():
    env = BatchedHoverEnv("wind-unaware", 8, seed=1, scenario=Scenario(episode_s=0.5))
    env.reset()
    for k in range(20):
        obs, _rew, _term, trunc, final = env.step(np.zeros((8, 4)))
        if k == 19:
            assert trunc.all() and np.all(env.k == 0)
            assert not np.allclose(final, obs)  # final observation of the old episode, obs of the new one
    baseline = BatchedHoverEnv(
        "wind-aware", 16, 5, residual=ResidualSpec(px4_rate_clip_rad_s=MAX_PX4_RATE_CLIP_RAD_S)
    )
    clip_only = BatchedHoverEnv("wind-aware", 16, 5)
    zero = lambda o: np.zeros((len(o), 4))  # noqa: E731
    # the rate clip alone, with no residual, is worse than PX4: what the residual has to make up for
    assert (
        clip_only.evaluate_policy(zero)["eval_gust_max_m"] > baseline.evaluate_policy(zero)["eval_gust_max_m"]
    )
