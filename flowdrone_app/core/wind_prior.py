"""The wind-aware controller's model prior: the measured wind's drag fed forward, and a disturbance
observer on what that model misses.

``acc_ff = -F_drag(R^T (w_est - v)) / m - e``: the feedforward acts on the tick the wind is measured (no
lag) with the nominal drag model (``core.aero``), the rotor-speed sum taken at hover; the observer
(``core.disturbance_observer``), told the drag the model predicted, estimates ``e``, the external
acceleration the model did not predict (its drag error, turbulence it smoothed away), per true kilogram
(the thrust effectiveness ``kappa``, the vehicle's mass or thrust off nominal, is PX4's hover-thrust
estimate's: ``Px4Controller.kappa``).
An unusable wind estimate drops the feedforward and the observer then sees, and cancels, the whole
disturbance: the wind sensor's failure leaves a disturbance observer, not the bare PX4 baseline.

Pure: one instance per flight; ``BatchedWindModelPrior`` (``wind_prior_batched.py``) is its twin for
training, held equal by ``tests/test_wind_prior.py``.
"""

from __future__ import annotations

import numpy as np

from flowdrone_app.core.aero import DragModel
from flowdrone_app.core.disturbance_observer import DisturbanceObserver
from flowdrone_app.core.types import VehicleState

PRIOR_NAME = "wind-model-observer"  # what a policy card's ``prior`` names


def drag_feedforward(
    state: VehicleState,
    wind_enu_m_s: np.ndarray,
    drag: DragModel,
    mass_kg: float,
    rotor_speed_sum_rad_s: float,
) -> np.ndarray:
    """``-F_drag(R^T (w - v)) / m`` (m/s^2, ENU): what cancels the drag model's force for this wind."""
    r = state.kinematics.rotmat
    air_body = r.T @ (wind_enu_m_s - state.vel_enu_m_s)
    force_body = np.array(drag.force_body_n(air_body.tolist(), rotor_speed_sum_rad_s))
    return -(r @ force_body) / mass_kg


class WindModelPrior:
    def __init__(
        self, drag: DragModel, mass_kg: float, rotor_speed_sum_rad_s: float, observer: DisturbanceObserver
    ) -> None:
        self.drag = drag
        self.mass_kg = mass_kg
        self.rotor_speed_sum_rad_s = rotor_speed_sum_rad_s
        self.observer = observer
        self.reset()

    def reset(self) -> None:
        self.observer.reset()
        self._last_ff = (0.0, 0.0, 0.0)

    def step(
        self, state: VehicleState, wind_enu_m_s: np.ndarray | None, thrust_sent_n: float, kappa: float
    ) -> np.ndarray:
        """This tick's prior: the acceleration (m/s^2, ENU) to add to PX4's setpoint. ``wind_enu_m_s``:
        the measured wind, None when it is not usable; ``thrust_sent_n``: the collective thrust sent on the
        previous tick; ``kappa``: the thrust effectiveness of PX4's hover thrust (``Px4Controller.kappa``)."""
        last = self._last_ff
        self.observer.update(state, thrust_sent_n, (-last[0], -last[1], -last[2]), kappa)
        ff = (
            np.zeros(3)
            if wind_enu_m_s is None
            else drag_feedforward(state, wind_enu_m_s, self.drag, self.mass_kg, self.rotor_speed_sum_rad_s)
        )
        self._last_ff = (float(ff[0]), float(ff[1]), float(ff[2]))
        return ff + self.observer.feedforward()
