"""The training environment: ``HoverGustEnv``'s task for N vehicles at once, on the batched twins.

The same scenario (``sim.scenario``), observation layout (``core.observation``), residual composition
(``core.residual``) and wind filter as the Gymnasium env and as flight, with the single-vehicle physics
and PX4 controller replaced by their batched twins (``*_batched`` beside each, equal to them to ~1e-15 in
``tests/test_batched.py``). Episodes that end are reset in place (auto-reset); ``step`` returns their
final observation for bootstrapping truncated episodes.

The wind a wind-aware policy sees is the simulated wind at the MAST's 1 kHz (25 samples per tick) plus
``Scenario.wind_noise_m_s`` of white noise per sample (the sensor model's error), through the paper's
0.1 s rolling maximum (exactly ``core.wind_filter.RollingWindFilter``: the 100-sample window is the last
four ticks) and the 5-values-5-ticks-apart history.

The controllers (the policy, the prior, PX4's position and attitude loops) read the state through the
scenario's estimate model (``core.estimate_errors``; EKF2's errors through PX4 by default, their sizes
drawn per episode from ``Scenario.estimate_errors_scale``); the reward and the episode's end are the
truth's, as the flight's metric is (the reward's distance less the estimate's own position error, which
no action changes: ``_reward_distance``).
"""

from __future__ import annotations


import numpy as np

from flowdrone_app.config import FlowdroneConfig, load_config
from flowdrone_app.config.builders import build_batched_prior, build_batched_px4
from flowdrone_app.core.px4_units import px4_rate_thrust_rows
from flowdrone_app.core.estimate_errors import BatchedEstimateErrors, estimate_model
from flowdrone_app.core.frames import quat_from_euler_batch
from flowdrone_app.core.observation import LAYOUTS, build_observation
from flowdrone_app.core.residual import ResidualSpec, compose, scale_residual
from sim.quadrotor_batched import build_batched_quadrotor
from sim.wind import BatchedGusts
from sim.scenario import Scenario, hover_reward

SAMPLES_PER_TICK = 25
WINDOW_TICKS = 4  # 100 samples = 0.1 s
HISTORY_TICKS = 21  # now and 4 earlier values, 5 ticks apart


class BatchedHoverEnv:
    def __init__(
        self,
        layout: str,
        n_envs: int,
        seed: int,
        scenario: Scenario | None = None,
        cfg: FlowdroneConfig | None = None,
        residual: ResidualSpec | None = None,
    ) -> None:
        self.cfg = cfg or load_config()
        self.layout = LAYOUTS[layout]
        self.scenario = sc = scenario or Scenario()
        self.residual = residual or sc.residual_spec
        self.n_envs = n = n_envs
        self.obs_size = self.layout.size
        self.rng = np.random.default_rng(seed)
        self.sim = build_batched_quadrotor(self.cfg, n)
        self.px4 = build_batched_px4(self.cfg, n)
        self.gusts = BatchedGusts(n)
        self.ranges = sc.gust_ranges
        self.target = np.array(sc.target_enu_m)
        self.dt_s = 1.0 / self.cfg.sim.control_rate_hz
        self.steps_per_tick = self.cfg.sim.physics_steps_per_tick
        self.norm_per_n = self.cfg.vehicle.thrust_n_to_norm(1.0)
        self.prior = build_batched_prior(self.cfg, n) if sc.prior != "none" else None
        self._last_thrust_n = np.full(n, self.px4._nominal_hover_thrust_n)
        self._prior_acc = np.zeros((n, 3))  # the prior's acceleration of the last tick (observed by some)
        if self.layout.prior_inputs and self.prior is None:
            raise ValueError(f"layout {layout!r} observes the model prior: the scenario must fly one")
        self.k = np.zeros(n, dtype=int)
        self._tick_max = np.zeros((n, WINDOW_TICKS))  # per-tick max horizontal speed
        self._tick_mean = np.zeros((n, WINDOW_TICKS, 3))  # per-tick mean wind vector
        self._hist = np.zeros((n, HISTORY_TICKS, 3))  # filtered wind, newest last
        # what the controllers read (the reward and the episode's end are the truth's)
        self.errors = BatchedEstimateErrors(estimate_model(sc.estimate_errors), n, self.dt_s)
        self._est: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None

    # --- episodes -------------------------------------------------------------------------------
    def _reset_envs(self, mask: np.ndarray) -> None:
        m = int(mask.sum())
        if m == 0:
            return
        sc, rng = self.scenario, self.rng
        lo, hi = sc.drag_scale
        self.sim.set_scales(mask, drag_scale=rng.uniform(lo, hi, m) if hi > lo else np.full(m, lo))
        for name in ("mass_scale", "thrust_scale"):  # no draw for a fixed (1, 1): old runs replay alike
            lo, hi = getattr(sc, name)
            if hi > lo or lo != 1.0:
                self.sim.set_scales(mask, **{name: rng.uniform(lo, hi, m) if hi > lo else np.full(m, lo)})
        pos = self.target + rng.uniform(-sc.init_pos_m, sc.init_pos_m, (m, 3))
        rp = sc.init_roll_pitch_rad
        quat = quat_from_euler_batch(
            rng.uniform(-rp, rp, m),
            rng.uniform(-rp, rp, m),
            rng.uniform(-sc.init_yaw_rad, sc.init_yaw_rad, m),
        )
        self.sim.reset(mask, pos_enu_m=pos, quat_enu_flu=quat)
        self.px4.reset(mask)
        self._last_thrust_n[mask] = self.px4._nominal_hover_thrust_n
        self._prior_acc[mask] = 0.0
        if self.prior is not None:
            self.prior.reset(mask)
        self.gusts.resample(mask, rng, self.ranges)
        self.k[mask] = 0
        self._fill_wind(mask)
        if not self.errors.off:
            lo, hi = sc.estimate_errors_scale
            self.errors.reset(mask, rng, rng.uniform(lo, hi, m) if hi > lo else np.full(m, lo))
        self._estimate(mask)

    def _estimate(self, mask: np.ndarray | None = None) -> None:
        """This tick's estimate (of the vehicles in ``mask`` only: just reset) from the true state."""
        sim = self.sim
        truth = (sim.pos_enu_m, sim.vel_enu_m_s, sim.quat_enu_flu, sim.rate_flu_rad_s)
        if self.errors.off:
            self._est = truth
            return
        if mask is None or self._est is None or mask.all():
            self._est = self.errors.apply(*truth, self.rng)
            return
        parts = self.errors.apply(*truth, self.rng, mask=mask)
        for whole, part in zip(self._est, parts, strict=True):
            whole[mask] = part

    def _wind_samples(self, t0: np.ndarray) -> np.ndarray:
        """Wind samples (N, 25, 3) at the 1 kHz instants after ``t0`` (N,), with the sensor's noise."""
        out = np.stack(
            [self.gusts.velocities_enu_m_s(t0 + (j + 1) / 1000.0) for j in range(SAMPLES_PER_TICK)], axis=1
        )
        if self.scenario.wind_noise_m_s > 0:
            out[..., :2] += self.rng.normal(0.0, self.scenario.wind_noise_m_s, out[..., :2].shape)
        return out

    def _push_wind(self, samples: np.ndarray, mask: np.ndarray | None = None) -> None:
        sl = slice(None) if mask is None else mask
        self._tick_max[sl] = np.roll(self._tick_max[sl], -1, axis=1)
        self._tick_mean[sl] = np.roll(self._tick_mean[sl], -1, axis=1)
        self._tick_max[sl, -1] = np.hypot(samples[..., 0], samples[..., 1]).max(axis=1)
        self._tick_mean[sl, -1] = samples.mean(axis=1)
        mean = self._tick_mean[sl].mean(axis=1)
        top = self._tick_max[sl].max(axis=1)
        m = np.hypot(mean[:, 0], mean[:, 1])
        safe = np.where(m > 1e-9, m, 1.0)
        filtered = np.stack(
            [top * mean[:, 0] / safe * (m > 1e-9), top * mean[:, 1] / safe * (m > 1e-9), mean[:, 2]], -1
        )
        self._hist[sl] = np.roll(self._hist[sl], -1, axis=1)
        self._hist[sl, -1] = filtered

    def _fill_wind(self, mask: np.ndarray) -> None:
        """After a reset: the filter and history as if the current wind had always blown (nothing of the
        previous episode may leak into the new one)."""
        w = self.gusts.velocities_enu_m_s(self.sim.t_s.copy())[mask]
        self._tick_max[mask] = np.hypot(w[:, 0], w[:, 1])[:, None]
        self._tick_mean[mask] = w[:, None, :]
        self._hist[mask] = w[:, None, :]

    def _reward_distance(self, true_dist: np.ndarray) -> np.ndarray:
        """The distance the reward counts: the truth's, less the estimate's own position error (offset
        and wander), which no action changes. EKF2's height is off by ~13 cm per flight and wanders by
        8 cm, several times the few centimetres a policy can win horizontally: in the reward it only
        drowns the advantage. Where nothing is modelled it is the true distance."""
        if self.errors.off:
            return true_dist
        return np.linalg.norm(self.sim.pos_enu_m + self.errors.position_error_m - self.target, axis=1)

    def observe(self) -> np.ndarray:
        hist = self._hist[:, ::-5][:, :5] if self.layout.wind_axes else None  # newest first, 5 apart
        assert self._est is not None
        pos, vel, quat, rate = self._est
        prior = (self._prior_acc, self.px4.kappa - 1.0) if self.layout.prior_inputs else None
        return build_observation(self.layout, pos - self.target, quat, vel, rate, hist, prior)

    def reset(self) -> np.ndarray:
        self._reset_envs(np.ones(self.n_envs, dtype=bool))
        return self.observe()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        a = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        sim = self.sim
        assert self._est is not None
        est_pos, est_vel, est_quat, _est_rate = self._est
        acc_ff = None
        if self.prior is not None:  # ResidualController with a prior: the wind filter's newest value
            acc_ff = self.prior.step(
                est_quat, est_vel, self._hist[:, -1], self._last_thrust_n, self.px4.kappa
            )
            self._prior_acc = acc_ff
        out = self.px4.step(
            est_pos,
            est_vel,
            est_quat,
            self.target,
            0.0,
            self.dt_s,
            acc_ff_enu_m_s2=acc_ff,
            thrust_sent_n=self._last_thrust_n,
        )
        rate, thrust = compose(
            out.rate_sp_flu_rad_s, out.thrust_n, *scale_residual(a, self.residual), self.residual
        )
        self._last_thrust_n = np.asarray(thrust, dtype=float)
        sim.set_command(*px4_rate_thrust_rows(rate, thrust, self.norm_per_n))
        t0 = sim.t_s.copy()
        sim.step(self.steps_per_tick, wind_fn=self.gusts.velocities_enu_m_s)
        self.gusts.advance_turbulence(self.dt_s, self.rng)
        self._push_wind(self._wind_samples(t0))
        self.k += 1
        self._estimate()
        dist = np.linalg.norm(sim.pos_enu_m - self.target, axis=1)
        self.last_distance_m = dist  # before any auto-reset
        terminated = (dist > self.scenario.max_distance_m) | sim.crashed
        truncated = (self.k >= self.scenario.n_steps) & ~terminated
        q = sim.quat_enu_flu
        yaw = np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))
        reward = hover_reward(self._reward_distance(dist), yaw, a, self.scenario)
        obs = self.observe()
        done = terminated | truncated
        final_obs = obs.copy()
        if done.any():
            self._reset_envs(done)
            obs = self.observe()
        return obs, reward, terminated, truncated, final_obs

    def evaluate_policy(self, act, episodes_seed: int = 12345) -> dict[str, float]:  # type: ignore[no-untyped-def]
        """One deterministic episode per env from a fixed seed.

        ``eval_mean_dist_m``: mean distance to the target over the episode; ``eval_gust_max_m``: mean over
        envs of the largest distance after the gust starts (the initial offset excluded): the training
        analogue of the paper's maximum error.
        """
        saved = self.rng
        self.rng = np.random.default_rng(episodes_seed)
        obs = self.reset()
        start = self.gusts.start_s.copy()
        total = np.zeros(self.n_envs)
        alive = np.ones(self.n_envs, dtype=bool)
        gust_max = np.zeros(self.n_envs)
        for k in range(self.scenario.n_steps):
            obs, _rew, term, trunc, _ = self.step(np.tanh(act(obs)))
            dist = self.last_distance_m
            total += np.where(alive, dist, 0.0)
            in_gust = alive & ((k + 1) * self.dt_s >= start)
            gust_max = np.where(in_gust, np.maximum(gust_max, dist), gust_max)
            gust_max = np.where(alive & term, self.scenario.max_distance_m, gust_max)
            alive &= ~(term | trunc)
            if not alive.any():
                break
        self.rng = saved
        self.reset()
        return {
            "eval_mean_dist_m": float(total.mean() / self.scenario.n_steps),
            "eval_gust_max_m": float(gust_max.mean()),
        }
