"""Flight controllers: what turns (state, setpoint, wind) into a rate+thrust command each tick.

``BaselineController`` is PX4 alone (the paper's "baseline"); ``ResidualController`` adds a learned
residual (``wind-aware``, ``wind-unaware``); ``WindFeedforwardController`` feeds the measured wind's
expected drag forward. All share one interface, so the runtime never knows which one flies.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from flowdrone_app.core.aero import DragModel
from flowdrone_app.core.frames import quat_to_rotmat
from flowdrone_app.core.observation import ObservationLayout, build_observation
from flowdrone_app.core.px4_control import Px4Controller, Px4Output
from flowdrone_app.core.residual import ResidualSpec, compose, residual_from_action
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate


@dataclass(frozen=True, slots=True)
class ControlOutput:
    command: RateThrustCommand
    px4: Px4Output
    residual_rate_flu_rad_s: np.ndarray
    residual_thrust_n: float
    in_charge: str  # the controller that actually produced this tick's command
    fallback_reason: str = ""


class FlightController(Protocol):
    name: str

    def reset(self) -> None: ...

    def hand_back(self, reason: str) -> None:
        """Give control to the PX4 baseline for the rest of the flight (the flight envelope was left);
        the baseline itself has no one to hand back to and ignores it."""

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput: ...


class BaselineController:
    """PX4 position + attitude control, unclipped, with no residual."""

    name = "baseline"

    def __init__(self, px4: Px4Controller) -> None:
        self.px4 = px4

    def reset(self) -> None:
        self.px4.reset()

    def hand_back(self, reason: str) -> None:
        return None

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        out = self.px4.step(state, setpoint, dt_s)
        return ControlOutput(
            command=RateThrustCommand(out.rate_sp_flu_rad_s, out.thrust_n),
            px4=out,
            residual_rate_flu_rad_s=np.zeros(3),
            residual_thrust_n=0.0,
            in_charge=self.name,
        )


class Policy(Protocol):
    """What a residual controller needs of a policy (``flowdrone_app.models.policy.ResidualPolicy``)."""

    layout: ObservationLayout
    residual: ResidualSpec

    def act(self, obs: np.ndarray) -> np.ndarray: ...


def policy_observation(policy: Policy, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate):
    return build_observation(
        policy.layout,
        state.pos_enu_m - setpoint.pos_enu_m,
        state.quat_enu_flu,
        state.vel_enu_m_s,
        state.rate_flu_rad_s,
        wind.history_enu_m_s,
    )


class ResidualController:
    """PX4 (rate setpoint clipped) plus a learned residual: ``wind-aware`` or ``wind-unaware``.

    Falls back for the tick, and says why in ``fallback_reason``: to ``fallback`` (e.g. the wind-unaware
    policy) or to the unclipped PX4 baseline when the wind estimate is invalid for a wind-aware policy,
    and to the baseline when the policy raises or returns non-finite values. After :meth:`hand_back`
    (the flight envelope was left) the unclipped PX4 baseline flies the rest of the flight. PX4's
    integrators run every tick whoever is in charge, so the handover has no bump.
    """

    def __init__(
        self, name: str, px4: Px4Controller, policy: Policy, fallback: ResidualController | None = None
    ):
        self.name = name
        self.px4 = px4
        self.policy = policy
        self.fallback = fallback
        self.handed_back = ""

    def reset(self) -> None:
        self.px4.reset()
        self.handed_back = ""

    def hand_back(self, reason: str) -> None:
        if not self.handed_back:
            self.handed_back = f"flight envelope left ({reason}): baseline in charge"

    def _baseline(self, out: Px4Output, reason: str) -> ControlOutput:
        return ControlOutput(
            RateThrustCommand(out.rate_sp_flu_rad_s, out.thrust_n), out, np.zeros(3), 0.0, "baseline", reason
        )

    def _with_residual(self, policy: Policy, name: str, obs: np.ndarray, out: Px4Output, reason: str):
        action = policy.act(obs)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"non-finite action {action}")
        res_rate, res_thrust = residual_from_action(action, policy.residual)
        rate, thrust = compose(
            out.rate_sp_flu_rad_s, out.thrust_n, res_rate, float(res_thrust), policy.residual
        )
        return ControlOutput(
            RateThrustCommand(rate, float(thrust)), out, res_rate, float(res_thrust), name, reason
        )

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        out = self.px4.step(state, setpoint, dt_s)
        if self.handed_back:
            return self._baseline(out, self.handed_back)
        policy, name, reason = self.policy, self.name, ""
        if self.policy.layout.wind_axes and (not wind.valid or wind.history_enu_m_s is None):
            reason = f"wind estimate invalid ({wind.reason or 'no estimate'})"
            if self.fallback is None:
                return self._baseline(out, reason)
            policy, name = self.fallback.policy, self.fallback.name
        try:
            return self._with_residual(
                policy, name, policy_observation(policy, state, setpoint, wind), out, reason
            )
        except Exception as exc:  # a policy that errs must never take the vehicle down
            return self._baseline(out, f"policy error: {type(exc).__name__}: {exc}")


class WindFeedforwardController:
    """PX4 with the expected drag of the measured wind fed forward into its acceleration setpoint.

    No learning: ``acc_ff = -F_drag(R^T (w_est - v)) / m`` with the nominal drag model, the rotor-speed
    sum taken at hover (the companion computer does not see the rotor speeds). Invalid wind: no
    feedforward (the baseline), with the reason.
    """

    name = "wind-feedforward"

    def __init__(
        self, px4: Px4Controller, drag: DragModel, mass_kg: float, rotor_speed_sum_rad_s: float
    ) -> None:
        self.px4 = px4
        self.drag = drag
        self.mass_kg = mass_kg
        self.rotor_speed_sum_rad_s = rotor_speed_sum_rad_s
        self.handed_back = ""

    def reset(self) -> None:
        self.px4.reset()
        self.handed_back = ""

    def hand_back(self, reason: str) -> None:
        if not self.handed_back:
            self.handed_back = f"flight envelope left ({reason}): baseline in charge, no feedforward"

    def feedforward_acc(self, state: VehicleState, wind_enu_m_s: np.ndarray) -> np.ndarray:
        r = quat_to_rotmat(state.quat_enu_flu)
        air_body = r.T @ (wind_enu_m_s - state.vel_enu_m_s)
        force_body = np.array(self.drag.force_body_n(air_body.tolist(), self.rotor_speed_sum_rad_s))
        return -(r @ force_body) / self.mass_kg

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        reason = ""
        if self.handed_back:
            sp, reason = setpoint, self.handed_back
        elif wind.valid:
            sp = replace(
                setpoint,
                acc_ff_enu_m_s2=setpoint.acc_ff_enu_m_s2 + self.feedforward_acc(state, wind.wind_enu_m_s),
            )
        else:
            sp, reason = setpoint, f"wind estimate invalid ({wind.reason or 'no estimate'}): no feedforward"
        out = self.px4.step(state, sp, dt_s)
        return ControlOutput(
            RateThrustCommand(out.rate_sp_flu_rad_s, out.thrust_n),
            out,
            np.zeros(3),
            0.0,
            self.name if not reason else "baseline",
            reason,
        )
