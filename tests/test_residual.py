"""Residual composition, the observation layout, policy files, and the controllers' fallbacks."""

import json
import math

import numpy as np
import pytest

from flowdrone_app.config.builders import build_px4
from flowdrone_app.core.controllers import ResidualController, WindFeedforwardController
from flowdrone_app.core.frames import quat_from_euler, quat_to_rotmat
from flowdrone_app.core.observation import LAYOUTS, build_observation
from flowdrone_app.core.residual import ResidualSpec, compose, residual_from_action
from flowdrone_app.core.types import PositionSetpoint, VehicleState, WindEstimate
from flowdrone_app.models.policy import PolicyError, ResidualPolicy
from sim.build import drag_model

SP = PositionSetpoint(np.array([0.0, 0.0, 1.0]))


def _state(pos=(0.1, -0.2, 1.05), vel=(0.3, 0.0, 0.0), euler=(0.05, -0.02, 0.1), rate=(0.1, 0.2, -0.1)):
    return VehicleState(1.0, np.array(pos), np.array(vel), quat_from_euler(*euler), np.array(rate))


def _wind(valid=True, hist=None):
    h = np.tile([4.0, 1.0, 0.0], (5, 1)) if hist is None else hist
    return WindEstimate(
        1.0, h[0], np.zeros(3), valid, "sensor", "" if valid else "NaN on v3", history_enu_m_s=h
    )


def test_residual_scaling_and_clip():
    spec = ResidualSpec()
    rate, thrust = residual_from_action(np.array([100.0, -100.0, 0.0, 100.0]), spec)
    assert rate == pytest.approx([0.3, -0.3, 0.0]) and thrust == pytest.approx(1.0)
    out_rate, out_thrust = compose(np.array([1.0, -0.05, -2.0]), 17.0, rate, thrust, spec)
    assert out_rate == pytest.approx([0.1 + 0.3, -0.05 - 0.3, -0.1]) and out_thrust == pytest.approx(18.0)
    batch = compose(np.ones((7, 3)), np.ones(7), np.zeros((7, 3)), np.zeros(7), spec)
    assert batch[0].shape == (7, 3) and np.allclose(batch[0], 0.1)


def test_observation_layout_in_the_world_frame():
    st = _state()
    for name, layout in LAYOUTS.items():
        obs = build_observation(
            layout,
            st.pos_enu_m - SP.pos_enu_m,
            st.quat_enu_flu,
            st.vel_enu_m_s,
            st.rate_flu_rad_s,
            _wind().history_enu_m_s,
            (np.array([-0.5, 0.25, 1.5]), np.asarray(-0.2)) if layout.prior_inputs else None,
        )
        assert obs.shape == (layout.size,) and obs.dtype == np.float32, name
        raw = obs * layout.scales
        assert raw[:3] == pytest.approx([0.1, -0.2, 0.05], abs=1e-6)
        assert raw[3:6] == pytest.approx(st.euler_rad, abs=1e-6)
        assert raw[9:12] == pytest.approx(quat_to_rotmat(st.quat_enu_flu) @ st.rate_flu_rad_s, abs=1e-6)
        if layout.wind_axes:
            assert raw[12:17] == pytest.approx([4.0] * 5)
        if layout.wind_axes == 2:
            assert raw[17:22] == pytest.approx([1.0] * 5)
        if layout.prior_inputs:  # the prior's acceleration, then PX4's kappa - 1
            assert raw[22:26] == pytest.approx([-0.5, 0.25, 1.5, -0.2], abs=1e-6)
    sizes = [LAYOUTS[n].size for n in ("wind-unaware", "wind-aware-x", "wind-aware", "wind-aware-prior")]
    assert sizes == [12, 17, 22, 26]
    with pytest.raises(ValueError, match="prior"):
        build_observation(
            LAYOUTS["wind-aware-prior"],
            st.pos_enu_m,
            st.quat_enu_flu,
            st.vel_enu_m_s,
            st.rate_flu_rad_s,
            _wind().history_enu_m_s,
        )
    with pytest.raises(ValueError, match="needs the wind history"):
        build_observation(
            LAYOUTS["wind-aware"], np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), None
        )


def _random_policy(layout="wind-aware", seed=0, hidden=(16, 16)):
    rng = np.random.default_rng(seed)
    size = LAYOUTS[layout].size
    sizes = [size, *hidden, 4]
    weights = [
        (rng.normal(0, 0.3, (sizes[i + 1], sizes[i])), rng.normal(0, 0.1, sizes[i + 1])) for i in range(3)
    ]
    return ResidualPolicy(
        LAYOUTS[layout], weights, "tanh", rng.normal(0, 0.1, size), rng.uniform(0.5, 2, size)
    )


def test_saved_policy_gives_the_same_actions_and_checks_its_layout(tmp_path):
    pol = _random_policy()
    obs = np.random.default_rng(1).normal(size=(50, 22)).astype(np.float32)
    pol.save(tmp_path / "p", {"controller": "wind-aware"})
    loaded = ResidualPolicy.load(tmp_path / "p", expect_layout="wind-aware")
    assert np.array_equal(loaded.act(obs), pol.act(obs))
    with pytest.raises(PolicyError, match="needs 'wind-unaware'"):
        ResidualPolicy.load(tmp_path / "p", expect_layout="wind-unaware")
    card = json.loads((tmp_path / "p" / "card.json").read_text())
    card["layout"]["fields"][0][2] = 2.0  # trained with another scaling
    (tmp_path / "p" / "card.json").write_text(json.dumps(card))
    with pytest.raises(PolicyError, match="trained for another observation"):
        ResidualPolicy.load(tmp_path / "p")
    (tmp_path / "q").mkdir()
    with pytest.raises(PolicyError, match="does not exist"):
        ResidualPolicy.load(tmp_path / "q")
    (tmp_path / "q" / "card.json").write_text("not json")
    (tmp_path / "q" / "policy.npz").write_text("not npz")
    with pytest.raises(PolicyError, match="not a JSON model card"):
        ResidualPolicy.load(tmp_path / "q")


class _Broken:
    def __init__(self, layout, mode):
        self.layout, self.residual, self.mode = LAYOUTS[layout], ResidualSpec(), mode

    def act(self, obs):
        if self.mode == "raise":
            raise RuntimeError("boom")
        return np.full(4, math.nan)


@pytest.mark.parametrize("mode", ["raise", "nan"])
def test_a_failing_policy_falls_back_to_the_baseline_for_that_tick(cfg, mode):
    ctl = ResidualController("wind-aware", build_px4(cfg), _Broken("wind-aware", mode))
    out = ctl.step(_state(), SP, _wind(), 0.025)
    ref = build_px4(cfg).step(_state(), SP, 0.025)
    assert out.in_charge == "baseline" and "policy error" in out.fallback_reason
    assert np.allclose(out.command.rate_flu_rad_s, ref.rate_sp_flu_rad_s)  # PX4 unclipped
    assert out.command.thrust_n == pytest.approx(ref.thrust_n)


def test_invalid_wind_falls_back_to_wind_unaware_or_baseline(cfg):
    unaware = ResidualController("wind-unaware", build_px4(cfg), _random_policy("wind-unaware"))
    aware = ResidualController("wind-aware", build_px4(cfg), _random_policy("wind-aware"), fallback=unaware)
    out = aware.step(_state(), SP, _wind(valid=False), 0.025)
    assert out.in_charge == "wind-unaware" and "wind estimate invalid (NaN on v3)" in out.fallback_reason
    alone = ResidualController("wind-aware", build_px4(cfg), _random_policy("wind-aware"))
    assert alone.step(_state(), SP, _wind(valid=False), 0.025).in_charge == "baseline"
    ok = aware.step(_state(), SP, _wind(), 0.025)
    assert ok.in_charge == "wind-aware" and not ok.fallback_reason
    assert np.all(
        np.abs(
            ok.px4.rate_sp_flu_rad_s.clip(-0.1, 0.1) + ok.residual_rate_flu_rad_s - ok.command.rate_flu_rad_s
        )
        < 1e-12
    )


def test_feedforward_pushes_into_the_wind(cfg):
    ff = WindFeedforwardController(build_px4(cfg), drag_model(cfg.vehicle), cfg.vehicle.mass_kg, 2800.0)
    hover = VehicleState(0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    wind = WindEstimate(0.0, np.array([5.0, 0.0, 0.0]), np.zeros(3), True, "sensor")
    acc = ff.feedforward_acc(hover, wind.wind_enu_m_s)
    force = np.array(drag_model(cfg.vehicle).force_body_n((5.0, 0.0, 0.0), 2800.0))
    assert acc == pytest.approx(-force / cfg.vehicle.mass_kg)
    assert acc[0] < -0.5  # 5 m/s on the X500's drag (A 0.08 m^2, C_d 1.0, induced drag): ~0.8 m/s^2
    out = ff.step(hover, SP, wind, 0.025)
    # leans into the wind before any position error: PX4's acceleration setpoint is the feedforward
    assert out.px4.acc_sp_enu_m_s2[0] == pytest.approx(acc[0], abs=1e-9)
    off = ff.step(hover, SP, WindEstimate(0.0, np.zeros(3), np.zeros(3), False, "sensor", "stale"), 0.025)
    assert off.in_charge == "baseline" and "no feedforward" in off.fallback_reason


def test_every_controller_says_when_px4_refused_the_input(cfg):
    """A NaN in the state: PX4's port refuses it (NaN command -> the safety limits' level hover thrust),
    and each controller says so instead of a misleading policy error."""
    from flowdrone_app.config.builders import command_limits
    from flowdrone_app.flight_setup import build_controller
    from flowdrone_app.core.safety import limit_command

    bad = VehicleState(0.0, np.array([np.nan, 0.0, 1.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    sp = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
    wind = WindEstimate(0.0, np.zeros(3), np.zeros(3), True, "truth", history_enu_m_s=np.zeros((5, 3)))
    for name in ("baseline", "wind-unaware", "wind-aware", "wind-feedforward"):
        out = build_controller(name, cfg).step(bad, sp, wind, 0.025)
        assert out.fallback_reason.startswith("PX4 refused the input"), (name, out.fallback_reason)
        cmd, why = limit_command(out.command, command_limits(cfg))
        assert why == "non-finite command replaced" and np.all(cmd.rate_flu_rad_s == 0.0)
