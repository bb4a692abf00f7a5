"""The training scenario (paper Sec. IV-C), shared by the Gymnasium env and the batched trainer.

A 10 s hover at [0, 0, 1] m ENU (400 steps at 40 Hz), from a randomized initial state (position +-30 cm,
roll/pitch +-0.1 rad, yaw +-0.3 rad), in a randomized step-like gust (Low, Slope, High with a dip; the
authors' ranges: base 0-1 m/s, top 3-6 m/s, slope 5-10 m/s^2), optionally from any direction, with the
vehicle's drag randomized around the nominal model.

Reward: minus the distance to the target (the paper), minus ``yaw_weight_m_per_rad`` times the yaw error
and ``action_weight`` times the squared residual. The two extra terms are ours: with distance alone a
policy learned a constant yaw-rate residual that the clipped PX4 yaw loop (0.1 rad/s) cannot oppose; the
heading drifted 2 rad in a 30 s flight and the body-frame residual then pushed the wrong way.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from flowdrone_app.core.residual import ResidualSpec
from sim.wind import GustRanges, StepGust


@dataclass(frozen=True)
class Scenario:
    episode_s: float = 10.0
    target_enu_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    init_pos_m: float = 0.3
    init_roll_pitch_rad: float = 0.1
    init_yaw_rad: float = 0.3
    gust_start_s: tuple[float, float] = (1.0, 7.0)
    base_m_s: tuple[float, float] = (0.0, 1.0)
    top_m_s: tuple[float, float] = (3.0, 6.0)
    slope_m_s2: tuple[float, float] = (5.0, 10.0)
    dip_start_after_high_s: tuple[float, float] = (0.5, 3.0)
    dip_depth_m_s: tuple[float, float] = (0.5, 1.5)
    dip_duration_s: tuple[float, float] = (0.3, 1.0)
    turbulence_m_s: float | tuple[float, float] = 0.25  # a pair: each episode draws its own
    turbulence_time_s: float = 0.5
    random_direction: bool = True  # False: the paper's +X gusts only
    drag_scale: tuple[float, float] = (0.7, 1.3)  # +-30 % around the nominal drag model
    mass_scale: tuple[float, float] = (1.0, 1.0)  # the true mass / the controllers' (sim.mass_scale)
    thrust_scale: tuple[float, float] = (1.0, 1.0)  # the rotors' true thrust / nominal (sim.thrust_scale)
    prior: str = "none"  # the residual's model prior: "none" (PX4 alone) or core.wind_prior's name
    px4_rate_clip_rad_s: float = 0.1  # the PX4 rate setpoint's clip under the residual (ResidualSpec)
    max_distance_m: float = 3.0  # episode ends (terminated) beyond this
    wind_noise_m_s: float = 0.1  # white noise per 1 kHz wind sample: the sensor model's error
    # what the controllers read: EKF2's estimate (core.estimate_errors' model, its sizes drawn per episode
    # from this scale range), or "none": the truth
    estimate_errors: str = "ekf2"
    estimate_errors_scale: tuple[float, float] = (0.5, 1.5)
    yaw_weight_m_per_rad: float = 0.5
    action_weight: float = 0.01

    @property
    def residual_spec(self) -> ResidualSpec:
        """The residual's bounds this task trains with (the PX4 clip is the scenario's)."""
        return ResidualSpec(px4_rate_clip_rad_s=self.px4_rate_clip_rad_s)

    def as_dict(self) -> dict[str, object]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @property
    def gust_ranges(self) -> GustRanges:
        """The training gusts' ranges (gusts from any direction unless ``random_direction`` is off)."""
        return GustRanges(
            start_s=self.gust_start_s,
            base_m_s=self.base_m_s,
            top_m_s=self.top_m_s,
            slope_m_s2=self.slope_m_s2,
            direction_deg=(0.0, 360.0) if self.random_direction else 0.0,
            dip_depth_m_s=self.dip_depth_m_s,
            dip_duration_s=self.dip_duration_s,
            dip_start_after_high_s=self.dip_start_after_high_s,
            turbulence_m_s=self.turbulence_m_s,
            turbulence_time_s=self.turbulence_time_s,
        )

    def sample_gust(self, rng: np.random.Generator) -> StepGust:
        return StepGust.draw(rng, self.gust_ranges, self.episode_s + 1.0)

    def sample_initial(self, rng: np.random.Generator) -> tuple[np.ndarray, tuple[float, float, float]]:
        pos = np.array(self.target_enu_m) + rng.uniform(-self.init_pos_m, self.init_pos_m, 3)
        euler = (
            float(rng.uniform(-self.init_roll_pitch_rad, self.init_roll_pitch_rad)),
            float(rng.uniform(-self.init_roll_pitch_rad, self.init_roll_pitch_rad)),
            float(rng.uniform(-self.init_yaw_rad, self.init_yaw_rad)),
        )
        return pos, euler

    def sample_drag_scale(self, rng: np.random.Generator) -> float:
        lo, hi = self.drag_scale
        return float(rng.uniform(lo, hi)) if hi > lo else lo

    @property
    def n_steps(self) -> int:
        return round(self.episode_s * 40.0)


PAPER_X_ONLY = Scenario(random_direction=False)
# the shipped wind-aware policy's (docs/TRAINING.md): a residual over the model prior, trained on wider
# gusts, turbulence and airframes the controllers do not know, so that it is best outside the nominal too;
# the vehicle 35 % lighter to 35 % heavier than its model (issue 23's goals reach 30 % either way)
ROBUST = Scenario(
    top_m_s=(2.0, 8.0),
    turbulence_m_s=(0.0, 1.0),
    drag_scale=(0.6, 1.4),
    mass_scale=(0.65, 1.35),
    thrust_scale=(0.85, 1.15),
    prior="wind-model-observer",
    px4_rate_clip_rad_s=0.5,  # over the prior, PX4's rates carry the model's correction: clipped less
)


# the shipped wind-unaware policy's: the paper's residual over PX4 alone (its 0.1 rad/s clip, no prior),
# on the gusts, turbulence and airframes ROBUST had when it was trained (mass x0.75-1.25, thrust
# x0.85-1.1): trained on the nominal task only it flew away under a 20 % heavier vehicle and 1 m/s
# turbulence once the controllers read EKF2's estimate (docs/TRAINING.md)
ROBUST_UNAWARE = replace(
    ROBUST, prior="none", px4_rate_clip_rad_s=0.1, mass_scale=(0.75, 1.25), thrust_scale=(0.85, 1.1)
)


def hover_reward(
    distance_m: np.ndarray, yaw_rad: np.ndarray, action: np.ndarray, scenario: Scenario
) -> np.ndarray:
    """Per-step reward (one vehicle or a batch): distance, yaw error and residual effort."""
    yaw_err = np.abs((np.asarray(yaw_rad) + np.pi) % (2 * np.pi) - np.pi)
    effort = np.sum(np.square(action), axis=-1)
    return -distance_m - scenario.yaw_weight_m_per_rad * yaw_err - scenario.action_weight * effort
