"""Flight controllers: what turns (state, setpoint, wind) into a rate+thrust command each tick.

``BaselineController`` is PX4 alone (the paper's "baseline"); ``ResidualController`` adds a learned
residual (``wind-aware``, ``wind-unaware``); ``WindFeedforwardController`` feeds the measured wind's
expected drag forward; ``DisturbanceObserverController`` cancels the observed external force;
``WindModelObserverController`` flies the wind-aware controller's model prior alone (the feedforward and
the observer on what it misses, no policy). All share one interface, so the runtime never knows which one
flies, and all fly PX4's port with its hover-thrust estimator (MPC_USE_HTE).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from flowdrone_app.core.aero import DragModel
from flowdrone_app.core.disturbance_observer import DisturbanceObserver
from flowdrone_app.core.observation import ObservationLayout, assemble_observation
from flowdrone_app.core.policy_monitor import PolicyMonitor
from flowdrone_app.core.px4_control import Px4Controller, Px4Output
from flowdrone_app.core.residual import ResidualSpec, compose, residual_from_action
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate
from flowdrone_app.core.wind_prior import PRIOR_NAME, WindModelPrior, drag_feedforward
from flowdrone_app.core.slot_init import slot_init


# every controller a flight can fly, by the name ``flowdrone fly --controller`` and campaign files take
CONTROLLERS = (
    "baseline",
    "wind-unaware",
    "wind-aware",
    "wind-feedforward",
    "disturbance-observer",
    PRIOR_NAME,  # "wind-model-observer": the wind-aware's prior alone, the reference its policy must beat
)
# the reference no FlowDrone controller flies: the autopilot's own position controller holds the hover
# point (PX4's Hold, no offboard); only over MAVLink (a real PX4, PX4 SITL)
AUTOPILOT_HOLD = "px4-hold"


@slot_init  # built every tick: the cheaper __init__ (core.slot_init)
@dataclass(frozen=True, slots=True)
class ControlOutput:
    command: RateThrustCommand
    px4: Px4Output
    residual_rate_flu_rad_s: np.ndarray
    residual_thrust_n: float
    in_charge: str  # the controller that actually produced this tick's command
    fallback_reason: str = ""


def px4_only(out: Px4Output, in_charge: str, reason: str = "") -> ControlOutput:
    """A tick flown by the PX4 port's output as it is (no residual), and who flew it."""
    return ControlOutput(
        RateThrustCommand(out.rate_sp_flu_rad_s, out.thrust_n), out, np.zeros(3), 0.0, in_charge, reason
    )


class FlightController(Protocol):
    name: str

    def reset(self) -> None: ...

    def hand_back(self, reason: str, *, by: str = "flight envelope left") -> None:
        """Give control to the PX4 baseline for the rest of the flight (``by``: what asked, the flight
        envelope or the policy monitor); the baseline itself has no one to hand back to and ignores it."""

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

    def hand_back(self, reason: str, *, by: str = "flight envelope left") -> None:
        return None

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        out = self.px4.step(state, setpoint, dt_s)
        return px4_only(out, self.name, "" if out.valid else f"PX4 refused the input: {out.reason}")


class AutopilotHoldController(BaselineController):
    """``px4-hold``: PX4's own position controller holds the hover point (Hold mode, no offboard), the
    real baseline the port is measured against. Nothing is sent: the vehicle backend never starts
    offboard for it. The log's commands are what the port would have commanded from the same state
    (for comparison), marked ``in_charge`` "autopilot"."""

    name = AUTOPILOT_HOLD

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        out = self.px4.step(state, setpoint, dt_s)
        return px4_only(out, "autopilot")


SATURATED_ACTION = 0.95  # |tanh(action)|: at its limit
SATURATED_TICKS = 2  # every output at its limit this many ticks in a row: the policy is not flying
MAX_PLAUSIBLE_WIND_M_S = 25.0  # past the MAST's range and what an X500 can hover in: not a wind estimate


def wind_unusable(wind: WindEstimate) -> str:
    """Why the controllers must not use ``wind`` ("" when they may): invalid, not finite, or beyond any
    wind the vehicle could hover in (an estimate that passed the estimator's checks and is still absurd
    is a fault downstream of them: defence in depth)."""
    if not wind.valid:
        return f"wind estimate invalid ({wind.reason or 'no estimate'})"
    w = wind.wind_enu_m_s.tolist()
    speed = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    hist = wind.history_enu_m_s
    if not math.isfinite(speed) or (hist is not None and not np.isfinite(hist).all()):
        return "wind estimate not finite"
    if speed > MAX_PLAUSIBLE_WIND_M_S or (
        hist is not None and float(np.abs(hist).max()) > MAX_PLAUSIBLE_WIND_M_S
    ):
        return f"wind estimate implausible ({speed:.3g} m/s > {MAX_PLAUSIBLE_WIND_M_S:g} m/s)"
    return ""


class Policy(Protocol):
    """What a residual controller needs of a policy (``flowdrone_app.models.policy.ResidualPolicy``)."""

    layout: ObservationLayout
    residual: ResidualSpec

    def act(self, obs: np.ndarray) -> np.ndarray: ...


def policy_observation(
    policy: Policy,
    state: VehicleState,
    setpoint: PositionSetpoint,
    wind: WindEstimate,
    prior: tuple[np.ndarray, float] | None = None,
):
    """The policy's observation; ``prior``: (the prior's acceleration of the previous tick, PX4's kappa
    - 1), for a layout that observes the prior (``wind-aware-prior``)."""
    kin = state.kinematics
    return assemble_observation(
        policy.layout,
        state.pos_enu_m - setpoint.pos_enu_m,
        np.array(kin.euler_rad),
        state.vel_enu_m_s,
        kin.rate_enu_rad_s,
        wind.history_enu_m_s,
        None if prior is None else (prior[0], np.asarray(prior[1])),
    )


class ResidualController:
    """PX4 (rate setpoint clipped) plus a learned residual: ``wind-aware`` or ``wind-unaware``.

    Falls back for the tick, and says why in ``fallback_reason``: to ``fallback`` (e.g. the wind-unaware
    policy) or to the unclipped PX4 baseline when the wind estimate is invalid for a wind-aware policy,
    and to the baseline when the policy raises, returns non-finite values, or (with a ``timer``) takes
    longer than ``budget_s``: a late answer is not used. After :meth:`hand_back` (the flight envelope
    was left) the unclipped PX4 baseline flies the rest of the flight. PX4's integrators run every tick
    whoever is in charge, so the handover has no bump.
    """

    def __init__(
        self,
        name: str,
        px4: Px4Controller,
        policy: Policy,
        fallback: ResidualController | None = None,
        *,
        timer: Callable[[], float] | None = None,
        budget_s: float = 0.010,
        prior: WindModelPrior | None = None,
        monitor: PolicyMonitor | None = None,
    ):
        self.name = name
        self.px4 = px4
        self.policy = policy
        self.fallback = fallback
        self.timer = timer
        self.budget_s = budget_s
        self.prior = prior
        # what the policy commands, judged tick by tick (core.policy_monitor); on by default
        self.monitor = monitor if monitor is not None else PolicyMonitor()
        self.reset()

    def reset(self) -> None:
        self.px4.reset()
        self.handed_back = ""
        self.monitor_trip = ""  # why the policy monitor handed back ("" while it has not)
        self.monitor.reset()
        self._judged = self.name
        self._saturated_ticks = 0
        self._last_thrust_n = self.px4.hover_thrust_n
        self._last_prior_acc = np.zeros(3)  # what the prior added on the previous tick (its observation)
        if self.prior is not None:
            self.prior.reset()

    def hand_back(self, reason: str, *, by: str = "flight envelope left") -> None:
        if not self.handed_back:  # PX4's hover-thrust estimate stays: it is the baseline's own
            self.handed_back = f"{by} ({reason}): baseline in charge"
            if self.prior is not None:  # what the prior carried of the weight, to PX4's integrator
                self.px4.absorb_vertical_feedforward(float(self._last_prior_acc[2]))

    def _judge(self, squashed: np.ndarray, dt_s: float) -> str:
        """Why the policy must be handed back for what it commands ("" while it may fly)."""
        # Every output at its limit at once (full roll, pitch and yaw rate and thrust) is no way to hover:
        # the shipped policies never did it for a single tick in 320 flights (docs/RELIABILITY.md), though
        # one output or another sits at its limit most of the time. A broken or corrupted policy does.
        if float(np.min(np.abs(squashed))) > SATURATED_ACTION:
            self._saturated_ticks += 1
            if self._saturated_ticks >= SATURATED_TICKS:
                return f"every output at its limit for {self._saturated_ticks} ticks"
        else:
            self._saturated_ticks = 0
        return self.monitor.observe(squashed, dt_s)

    def _baseline(self, out: Px4Output, reason: str) -> ControlOutput:
        return px4_only(out, "baseline", reason)

    def _with_residual(
        self, policy: Policy, name: str, obs: np.ndarray, out: Px4Output, reason: str, dt_s: float
    ):
        if self.timer is None:
            action = policy.act(obs)
        else:
            t0 = self.timer()
            action = policy.act(obs)
            took = self.timer() - t0
            if took > self.budget_s:
                raise TimeoutError(f"took {took * 1e3:.0f} ms, over its {self.budget_s * 1e3:.0f} ms budget")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"non-finite action {action}")
        squashed = np.tanh(np.asarray(action, dtype=float))
        if name != self._judged:  # another policy (the fallback's) flies now: judged afresh
            self.monitor.interrupted()
            self._judged = name
        trip = self._judge(squashed, dt_s)
        if trip:  # what it commands is no way to fly: the baseline for the rest of the flight
            self.monitor_trip = f"{name}: {trip}"
            self.hand_back(self.monitor_trip, by="policy monitor")
            return self._baseline(out, self.handed_back)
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
        out = self._step(state, setpoint, wind, dt_s)
        self._last_thrust_n = out.command.thrust_n
        return out

    def _step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        unusable = wind_unusable(wind) if self.policy.layout.wind_axes else ""
        if not unusable and self.policy.layout.wind_axes and wind.history_enu_m_s is None:
            unusable = "wind estimate invalid (no history)"
        prior = self.prior if not self.handed_back else None
        prior_obs = (self._last_prior_acc, self.px4.kappa - 1.0)  # as of the previous tick, as in training
        if prior is not None:  # every tick, so that the observer follows whoever flies
            wind_used = None if unusable else wind.wind_enu_m_s
            acc = prior.step(state, wind_used, self._last_thrust_n, self.px4.kappa)
            self._last_prior_acc = acc
            setpoint = replace(setpoint, acc_ff_enu_m_s2=setpoint.acc_ff_enu_m_s2 + acc)
        out = self.px4.step(state, setpoint, dt_s, self._last_thrust_n)
        if not out.valid:  # its NaN command becomes level hover thrust in the safety limits
            return self._baseline(out, f"PX4 refused the input: {out.reason}")
        if self.handed_back:
            return self._baseline(out, self.handed_back)
        policy, name, reason = self.policy, self.name, ""
        if unusable:
            self.monitor.interrupted()
            reason = unusable
            if prior is not None:  # no wind: the prior's observer alone (a disturbance observer)
                return self._prior_only(out, "disturbance-observer", f"{reason}: observer only, no residual")
            if self.fallback is None:
                return self._baseline(out, reason)
            policy, name = self.fallback.policy, self.fallback.name
        try:
            obs = policy_observation(
                policy, state, setpoint, wind, prior_obs if policy.layout.prior_inputs else None
            )
            return self._with_residual(policy, name, obs, out, reason, dt_s)
        except Exception as exc:  # a policy that errs must never take the vehicle down
            self.monitor.interrupted()
            why = f"policy error: {type(exc).__name__}: {exc}"
            return self._baseline(out, why) if prior is None else self._prior_only(out, PRIOR_NAME, why)

    def _prior_only(self, out: Px4Output, in_charge: str, reason: str) -> ControlOutput:
        """PX4 with the prior's acceleration and no residual: the model flies this tick."""
        return px4_only(out, in_charge, reason)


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

    def hand_back(self, reason: str, *, by: str = "flight envelope left") -> None:
        if not self.handed_back:
            self.handed_back = f"{by} ({reason}): baseline in charge, no feedforward"

    def feedforward_acc(self, state: VehicleState, wind_enu_m_s: np.ndarray) -> np.ndarray:
        return drag_feedforward(state, wind_enu_m_s, self.drag, self.mass_kg, self.rotor_speed_sum_rad_s)

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        reason = ""
        unusable = wind_unusable(wind)
        if self.handed_back:
            sp, reason = setpoint, self.handed_back
        elif not unusable:
            sp = replace(
                setpoint,
                acc_ff_enu_m_s2=setpoint.acc_ff_enu_m_s2 + self.feedforward_acc(state, wind.wind_enu_m_s),
            )
        else:
            sp, reason = setpoint, f"{unusable}: no feedforward"
        out = self.px4.step(state, sp, dt_s)
        if not out.valid:
            reason = f"PX4 refused the input: {out.reason}"
        return px4_only(out, self.name if not reason else "baseline", reason)


class DisturbanceObserverController:
    """PX4 with the observed external force cancelled: no wind sensor (``core.disturbance_observer``).

    Each tick the observer turns the measured acceleration and the thrust commanded on the previous tick
    into the external acceleration ``d`` (drag, and the vehicle's own model errors), and ``acc_ff = -d``
    goes into PX4's acceleration setpoint, as the feedforward does with the measured wind's drag. After
    :meth:`hand_back` the PX4 baseline flies alone; the observer keeps observing (its estimate is logged as
    the residual's place holder: none here).
    """

    name = "disturbance-observer"

    def __init__(self, px4: Px4Controller, observer: DisturbanceObserver) -> None:
        self.px4 = px4
        self.observer = observer
        self.handed_back = ""
        self._last_thrust_n = px4.hover_thrust_n

    def reset(self) -> None:
        self.px4.reset()
        self.observer.reset()
        self.handed_back = ""
        self._last_thrust_n = self.px4.hover_thrust_n

    def hand_back(self, reason: str, *, by: str = "flight envelope left") -> None:
        if not self.handed_back:
            self.handed_back = f"{by} ({reason}): baseline in charge, no observer"
            self.px4.absorb_vertical_feedforward(float(self.observer.feedforward()[2]))

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        self.observer.update(state, self._last_thrust_n, None, self.px4.kappa)
        reason = self.handed_back
        acc = self.observer.feedforward()
        sp = setpoint if reason else replace(setpoint, acc_ff_enu_m_s2=setpoint.acc_ff_enu_m_s2 + acc)
        out = self.px4.step(state, sp, dt_s, self._last_thrust_n)
        if not out.valid:
            reason = f"PX4 refused the input: {out.reason}"
        else:
            self._last_thrust_n = out.thrust_n
        return px4_only(out, self.name if not reason else "baseline", reason)


class WindModelObserverController:
    """The wind-aware controller's model prior flown alone (``core.wind_prior``): PX4 with the measured
    wind's drag fed forward and the disturbance observer on what that model misses, no policy. The
    reference a wind-aware policy must beat for its learning to pay.

    Its fallbacks are the wind-aware controller's without the policy: an unusable wind estimate leaves the
    observer alone for the tick (``disturbance-observer`` in charge, the whole disturbance observed); after
    :meth:`hand_back` (the flight envelope was left) the PX4 baseline flies the rest of the flight, the
    prior still observing so that nothing jumps; PX4 refusing its input gives the baseline's safe command.
    """

    name = PRIOR_NAME

    def __init__(self, px4: Px4Controller, prior: WindModelPrior) -> None:
        self.px4 = px4
        self.prior = prior
        self.reset()

    def reset(self) -> None:
        self.px4.reset()
        self.prior.reset()
        self.handed_back = ""
        self._last_thrust_n = self.px4.hover_thrust_n
        self._last_acc_z = 0.0

    def hand_back(self, reason: str, *, by: str = "flight envelope left") -> None:
        if not self.handed_back:
            self.handed_back = f"{by} ({reason}): baseline in charge, no prior"
            self.px4.absorb_vertical_feedforward(self._last_acc_z)  # what the prior carried of the weight

    def step(
        self, state: VehicleState, setpoint: PositionSetpoint, wind: WindEstimate, dt_s: float
    ) -> ControlOutput:
        unusable = wind_unusable(wind)
        acc = self.prior.step(
            state, None if unusable else wind.wind_enu_m_s, self._last_thrust_n, self.px4.kappa
        )
        if self.handed_back:
            sp, in_charge, reason = setpoint, "baseline", self.handed_back
        else:
            sp = replace(setpoint, acc_ff_enu_m_s2=setpoint.acc_ff_enu_m_s2 + acc)
            self._last_acc_z = float(acc[2])
            in_charge, reason = self.name, ""
            if unusable:
                in_charge, reason = "disturbance-observer", f"{unusable}: observer only, no feedforward"
        out = self.px4.step(state, sp, dt_s, self._last_thrust_n)
        if not out.valid:
            return px4_only(out, "baseline", f"PX4 refused the input: {out.reason}")
        self._last_thrust_n = out.thrust_n
        return px4_only(out, in_charge, reason)
