"""The residual policy's observation: the one place its layout and scaling are defined.

Paper (Sec. IV-B): position, roll/pitch/yaw, linear and angular velocity, all in the world frame, and
for the wind-aware policy the filtered wind history (now and 4 earlier values, 5 ticks apart; the paper
uses only the world-X component). Positions are taken relative to the hover setpoint, so a policy is
not tied to [0, 0, 1] m. Each field is divided by its scale so that inputs are of order 1.

Layouts, by name (saved with each policy and checked on load):

* ``wind-unaware``: pos_err(3) euler(3) vel(3) rate_world(3)                  -> 12 inputs
* ``wind-aware-x``: the above + wind_x history(5), the paper's +X-only policy  -> 17 inputs
* ``wind-aware``:   the above + wind_x and wind_y history(5 + 5), any direction -> 22 inputs
* ``wind-aware-prior``: the above + what the model prior it flies over knows -> 26 inputs: the
  acceleration the prior added to PX4's setpoint on the previous tick (the measured wind's drag and the
  observer's estimate of what that misses, 3) and the thrust effectiveness PX4's hover-thrust estimate
  implies, less 1 (``Px4Controller.kappa - 1``: a heavier vehicle or weaker propulsion is negative, 1).
  With them a policy can tell a heavier vehicle from a stronger wind.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.frames import body_to_world_batch

BASE_FIELDS: tuple[tuple[str, int, float], ...] = (
    ("pos_err_enu_m", 3, 1.0),
    ("euler_rad", 3, 0.5),
    ("vel_enu_m_s", 3, 2.0),
    ("rate_enu_rad_s", 3, 2.0),
)
WIND_SCALE_M_S = 5.0
PRIOR_FIELDS: tuple[tuple[str, int, float], ...] = (
    ("prior_accel_enu_m_s2", 3, 2.0),
    ("kappa_err", 1, 0.25),
)


@dataclass(frozen=True)
class ObservationLayout:
    name: str
    fields: tuple[tuple[str, int, float], ...]

    @property
    def size(self) -> int:
        return sum(n for _, n, _ in self.fields)

    @property
    def wind_axes(self) -> int:
        """0 (wind-unaware), 1 (world x only) or 2 (world x and y)."""
        return sum(1 for name, _, _ in self.fields if name.startswith("wind_"))

    @property
    def prior_inputs(self) -> bool:
        """Whether the layout observes the model prior's state (``wind-aware-prior``)."""
        return any(name == "prior_accel_enu_m_s2" for name, _, _ in self.fields)

    @property
    def scales(self) -> np.ndarray:
        return np.concatenate([np.full(n, s) for _, n, s in self.fields])

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "fields": [[f, n, s] for f, n, s in self.fields], "size": self.size}


LAYOUTS = {
    "wind-unaware": ObservationLayout("wind-unaware", BASE_FIELDS),
    "wind-aware-x": ObservationLayout(
        "wind-aware-x", (*BASE_FIELDS, ("wind_x_hist_enu_m_s", 5, WIND_SCALE_M_S))
    ),
    "wind-aware": ObservationLayout(
        "wind-aware",
        (
            *BASE_FIELDS,
            ("wind_x_hist_enu_m_s", 5, WIND_SCALE_M_S),
            ("wind_y_hist_enu_m_s", 5, WIND_SCALE_M_S),
        ),
    ),
    "wind-aware-prior": ObservationLayout(
        "wind-aware-prior",
        (
            *BASE_FIELDS,
            ("wind_x_hist_enu_m_s", 5, WIND_SCALE_M_S),
            ("wind_y_hist_enu_m_s", 5, WIND_SCALE_M_S),
            *PRIOR_FIELDS,
        ),
    ),
}


def euler_from_quat_batch(q: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (..., 3) of quaternions (..., 4), scalar first (intrinsic Z-Y-X)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def build_observation(
    layout: ObservationLayout,
    pos_err_enu_m: np.ndarray,
    quat_enu_flu: np.ndarray,
    vel_enu_m_s: np.ndarray,
    rate_flu_rad_s: np.ndarray,
    wind_hist_enu_m_s: np.ndarray | None,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Observation (..., layout.size), float32, from quaternions and body rates (the training envs' form).
    ``wind_hist_enu_m_s`` is (..., 5, 3), newest first; ``prior``: (the prior's acceleration (..., 3),
    kappa - 1 (...,)) for a layout that observes it."""
    return assemble_observation(
        layout,
        pos_err_enu_m,
        euler_from_quat_batch(quat_enu_flu),
        vel_enu_m_s,
        body_to_world_batch(quat_enu_flu, rate_flu_rad_s),
        wind_hist_enu_m_s,
        prior,
    )


def assemble_observation(
    layout: ObservationLayout,
    pos_err_enu_m: np.ndarray,
    euler_rad: np.ndarray,
    vel_enu_m_s: np.ndarray,
    rate_enu_rad_s: np.ndarray,
    wind_hist_enu_m_s: np.ndarray | None,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Observation (..., layout.size), float32, from the derived values (a flight's ``Kinematics``)."""
    parts = [pos_err_enu_m, euler_rad, vel_enu_m_s, rate_enu_rad_s]
    if layout.wind_axes:
        if wind_hist_enu_m_s is None:
            raise ValueError(f"layout {layout.name!r} needs the wind history")
        parts.append(wind_hist_enu_m_s[..., 0])
        if layout.wind_axes == 2:
            parts.append(wind_hist_enu_m_s[..., 1])
    if layout.prior_inputs:
        if prior is None:
            raise ValueError(f"layout {layout.name!r} needs the model prior's acceleration and kappa")
        acc, kappa_err = prior
        parts.append(np.asarray(acc, dtype=float))
        parts.append(np.asarray(kappa_err, dtype=float)[..., None])
    obs = np.concatenate(parts, axis=-1) / layout.scales
    return obs.astype(np.float32)
