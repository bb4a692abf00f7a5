"""A Gymnasium environment for the residual policies: one pybullet vehicle, the flight code itself.

The same ``QuadrotorSim`` (physics, PX4 onboard rate loop and mixer), the same ``Px4Controller``, the
same residual composition (``flowdrone_app.core.residual``), wind filter (``core.wind_filter``) and
observation layout (``core.observation``) that ``flowdrone fly`` uses. The wind fed to a wind-aware
policy is the simulated wind (the paper treats the sensor as perfect in training), sampled at 1 kHz and
filtered by the paper's 0.1 s rolling maximum. The controllers read the state through the scenario's
estimate model (``core.estimate_errors``: EKF2's errors by default); reward and termination are the truth's.

Action: the squashed residual in [-1, 1]^4 (rates x, y, z FLU, thrust), scaled to +-0.3 rad/s and +-1 N.
This env serves checks and evaluation; training uses ``sim.batched_env`` (the same model, vectorized).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from flowdrone_app.config.builders import build_px4
from flowdrone_app.config import FlowdroneConfig, load_config
from flowdrone_app.core.estimate_errors import EstimateErrors, estimate_model
from flowdrone_app.core.px4_units import px4_rate_thrust
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.observation import LAYOUTS, build_observation
from flowdrone_app.core.residual import ResidualSpec, compose, scale_residual
from flowdrone_app.core.types import PositionSetpoint
from flowdrone_app.core.wind_filter import RollingWindFilter, WindHistory
from flowdrone_app.backends.daq import samples_between
from sim.build import build_quadrotor, drag_model
from sim.px4_onboard import OnboardCommand
from sim.scenario import Scenario, hover_reward


class HoverGustEnv(gym.Env):
    metadata: ClassVar[dict[str, list[str]]] = {"render_modes": []}

    def __init__(
        self,
        layout: str = "wind-aware",
        scenario: Scenario | None = None,
        cfg: FlowdroneConfig | None = None,
        residual: ResidualSpec | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg or load_config()
        self.layout = LAYOUTS[layout]
        if self.layout.prior_inputs:
            raise ValueError(f"layout {layout!r} observes the model prior, which this env does not fly")
        self.scenario = scenario or Scenario()
        self.residual = residual or self.scenario.residual_spec
        self.observation_space = gym.spaces.Box(-100.0, 100.0, (self.layout.size,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self._nominal_drag = drag_model(self.cfg.vehicle)
        self._sim = build_quadrotor(self.cfg)
        self._px4 = build_px4(self.cfg)
        self._sp = PositionSetpoint(np.array(self.scenario.target_enu_m))
        self._norm_per_n = self.cfg.vehicle.thrust_n_to_norm(1.0)
        self._steps_per_tick = self.cfg.sim.physics_steps_per_tick
        self._dt = 1.0 / self.cfg.sim.control_rate_hz

    def close(self) -> None:
        self._sim.close()

    def _observe(self) -> np.ndarray:
        st = self._est
        hist = self._history.values() if self.layout.wind_axes else None
        return build_observation(
            self.layout,
            st.pos_enu_m - self._sp.pos_enu_m,
            st.quat_enu_flu,
            st.vel_enu_m_s,
            st.rate_flu_rad_s,
            hist,
        )

    def _update_wind(self, t_prev: float, t_now: float) -> None:
        ts = samples_between(t_prev, t_now) if t_now > t_prev else np.array([t_now])
        self._filter.push(self._gust.velocities_enu_m_s(ts))
        self._history.push(self._filter.value())

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        self._gust = self.scenario.sample_gust(rng)
        scale = self.scenario.sample_drag_scale(rng)
        self.drag_scale = scale
        self._sim.drag = self._nominal_drag.scaled(scale)
        self._sim.wind = self._gust
        pos, euler = self.scenario.sample_initial(rng)
        self._sim.reset(pos_enu_m=pos, quat_enu_flu=quat_from_euler(*euler))
        self._px4.reset()
        self._last_thrust_n: float | None = None  # the PX4 port's own, until a residual was sent
        self._filter = RollingWindFilter(100)
        self._history = WindHistory(5, 5)
        self._update_wind(0.0, 0.0)
        spec = estimate_model(self.scenario.estimate_errors)
        if not spec.is_none:
            spec = spec.scaled(float(rng.uniform(*self.scenario.estimate_errors_scale)))
        self._errors = EstimateErrors(spec, self._dt, rng)
        self._est = self._errors.estimate(self._sim.state())
        self._k = 0
        return self._observe(), {"gust": self._gust, "drag_scale": scale}

    def step(self, action: np.ndarray):
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        out = self._px4.step(self._est, self._sp, self._dt, self._last_thrust_n)
        rate, thrust = compose(
            out.rate_sp_flu_rad_s, out.thrust_n, *scale_residual(a, self.residual), self.residual
        )
        self._last_thrust_n = float(thrust)
        self._sim.set_command(OnboardCommand(*px4_rate_thrust(rate, float(thrust), self._norm_per_n)))
        t_prev = self._sim.t_s
        self._sim.step(self._steps_per_tick)
        self._update_wind(t_prev, self._sim.t_s)
        self._k += 1
        st = self._sim.state()
        pos = st.pos_enu_m
        dist = float(np.linalg.norm(pos - self._sp.pos_enu_m))
        terminated = bool(dist > self.scenario.max_distance_m or pos[2] < 0.05)
        truncated = self._k >= self.scenario.n_steps
        self._est = self._errors.estimate(st)
        # the reward's distance less the estimate's own position error (as the batched env's)
        seen = st.pos_enu_m + self._errors.position_error_m
        reward_dist = dist if self._errors.off else float(np.linalg.norm(seen - self._sp.pos_enu_m))
        reward = float(hover_reward(np.array(reward_dist), np.array(st.euler_rad[2]), a, self.scenario))
        return self._observe(), reward, terminated, truncated, {"distance_m": dist}
