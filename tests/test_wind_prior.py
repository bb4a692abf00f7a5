"""The wind-aware controller's model prior (core.wind_prior): its batched twin, its place in the residual
controller, its fallbacks, and the policy card that names it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from flowdrone_app.config.builders import build_batched_prior, build_batched_px4, build_prior, build_px4
from flowdrone_app.core.controllers import ResidualController
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.observation import LAYOUTS
from flowdrone_app.core.residual import ResidualSpec
from flowdrone_app.core.types import PositionSetpoint, VehicleState, WindEstimate
from flowdrone_app.models.policy import PolicyError, ResidualPolicy

SP = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
DT = 0.025


def _trajectory(rng, n_vehicles, n_ticks):
    """Smooth random states, winds and thrusts: (quat (T, N, 4), vel (T, N, 3), wind, thrust (T, N))."""
    t = np.arange(n_ticks)[:, None] * DT
    phase = rng.uniform(0, 6.28, (1, n_vehicles))
    roll, pitch, yaw = 0.2 * np.sin(2 * t + phase), 0.15 * np.cos(3 * t + phase), 0.3 * np.sin(t + phase)
    quat = np.stack(
        [quat_from_euler(r, p, y) for r, p, y in zip(roll.ravel(), pitch.ravel(), yaw.ravel(), strict=True)]
    )
    quat = quat.reshape(n_ticks, n_vehicles, 4)
    vel = np.stack([np.sin(t + phase), 0.5 * np.cos(2 * t + phase), 0.2 * np.sin(5 * t + 0 * phase)], axis=-1)
    wind = np.stack([4 + 2 * np.sin(0.5 * t + phase), np.cos(t + phase), 0.0 * (t + phase)], axis=-1)
    thrust = 17.0 + 3.0 * np.sin(4 * t + phase)
    return quat, vel, wind, thrust


def test_the_batched_prior_is_the_prior_vehicle_by_vehicle(cfg):
    rng = np.random.default_rng(3)
    n, ticks = 5, 300
    quat, vel, wind, thrust = _trajectory(rng, n, ticks)
    batched = build_batched_prior(cfg, n)
    scalars = [build_prior(cfg) for _ in range(n)]
    kappa = 1.0 + 0.2 * np.sin(np.arange(ticks)[:, None] / 30.0 + np.arange(n))  # PX4's, moving
    for k in range(ticks):
        acc_b = batched.step(quat[k], vel[k], wind[k], thrust[k], kappa[k])
        for i, prior in enumerate(scalars):
            st = VehicleState(k * DT, np.zeros(3), vel[k, i], quat[k, i], np.zeros(3))
            acc = prior.step(st, wind[k, i], float(thrust[k, i]), float(kappa[k, i]))
            assert acc_b[i] == pytest.approx(acc, abs=1e-9), (k, i)


def test_the_batched_hover_thrust_update_is_the_scalar_one(cfg):
    rng = np.random.default_rng(5)
    n = 4
    batched, scalars = build_batched_px4(cfg, n), [build_px4(cfg) for _ in range(n)]
    quat, vel, _, _ = _trajectory(rng, n, 40)
    pos = rng.normal(0.0, 0.3, (40, n, 3)) + np.array([0.0, 0.0, 1.0])
    for k in range(40):
        hover = cfg.vehicle.hover_thrust * (1.0 + 0.1 * np.sin(k / 5.0 + np.arange(n)))
        if k % 7 == 3:
            hover[1] = np.nan  # ignored, as by the scalar port
        if k % 9 == 4:
            hover[2] = 0.97  # bounded to 0.9, as by the scalar port (setHoverThrust)
        batched.update_hover_thrust(hover)
        out_b = batched.step(pos[k], vel[k], quat[k], SP.pos_enu_m, 0.0, DT)
        for i, px4 in enumerate(scalars):
            px4.update_hover_thrust(float(hover[i]))
            st = VehicleState(k * DT, pos[k, i], vel[k, i], quat[k, i], np.zeros(3))
            out = px4.step(st, SP, DT)
            assert out_b.thrust_n[i] == pytest.approx(out.thrust_n, rel=1e-12)
            assert out_b.rate_sp_flu_rad_s[i] == pytest.approx(out.rate_sp_flu_rad_s, abs=1e-10)
            assert batched.hover_thrust_n[i] == pytest.approx(px4.hover_thrust_n, rel=1e-12)


class _Policy:
    def __init__(self, mode="ok"):
        self.layout, self.residual, self.mode = LAYOUTS["wind-aware"], ResidualSpec(), mode

    def act(self, obs):
        if self.mode == "raise":
            raise RuntimeError("boom")
        return np.full(4, 0.1)


def _wind(valid=True):
    h = np.tile([4.0, 1.0, 0.0], (5, 1))
    return WindEstimate(
        1.0, h[0], np.zeros(3), valid, "sensor", "" if valid else "NaN on v3", history_enu_m_s=h
    )


def _state(t=1.0):
    return VehicleState(
        t, np.array([0.1, 0.0, 1.0]), np.array([0.2, 0.0, 0.0]), quat_from_euler(0, 0.05, 0), np.zeros(3)
    )


def test_over_its_prior_the_residual_falls_back_to_the_observer_and_never_to_nothing(cfg):
    ctl = ResidualController("wind-aware", build_px4(cfg), _Policy(), prior=build_prior(cfg))
    ok = ctl.step(_state(), SP, _wind(), DT)
    assert ok.in_charge == "wind-aware" and not ok.fallback_reason
    assert ok.px4.acc_sp_enu_m_s2[0] < -1.0  # the drag of a wind blowing toward +x, cancelled: upwind
    lost = ctl.step(_state(1.025), SP, _wind(valid=False), DT)
    assert lost.in_charge == "disturbance-observer" and "observer only" in lost.fallback_reason
    assert lost.residual_thrust_n == 0.0
    err = ResidualController("wind-aware", build_px4(cfg), _Policy("raise"), prior=build_prior(cfg))
    out = err.step(_state(), SP, _wind(), DT)
    assert out.in_charge == "wind-model-observer" and "policy error" in out.fallback_reason
    ctl.px4.update_hover_thrust(0.9 * ctl.px4.nominal_hover_thrust_norm)
    ctl.hand_back("FDE_TILT")  # PX4's hover-thrust estimate is the baseline's own: it stays
    assert ctl.px4.hover_thrust_norm == pytest.approx(0.9 * ctl.px4.nominal_hover_thrust_norm)
    back = ctl.step(_state(1.05), SP, _wind(), DT)
    assert back.in_charge == "baseline" and back.px4.acc_sp_enu_m_s2[0] > -1.0  # no feedforward any more


def test_the_card_names_the_prior_and_refuses_an_unknown_one(tmp_path, cfg):
    layout = LAYOUTS["wind-aware"]
    rng = np.random.default_rng(0)
    weights = [(rng.normal(size=(8, layout.size)), np.zeros(8)), (rng.normal(size=(4, 8)), np.zeros(4))]
    pol = ResidualPolicy(
        layout, weights, "tanh", np.zeros(layout.size), np.ones(layout.size), prior="wind-model-observer"
    )
    pol.save(tmp_path / "p")
    assert ResidualPolicy.load(tmp_path / "p").prior == "wind-model-observer"
    card = json.loads((tmp_path / "p" / "card.json").read_text())
    card["prior"] = "magic"
    (tmp_path / "p" / "card.json").write_text(json.dumps(card))
    with pytest.raises(PolicyError, match="prior"):
        ResidualPolicy.load(tmp_path / "p")
    del card["prior"]  # the cards shipped before: over PX4 alone
    (tmp_path / "p" / "card.json").write_text(json.dumps(card))
    assert ResidualPolicy.load(tmp_path / "p").prior == "none"


def test_a_residual_is_never_flown_without_the_prior_it_learned_over(tmp_path, cfg):
    """A wind-unaware card that names a prior is refused (the wind-unaware controller has none): the
    policy would fly a controller it was never trained on."""
    from flowdrone_app.flight_setup import build_controller
    from flowdrone_app.models.policy import shipped_policy_dir

    import shutil

    shutil.copytree(shipped_policy_dir("wind-unaware"), tmp_path / "u")
    card = json.loads((tmp_path / "u" / "card.json").read_text())
    card["prior"] = "wind-model-observer"
    (tmp_path / "u" / "card.json").write_text(json.dumps(card))
    with pytest.raises(PolicyError, match="prior"):
        build_controller("wind-unaware", cfg, tmp_path / "u")
    ctl = build_controller("wind-aware", cfg)  # the shipped one names its prior and gets it
    assert isinstance(ctl, ResidualController) and ctl.prior is not None


def test_the_prior_alone_is_a_controller_with_the_wind_aware_fallbacks_but_no_policy(cfg):
    """``wind-model-observer``: the wind-aware's prior flown alone. Its feedforward cancels the measured
    wind's drag (upwind acceleration), the observer alone flies a tick whose wind is lost, the baseline
    flies after the envelope was left, and a refused PX4 input gives the baseline's safe command."""
    from flowdrone_app.core.controllers import CONTROLLERS, WindModelObserverController
    from flowdrone_app.flight_setup import build_controller

    assert "wind-model-observer" in CONTROLLERS
    ctl = build_controller("wind-model-observer", cfg)
    assert isinstance(ctl, WindModelObserverController)
    ok = ctl.step(_state(), SP, _wind(), DT)
    assert ok.in_charge == "wind-model-observer" and not ok.fallback_reason
    assert ok.px4.acc_sp_enu_m_s2[0] < -1.0 and ok.residual_thrust_n == 0.0
    lost = ctl.step(_state(1.025), SP, _wind(valid=False), DT)
    assert lost.in_charge == "disturbance-observer" and "observer only" in lost.fallback_reason
    assert lost.px4.acc_sp_enu_m_s2[0] > -1.0  # no feedforward of a wind it does not have
    ctl.hand_back("FDE_POS_ERR")
    back = ctl.step(_state(1.05), SP, _wind(), DT)
    assert back.in_charge == "baseline" and "FDE_POS_ERR" in back.fallback_reason
    assert back.px4.acc_sp_enu_m_s2[0] > -1.0
    ctl.reset()
    bad = VehicleState(1.1, np.array([np.nan, 0.0, 1.0]), np.zeros(3), quat_from_euler(0, 0, 0), np.zeros(3))
    refused = ctl.step(bad, SP, _wind(), DT)
    assert refused.in_charge == "baseline" and "PX4 refused" in refused.fallback_reason


def test_a_policy_that_observes_the_prior_sees_what_the_training_env_shows_it(cfg):
    """``wind-aware-prior``: the observation's prior part is the prior's acceleration of the previous
    tick and PX4's kappa - 1, in flight (ResidualController) as in the training env (BatchedHoverEnv)."""
    from flowdrone_app.core.observation import LAYOUTS as L
    from sim.batched_env import BatchedHoverEnv
    from sim.scenario import ROBUST

    layout = L["wind-aware-prior"]
    assert layout.prior_inputs and layout.size == L["wind-aware"].size + 4

    class Recorder:
        def __init__(self):
            self.layout, self.residual, self.seen = layout, ResidualSpec(), []

        def act(self, obs):
            self.seen.append(obs)
            return np.zeros(4)

    pol = Recorder()
    ctl = ResidualController("wind-aware", build_px4(cfg), pol, prior=build_prior(cfg))
    accs = []
    for k in range(3):
        ctl.step(_state(1.0 + k * DT), SP, _wind(), DT)
        accs.append(ctl._last_prior_acc.copy())
    tail = layout.scales[-4:]
    assert np.allclose(pol.seen[0][-4:], 0.0)  # the first tick: no prior output yet, kappa 1
    assert np.allclose(pol.seen[2][-4:-1] * tail[:3], accs[1], atol=1e-5)  # the previous tick's
    assert pol.seen[2][-1] * tail[3] == pytest.approx(ctl.px4.kappa - 1.0, abs=1e-6)
    env = BatchedHoverEnv("wind-aware-prior", 3, seed=1, scenario=ROBUST, cfg=cfg)
    obs = env.reset()
    assert np.allclose(obs[:, -4:], 0.0)
    for _ in range(3):
        acc = env._prior_acc.copy()
        obs, *_ = env.step(np.zeros((3, 4)))
        assert not np.allclose(env._prior_acc, acc)
        assert np.allclose(obs[:, -4:-1] * tail[:3], env._prior_acc, atol=1e-5)
        assert np.allclose(obs[:, -1] * tail[3], env.px4.kappa - 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="prior"):
        BatchedHoverEnv("wind-aware-prior", 2, seed=1, cfg=cfg)  # a scenario with no prior to observe
