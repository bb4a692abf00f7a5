"""The real-time vehicle's wind: the mission's gust, keyed to the moment the controller takes over.

In the wind tunnel the operator's fans are keyed to the controller under test taking over, in hover
(the paper, Sec. V-A), and the app's mission time 0 is its offboard start. So the simulated vehicle's
wind time 0 is the moment it first enters OFFBOARD: calm before, ``profile(t - t_key)`` after, where
``t`` is the vehicle's time since boot. Later OFFBOARD entries do not re-key it.
"""

from __future__ import annotations

import numpy as np

from sim.wind import WindProfile


class KeyedWind:
    """A ``WindProfile`` in vehicle time: zero until :meth:`key` is called, the profile from then on."""

    def __init__(self, profile: WindProfile) -> None:
        self.profile = profile
        self.key_s: float | None = None

    def key(self, t_s: float) -> bool:
        """Start the wind at vehicle time ``t_s`` (the first call only); whether this call keyed it."""
        if self.key_s is not None:
            return False
        self.key_s = float(t_s)
        return True

    def velocity_enu_m_s(self, t_s: float) -> np.ndarray:
        if self.key_s is None or t_s < self.key_s:
            return np.zeros(3)
        return self.profile.velocity_enu_m_s(t_s - self.key_s)

    def velocity_xyz(self, t_s: float) -> tuple[float, float, float]:
        if self.key_s is None or t_s < self.key_s:
            return (0.0, 0.0, 0.0)
        return self.profile.velocity_xyz(t_s - self.key_s)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        out = np.zeros((len(t), 3))
        if self.key_s is not None:
            blowing = t >= self.key_s
            if blowing.any():
                out[blowing] = self.profile.velocities_enu_m_s(t[blowing] - self.key_s)
        return out
