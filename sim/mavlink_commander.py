"""The simulated vehicle's commander: arming, flight modes, the offboard rules and their failsafe.

What PX4's commander, navigator and multicopter position controller do for the modes this vehicle
has, reduced to what a companion computer can observe:

* Arming is refused (TEMPORARILY_REJECTED, as PX4 does for failed preflight checks) until the
  estimator is "ready" (``ready_after_s`` after boot, a stand-in for EKF2 converging), and in OFFBOARD
  without a setpoint stream; a forced arm (param2 = 21196) skips the checks. Disarming in the air is
  DENIED unless forced. Landed vehicles disarm themselves after COM_DISARM_LAND s, and armed ones that
  never took off after COM_DISARM_PRFLT s.
* Takeoff climbs at MPC_TKO_SPEED to the altitude asked for (MIS_TAKEOFF_ALT above home when none was),
  then holds there (AUTO_LOITER); an altitude below the current one is raised to it ("Already higher
  than takeoff altitude", PX4 v1.15's navigator), and a target less than 0.2 m above the ground does not
  spool the rotors up (PX4's takeoff trigger): the vehicle stays landed until it disarms itself.
  Hold keeps the position where it was entered (so does Position mode, POSCTL, flown as a pilot with the
  sticks centred would: the stand-in for an RC takeover); Land descends at MPC_LAND_SPEED until touchdown. The
  climb and the descent follow trapezoidal velocity profiles (MPC_ACC_UP_MAX / MPC_ACC_DOWN_MAX), as
  PX4 smooths them, so the climb brakes into the takeoff altitude instead of overshooting it.
  Return (AUTO_RTL) flies home as PX4's default return does, without rally points or a landing delay:
  farther than RTL_MIN_DIST from home it climbs to RTL_RETURN_ALT above home (MPC_Z_V_AUTO_UP) unless
  already higher, flies straight home (MPC_XY_CRUISE, MPC_ACC_HOR), descends to RTL_DESCEND_ALT
  (MPC_Z_V_AUTO_DN) and lands as Land does; closer than RTL_MIN_DIST it flies home at its altitude and
  lands. Each leg is a rest-to-rest trapezoidal profile.
  A reposition (MAV_CMD_DO_REPOSITION: QGC's Pause and "go to location") is Hold at another place: the
  vehicle flies a straight rest-to-rest line there (MPC_XY_CRUISE or the speed asked for, at most
  MPC_XY_VEL_MAX; MPC_Z_V_AUTO_UP / DN; the acceleration limits above) and holds; a target outside the
  geofence (GF_MAX_HOR_DIST from home, GF_MAX_VER_DIST above it) is not flown: it holds where it is.
  All of them are flown by the PX4 position/attitude controller port (``flowdrone_app.core.px4_control``)
  at ``nav_rate_hz``, as PX4 itself would fly them; its rate+thrust output goes to the simulated
  Pixhawk's rate loop like an offboard setpoint.
* OFFBOARD can be entered only while setpoints stream (the last within 0.5 s, at more than 2 Hz);
  otherwise DO_SET_MODE is TEMPORARILY_REJECTED (MAVSDK reports COMMAND_DENIED). In OFFBOARD, no setpoint
  for COM_OF_LOSS_T s triggers the failsafe: Hold (COM_OBL_RC_ACT = 5), Land (4) or Return (3), with a
  message.
  Setpoints: body rates FRD + thrust (SET_ATTITUDE_TARGET, attitude ignored), attitude + thrust, or a
  local NED position / velocity (SET_POSITION_TARGET_LOCAL_NED).

Pure and deterministic: every method takes the time (s since boot) and the true state (ENU/FLU); the
caller (``sim.mavlink_vehicle``) owns the clock, the physics and the ground contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum

import numpy as np

from flowdrone_app.core.frames import quat_ned_frd_to_enu_flu, quat_to_euler
from flowdrone_app.core.px4_control import Px4Controller, attitude_rate_setpoint
from flowdrone_app.core.types import PositionSetpoint, VehicleState
from sim.mavlink_params import OBL_ACT_LAND, OBL_ACT_RETURN, ParamTable
from sim.mavlink_px4 import FlightMode
from sim.px4_onboard import OnboardCommand

# MAV_RESULT
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
# MAV_SEVERITY
SEVERITY_CRITICAL = 2
SEVERITY_WARNING = 4
SEVERITY_NOTICE = 5
SEVERITY_INFO = 6

OFFBOARD_SIGNAL_TIMEOUT_S = 0.5  # PX4: a valid offboard signal is a setpoint within 0.5 s, at > 2 Hz
TAKEOFF_ALT_ACCEPTANCE_M = 0.05  # takeoff is complete this close to the takeoff altitude
TAKEOFF_TIMEOUT_S = 5.0  # ... or this long after the climb's trajectory ended
TAKEOFF_TRIGGER_M = 0.2  # PX4 FlightTask::_checkTakeoff: a setpoint this far above spools up for takeoff
IDLE = OnboardCommand((0.0, 0.0, 0.0), 0.0)


class LandedState(IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class RateSetpoint:
    """SET_ATTITUDE_TARGET with the attitude ignored: body rates FRD (rad/s), thrust 0..1."""

    rate_frd_rad_s: tuple[float, float, float]
    thrust_norm: float


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """SET_ATTITUDE_TARGET with an attitude: body FLU -> world ENU (converted from NED/FRD), thrust 0..1."""

    quat_enu_flu: tuple[float, float, float, float]
    thrust_norm: float

    @classmethod
    def from_ned_frd(
        cls, q_ned_frd: tuple[float, float, float, float], thrust_norm: float
    ) -> AttitudeSetpoint:
        q = quat_ned_frd_to_enu_flu(np.asarray(q_ned_frd, dtype=float))
        return cls((float(q[0]), float(q[1]), float(q[2]), float(q[3])), thrust_norm)


@dataclass(frozen=True, slots=True)
class PositionTarget:
    """SET_POSITION_TARGET_LOCAL_NED, converted to ENU: a position (with optional velocity feed-forward)
    or, without a position, a velocity. Yaw ENU (from East, CCW); None keeps the current heading."""

    pos_enu_m: tuple[float, float, float] | None
    vel_enu_m_s: tuple[float, float, float] | None
    yaw_rad: float | None

    @classmethod
    def from_ned(
        cls,
        pos_ned_m: tuple[float, float, float] | None,
        vel_ned_m_s: tuple[float, float, float] | None,
        yaw_ned_rad: float | None,
    ) -> PositionTarget:
        def enu(v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
            return None if v is None else (float(v[1]), float(v[0]), -float(v[2]))

        yaw = None if yaw_ned_rad is None else math.pi / 2 - yaw_ned_rad
        return cls(enu(pos_ned_m), enu(vel_ned_m_s), yaw)


OffboardSetpoint = RateSetpoint | AttitudeSetpoint | PositionTarget


@dataclass(frozen=True, slots=True)
class CommandResult:
    """A MAV_RESULT and, when refused, the reason (also sent as a STATUSTEXT)."""

    result: int
    text: str = ""

    @property
    def accepted(self) -> bool:
        return self.result == MAV_RESULT_ACCEPTED


ACCEPTED = CommandResult(MAV_RESULT_ACCEPTED)


@dataclass(frozen=True, slots=True)
class Event:
    """Something a ground station should hear about (a STATUSTEXT), with its MAV_SEVERITY."""

    t_s: float
    severity: int
    text: str


def _yaw_of(state: VehicleState) -> float:
    return quat_to_euler(state.quat_enu_flu)[2]


class Commander:
    """Arming, modes and failsafes; ``update()`` gives the rate loop its command every physics step."""

    def __init__(
        self,
        params: ParamTable,
        controller: Px4Controller,
        *,
        thrust_norm_per_n: float,
        home_enu_m: np.ndarray,
        ready_after_s: float = 1.0,
        nav_rate_hz: float = 40.0,
    ) -> None:
        self.params = params
        self.controller = controller
        self.thrust_norm_per_n = thrust_norm_per_n
        self.ready_after_s = ready_after_s
        self.nav_period_s = 1.0 / nav_rate_hz
        g = controller.gains
        self._att_gain = (g.MC_ROLL_P, g.MC_PITCH_P, g.MC_YAW_P)
        self._yaw_weight = g.MC_YAW_WEIGHT
        self._rate_max = tuple(
            math.radians(v) for v in (g.MC_ROLLRATE_MAX, g.MC_PITCHRATE_MAX, g.MC_YAWRATE_MAX)
        )
        self.home_enu_m = np.asarray(home_enu_m, dtype=float).copy()
        self.armed = False
        self.mode = FlightMode.HOLD
        self.on_ground = True
        self.events: list[Event] = []
        self.offboard_entered_s: float | None = None  # the first OFFBOARD entry (wind time 0)
        self.last_setpoint: OffboardSetpoint | None = None
        self.last_setpoint_s: float | None = None
        self._prev_setpoint_s: float | None = None
        self._t_armed = 0.0
        self._t_touchdown = 0.0
        self._took_off = False
        self._hold_sp = PositionSetpoint(self.home_enu_m.copy())
        self._ramp_t0 = 0.0
        self._ramp_z0 = 0.0
        self._ramp_xy = (0.0, 0.0)
        self._ramp_yaw = 0.0
        self._takeoff_z = 0.0
        self._next_nav_s = -math.inf
        self._last_nav_s = -math.inf
        self._nav_cmd = IDLE
        self._return: ReturnPlan | None = None  # the path of the last Return
        self._goto: GotoPlan | None = None  # Hold elsewhere (a reposition): the way there
        self._t_now = 0.0

    # --- status --------------------------------------------------------------------------------
    def ready(self, t_s: float) -> bool:
        """Preflight checks pass (the estimator has converged)."""
        return t_s >= self.ready_after_s

    def offboard_signal_ok(self, t_s: float) -> bool:
        """A setpoint within the last 0.5 s, and the one before it at most 0.5 s earlier (> 2 Hz)."""
        last, prev = self.last_setpoint_s, self._prev_setpoint_s
        return (
            last is not None
            and prev is not None
            and t_s - last <= OFFBOARD_SIGNAL_TIMEOUT_S
            and last - prev <= OFFBOARD_SIGNAL_TIMEOUT_S
        )

    def landed_state(self) -> LandedState:
        if self.on_ground:
            return LandedState.ON_GROUND
        if self.mode is FlightMode.TAKEOFF:
            return LandedState.TAKEOFF
        returning = self.mode is FlightMode.RETURN and self._return is not None
        if self.mode is FlightMode.LAND or (returning and self._return.landing(self._t_now)):
            return LandedState.LANDING
        return LandedState.IN_AIR

    def _event(self, t_s: float, severity: int, text: str) -> None:
        self.events.append(Event(t_s, severity, text))

    def _refuse(self, t_s: float, result: int, text: str) -> CommandResult:
        self._event(t_s, SEVERITY_CRITICAL, text)
        return CommandResult(result, text)

    def _set_mode(self, t_s: float, mode: FlightMode, why: str = "") -> None:
        self._goto = None  # a reposition's way ends with any mode entry (a reposition sets it after)
        if mode is not self.mode:
            old, self.mode = self.mode, mode
            self._event(
                t_s, SEVERITY_INFO, f"mode {old.px4_name} -> {mode.px4_name}{f' ({why})' if why else ''}"
            )
        self._next_nav_s = -math.inf  # fly the new mode from this step on

    # --- commands ------------------------------------------------------------------------------
    def arm(self, t_s: float, state: VehicleState, force: bool = False) -> CommandResult:
        if self.armed:
            return ACCEPTED
        if not force:
            if not self.ready(t_s):
                return self._refuse(
                    t_s,
                    MAV_RESULT_TEMPORARILY_REJECTED,
                    f"Arming denied: estimator not ready ({self.ready_after_s:g} s after boot)",
                )
            if not self.on_ground:
                return self._refuse(t_s, MAV_RESULT_DENIED, "Arming denied: not landed")
            if self.mode is FlightMode.OFFBOARD and not self.offboard_signal_ok(t_s):
                return self._refuse(
                    t_s, MAV_RESULT_TEMPORARILY_REJECTED, "Arming denied: Offboard without a setpoint stream"
                )
        self.armed = True
        self._t_armed = t_s
        self._took_off = False
        if self.on_ground:
            self.home_enu_m = state.pos_enu_m.copy()
        self._event(t_s, SEVERITY_INFO, "Armed by external command" + (" (forced)" if force else ""))
        return ACCEPTED

    def disarm(self, t_s: float, force: bool = False, why: str = "by external command") -> CommandResult:
        if not self.armed:
            return ACCEPTED
        if not self.on_ground and not force:
            return self._refuse(t_s, MAV_RESULT_DENIED, "Disarming denied: not landed")
        self.armed = False
        if self.mode is FlightMode.TAKEOFF:  # a takeoff does not resume at the next arming
            self._set_mode(t_s, FlightMode.HOLD, "disarmed")
        self._event(
            t_s, SEVERITY_INFO, f"Disarmed {why}" + (" (forced, in the air)" if not self.on_ground else "")
        )
        return ACCEPTED

    def set_mode(self, t_s: float, state: VehicleState, mode: FlightMode) -> CommandResult:
        if mode is FlightMode.OFFBOARD:
            if self.mode is FlightMode.OFFBOARD:
                return ACCEPTED
            if not self.offboard_signal_ok(t_s):
                return self._refuse(
                    t_s,
                    MAV_RESULT_TEMPORARILY_REJECTED,
                    "Switching to Offboard denied: no setpoint stream (> 2 Hz within the last 0.5 s)",
                )
            if self.offboard_entered_s is None:
                self.offboard_entered_s = t_s
            self._set_mode(t_s, FlightMode.OFFBOARD)
            return ACCEPTED
        if mode is FlightMode.TAKEOFF:
            return self.takeoff(t_s, state, None)
        if mode is FlightMode.LAND:
            return self.land(t_s, state)
        if mode is FlightMode.RETURN:
            return self.return_home(t_s, state)
        # Position (sticks centred) holds where it is, as Hold does; anything else asked for here is Hold
        self._enter_hold(t_s, state, mode=mode if mode is FlightMode.POSITION else FlightMode.HOLD)
        return ACCEPTED

    def takeoff(self, t_s: float, state: VehicleState, alt_above_home_m: float | None) -> CommandResult:
        """Takeoff to ``alt_above_home_m`` (None or non-finite: MIS_TAKEOFF_ALT), as PX4 v1.15's navigator
        sets it (takeoff.cpp): never below the current altitude."""
        if not self.armed:
            return self._refuse(t_s, MAV_RESULT_TEMPORARILY_REJECTED, "Takeoff denied: disarmed")
        z_now = float(state.pos_enu_m[2])
        if alt_above_home_m is None or not math.isfinite(alt_above_home_m):
            alt = self.params["MIS_TAKEOFF_ALT"]
            self._event(t_s, SEVERITY_INFO, f"Using default takeoff altitude: {alt:.1f} m")
            target = float(self.home_enu_m[2]) + alt
        else:
            target = float(self.home_enu_m[2]) + alt_above_home_m
        if target < z_now:
            self._event(t_s, SEVERITY_CRITICAL, "Already higher than takeoff altitude")
            target = z_now
        self._start_takeoff(t_s, state, target)
        return ACCEPTED

    def land(self, t_s: float, state: VehicleState) -> CommandResult:
        self._start_ramp(t_s, state)
        self._set_mode(t_s, FlightMode.LAND)
        return ACCEPTED

    def return_home(self, t_s: float, state: VehicleState, why: str = "") -> CommandResult:
        """Return (MAV_CMD_NAV_RETURN_TO_LAUNCH, or DO_SET_MODE to AUTO_RTL): home, then land."""
        if not self.armed:
            return self._refuse(t_s, MAV_RESULT_TEMPORARILY_REJECTED, "Return denied: disarmed")
        self._return = ReturnPlan.plan(t_s, state, self.home_enu_m, self.params)
        self._set_mode(t_s, FlightMode.RETURN, why)
        return ACCEPTED

    def reposition(
        self,
        t_s: float,
        state: VehicleState,
        xy_enu_m: tuple[float, float] | None,
        z_enu_m: float | None,
        yaw_rad: float | None = None,
        speed_m_s: float | None = None,
        invalid: str = "",
    ) -> CommandResult:
        """MAV_CMD_DO_REPOSITION with the mode change flag: Hold (AUTO_LOITER), at the target when armed.

        None keeps the current value: ``xy_enu_m`` None holds over the current hold point (or where it
        is), ``z_enu_m`` None at the current altitude; all None pauses where it is. ``invalid`` (target
        coordinates that make no sense) and a target outside the geofence hold where it is, with a
        message: PX4's Commander has already accepted the mode change, its Navigator ignores the target.
        Disarmed, only the mode changes (PX4's Navigator applies a reposition only when armed).
        """
        if self.armed and not self.ready(t_s):
            return self._refuse(
                t_s, MAV_RESULT_TEMPORARILY_REJECTED, "Switching to Hold denied: no position estimate"
            )
        here = state.pos_enu_m
        if not self.armed or self.on_ground:
            self._enter_hold(t_s, state, "reposition")
            return ACCEPTED
        if invalid:
            self._event(t_s, SEVERITY_CRITICAL, f"Reposition is outside geofence: {invalid}")
            self._enter_hold(t_s, state, "reposition refused")
            return ACCEPTED
        if xy_enu_m is None and z_enu_m is None and yaw_rad is None:
            self._enter_hold(t_s, state, "paused")
            return ACCEPTED
        if xy_enu_m is None:  # only the altitude (or the heading): keep the hold point, else where it is
            keep = self._goto.target_enu_m if self._goto is not None else self._hold_sp.pos_enu_m
            base = keep if self.mode is FlightMode.HOLD else here
            xy_enu_m = (float(base[0]), float(base[1]))
        z = float(here[2]) if z_enu_m is None else z_enu_m
        target = np.array([xy_enu_m[0], xy_enu_m[1], z])
        outside = self._outside_geofence(target)
        if outside:
            self._event(t_s, SEVERITY_CRITICAL, f"Reposition is outside geofence: {outside}")
            self._enter_hold(t_s, state, "reposition refused")
            return ACCEPTED
        yaw = _yaw_of(state) if yaw_rad is None else yaw_rad
        p = self.params
        speed = p["MPC_XY_CRUISE"] if speed_m_s is None else speed_m_s
        if p["MPC_XY_VEL_MAX"] > 0.0:
            speed = min(speed, p["MPC_XY_VEL_MAX"])
        self._hold_sp = PositionSetpoint(target, yaw_rad=yaw)
        self._set_mode(t_s, FlightMode.HOLD, "reposition")
        self._goto = GotoPlan.plan(t_s, here, target, yaw, speed, p)
        return ACCEPTED

    def _outside_geofence(self, target_enu_m: np.ndarray) -> str:
        """Why ``target_enu_m`` is outside PX4's distance geofence (GF_MAX_*, 0: off); "" if inside."""
        p = self.params
        d = target_enu_m - self.home_enu_m
        hor, up = float(math.hypot(d[0], d[1])), float(d[2])
        if p["GF_MAX_HOR_DIST"] > 0.0 and hor > p["GF_MAX_HOR_DIST"]:
            return f"{hor:.0f} m from home, GF_MAX_HOR_DIST {p['GF_MAX_HOR_DIST']:g} m"
        if p["GF_MAX_VER_DIST"] > 0.0 and up > p["GF_MAX_VER_DIST"]:
            return f"{up:.0f} m above home, GF_MAX_VER_DIST {p['GF_MAX_VER_DIST']:g} m"
        return ""

    def on_setpoint(self, t_s: float, setpoint: OffboardSetpoint) -> None:
        """An offboard setpoint arrived (its arrival time, s since boot)."""
        self._prev_setpoint_s = self.last_setpoint_s
        self.last_setpoint_s = t_s
        if isinstance(setpoint, RateSetpoint | AttitudeSetpoint) and not math.isfinite(setpoint.thrust_norm):
            # SET_ATTITUDE_TARGET with the thrust ignored (NaN here): keep the last thrust, hover before any
            last = self.last_setpoint
            thrust = (
                last.thrust_norm if isinstance(last, RateSetpoint | AttitudeSetpoint) else self._hover_norm()
            )
            setpoint = replace(setpoint, thrust_norm=thrust)
        self.last_setpoint = setpoint

    # --- mode entry ----------------------------------------------------------------------------
    def _hover_norm(self) -> float:
        return self.controller.hover_thrust_n * self.thrust_norm_per_n

    def _start_ramp(self, t_s: float, state: VehicleState) -> None:
        p = state.pos_enu_m
        self._ramp_t0 = t_s
        self._ramp_z0 = float(p[2])
        self._ramp_xy = (float(p[0]), float(p[1]))
        self._ramp_yaw = _yaw_of(state)

    def _start_takeoff(self, t_s: float, state: VehicleState, target_z: float) -> None:
        self._takeoff_z = target_z
        self._start_ramp(t_s, state)
        self._set_mode(t_s, FlightMode.TAKEOFF)

    def _enter_hold(
        self,
        t_s: float,
        state: VehicleState,
        why: str = "",
        at: np.ndarray | None = None,
        mode: FlightMode = FlightMode.HOLD,
    ) -> None:
        pos = state.pos_enu_m.copy() if at is None else at
        self._hold_sp = PositionSetpoint(pos, yaw_rad=_yaw_of(state))
        self._set_mode(t_s, mode, why)

    # --- every physics step --------------------------------------------------------------------
    def update(self, t_s: float, state: VehicleState, on_ground: bool) -> OnboardCommand:
        """The rate loop's command now; also detects takeoff/landing and runs the failsafes."""
        self._t_now = t_s
        self._track_ground(t_s, on_ground)
        self._failsafes(t_s, state)
        if not self.armed:
            return IDLE
        mode = self.mode
        if mode is FlightMode.OFFBOARD:
            return self._offboard_command(t_s, state)
        if on_ground and mode is not FlightMode.TAKEOFF:
            return IDLE  # landed in Hold or Land: motors at idle
        if on_ground and self._takeoff_z - float(state.pos_enu_m[2]) < TAKEOFF_TRIGGER_M:
            return IDLE  # a takeoff to (nearly) where it is: PX4 never spools up, it stays landed
        if mode is FlightMode.TAKEOFF and not on_ground:
            self._check_takeoff_done(t_s, state)
        if t_s >= self._next_nav_s - 1e-9:
            self._nav_cmd = self._nav_step(t_s, state, self._mode_setpoint(t_s, state))
        return self._nav_cmd

    def _track_ground(self, t_s: float, on_ground: bool) -> None:
        if on_ground and not self.on_ground:
            self._t_touchdown = t_s
            if self.armed:
                self._event(t_s, SEVERITY_INFO, "Landing detected")
        elif not on_ground and self.on_ground and self.armed:
            self._took_off = True
            self._event(t_s, SEVERITY_INFO, "Takeoff detected")
        self.on_ground = on_ground

    def _failsafes(self, t_s: float, state: VehicleState) -> None:
        p = self.params
        if self.armed and self.on_ground:
            if self._took_off and 0.0 <= p["COM_DISARM_LAND"] <= t_s - self._t_touchdown:
                self.disarm(t_s, why="by landing")
            elif not self._took_off and 0.0 <= p["COM_DISARM_PRFLT"] <= t_s - self._t_armed:
                self.disarm(t_s, why="by auto preflight disarming")
        if self.mode is FlightMode.OFFBOARD:
            last = self.last_setpoint_s if self.last_setpoint_s is not None else -math.inf
            lost_s = t_s - last
            if lost_s > p["COM_OF_LOSS_T"]:
                act = int(p["COM_OBL_RC_ACT"])
                action = {OBL_ACT_LAND: "landing", OBL_ACT_RETURN: "returning"}.get(act, "holding")
                text = f"Failsafe: offboard lost for {p['COM_OF_LOSS_T']:g} s, {action}"
                self._event(t_s, SEVERITY_CRITICAL, text)
                if act == OBL_ACT_LAND:
                    self.land(t_s, state)
                elif act == OBL_ACT_RETURN:
                    self.return_home(t_s, state, "offboard loss failsafe")
                else:
                    self._enter_hold(t_s, state, "offboard loss failsafe")

    def _vertical_profile(self, dt_s: float) -> tuple[float, float, float]:
        """(z, vz, az) of the Takeoff / Land trajectory ``dt_s`` after it began.

        As PX4 smooths them: the climb accelerates at MPC_ACC_UP_MAX to MPC_TKO_SPEED and brakes to stop
        at the takeoff altitude; the descent accelerates at MPC_ACC_DOWN_MAX to MPC_LAND_SPEED and keeps
        it to the ground.
        """
        p = self.params
        if self.mode is FlightMode.TAKEOFF:
            z, v, a = trapezoid(
                self._takeoff_z - self._ramp_z0, p["MPC_TKO_SPEED"], p["MPC_ACC_UP_MAX"], dt_s
            )
            return self._ramp_z0 + z, v, a
        z, v, a = trapezoid(math.inf, p["MPC_LAND_SPEED"], p["MPC_ACC_DOWN_MAX"], dt_s)
        return self._ramp_z0 - z, -v, -a

    def _check_takeoff_done(self, t_s: float, state: VehicleState) -> None:
        p = self.params
        climb = max(self._takeoff_z - self._ramp_z0, 0.0)
        t_end = self._ramp_t0 + trapezoid_duration(climb, p["MPC_TKO_SPEED"], p["MPC_ACC_UP_MAX"])
        if t_s < t_end:
            return
        err = abs(float(state.pos_enu_m[2]) - self._takeoff_z)
        if err <= TAKEOFF_ALT_ACCEPTANCE_M or t_s > t_end + TAKEOFF_TIMEOUT_S:
            at = np.array([self._ramp_xy[0], self._ramp_xy[1], self._takeoff_z])
            self._hold_sp = PositionSetpoint(at, yaw_rad=self._ramp_yaw)
            self._set_mode(t_s, FlightMode.HOLD, "takeoff complete")

    def _mode_setpoint(self, t_s: float, state: VehicleState) -> PositionSetpoint:
        if self.mode is FlightMode.RETURN and self._return is not None:
            return self._return.setpoint(t_s)
        if self.mode is FlightMode.HOLD and self._goto is not None:
            return self._goto.setpoint(t_s)
        if self.mode in (FlightMode.TAKEOFF, FlightMode.LAND):
            x, y = self._ramp_xy
            z, vz, az = self._vertical_profile(t_s - self._ramp_t0)
            return PositionSetpoint(
                np.array([x, y, z]),
                self._ramp_yaw,
                vel_ff_enu_m_s=np.array([0.0, 0.0, vz]),
                acc_ff_enu_m_s2=np.array([0.0, 0.0, az]),
            )
        return self._hold_sp

    def _nav_step(self, t_s: float, state: VehicleState, sp: PositionSetpoint) -> OnboardCommand:
        if t_s - self._last_nav_s > 2.0 * self.nav_period_s:
            self.controller.reset()  # it has not flown for a while: stale filters and integrators
        self._last_nav_s = t_s
        self._next_nav_s = t_s + self.nav_period_s
        out = self.controller.step(state, sp, self.nav_period_s)
        r = out.rate_sp_flu_rad_s
        return OnboardCommand(
            (float(r[0]), -float(r[1]), -float(r[2])), out.thrust_n * self.thrust_norm_per_n
        )

    def _offboard_command(self, t_s: float, state: VehicleState) -> OnboardCommand:
        sp = self.last_setpoint
        if isinstance(sp, RateSetpoint):
            return OnboardCommand(sp.rate_frd_rad_s, sp.thrust_norm)
        if isinstance(sp, AttitudeSetpoint):
            q = state.quat_enu_flu
            r = attitude_rate_setpoint(
                (float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                sp.quat_enu_flu,
                self._att_gain,
                self._yaw_weight,
            )
            r = tuple(max(-m, min(m, v)) for v, m in zip(r, self._rate_max, strict=True))
            return OnboardCommand((r[0], -r[1], -r[2]), sp.thrust_norm)
        if isinstance(sp, PositionTarget):
            if t_s >= self._next_nav_s - 1e-9:
                self._nav_cmd = self._nav_step(t_s, state, self._position_target_setpoint(state, sp))
            return self._nav_cmd
        return IDLE  # cannot happen: OFFBOARD is entered only with a setpoint

    @staticmethod
    def _position_target_setpoint(state: VehicleState, sp: PositionTarget) -> PositionSetpoint:
        pos = state.pos_enu_m if sp.pos_enu_m is None else np.array(sp.pos_enu_m)
        vel = np.zeros(3) if sp.vel_enu_m_s is None else np.array(sp.vel_enu_m_s)
        yaw = _yaw_of(state) if sp.yaw_rad is None else sp.yaw_rad
        return PositionSetpoint(pos, yaw_rad=yaw, vel_ff_enu_m_s=vel)


@dataclass(frozen=True, slots=True)
class ReturnPlan:
    """Return's path, fixed when the mode is entered: climb, fly home, descend, land (see the module).

    Times are s since boot; each leg is a rest-to-rest :func:`trapezoid`; the landing leg never ends
    (touchdown ends it, as in Land)."""

    t0_s: float
    start_enu_m: tuple[float, float, float]
    home_xy_m: tuple[float, float]
    yaw_rad: float
    return_z_m: float  # the altitude it flies home at
    descend_z_m: float  # where the fast descent stops and the landing begins
    climb_s: float
    cruise_s: float
    descend_s: float
    params: ParamTable

    @classmethod
    def plan(cls, t_s: float, state: VehicleState, home_enu_m: np.ndarray, params: ParamTable) -> ReturnPlan:
        home = [float(v) for v in home_enu_m]
        start = [float(v) for v in state.pos_enu_m]
        dist = math.hypot(start[0] - home[0], start[1] - home[1])
        z0 = start[2]
        z_ret = z0 if dist <= params["RTL_MIN_DIST"] else max(z0, home[2] + params["RTL_RETURN_ALT"])
        z_desc = min(z_ret, home[2] + params["RTL_DESCEND_ALT"])
        return cls(
            t0_s=t_s,
            start_enu_m=(start[0], start[1], z0),
            home_xy_m=(home[0], home[1]),
            yaw_rad=_yaw_of(state),
            return_z_m=z_ret,
            descend_z_m=z_desc,
            climb_s=trapezoid_duration(z_ret - z0, params["MPC_Z_V_AUTO_UP"], params["MPC_ACC_UP_MAX"]),
            cruise_s=trapezoid_duration(dist, params["MPC_XY_CRUISE"], params["MPC_ACC_HOR"]),
            descend_s=trapezoid_duration(
                z_ret - z_desc, params["MPC_Z_V_AUTO_DN"], params["MPC_ACC_DOWN_MAX"]
            ),
            params=params,
        )

    def landing(self, t_s: float) -> bool:
        """In the last leg (MAV_LANDED_STATE_LANDING)."""
        return t_s - self.t0_s >= self.climb_s + self.cruise_s + self.descend_s

    def setpoint(self, t_s: float) -> PositionSetpoint:
        p = self.params
        dt = t_s - self.t0_s
        x0, y0, z0 = self.start_enu_m
        hx, hy = self.home_xy_m
        x, y, z = x0, y0, z0
        vel, acc = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        if dt < self.climb_s:
            d, v, a = trapezoid(self.return_z_m - z0, p["MPC_Z_V_AUTO_UP"], p["MPC_ACC_UP_MAX"], dt)
            z, vel[2], acc[2] = z0 + d, v, a
        elif dt < self.climb_s + self.cruise_s:
            dist = math.hypot(hx - x0, hy - y0)
            ux, uy = (hx - x0) / dist, (hy - y0) / dist
            d, v, a = trapezoid(dist, p["MPC_XY_CRUISE"], p["MPC_ACC_HOR"], dt - self.climb_s)
            x, y, z = x0 + ux * d, y0 + uy * d, self.return_z_m
            vel[0], vel[1], acc[0], acc[1] = ux * v, uy * v, ux * a, uy * a
        else:
            x, y = hx, hy
            t_desc = dt - self.climb_s - self.cruise_s
            if t_desc < self.descend_s:
                fall = self.return_z_m - self.descend_z_m
                d, v, a = trapezoid(fall, p["MPC_Z_V_AUTO_DN"], p["MPC_ACC_DOWN_MAX"], t_desc)
            else:
                d, v, a = trapezoid(
                    math.inf, p["MPC_LAND_SPEED"], p["MPC_ACC_DOWN_MAX"], t_desc - self.descend_s
                )
                d += self.return_z_m - self.descend_z_m
            z, vel[2], acc[2] = self.return_z_m - d, -v, -a
        return PositionSetpoint(
            np.array([x, y, z]), self.yaw_rad, vel_ff_enu_m_s=np.array(vel), acc_ff_enu_m_s2=np.array(acc)
        )


@dataclass(frozen=True, slots=True)
class GotoPlan:
    """A reposition's way: a straight rest-to-rest line from where Hold was asked for to the target,
    as fast as the horizontal and vertical speed and acceleration limits allow along it."""

    t0_s: float
    start_enu_m: np.ndarray
    target_enu_m: np.ndarray
    yaw_rad: float
    distance_m: float
    v_max: float
    a_max: float

    @classmethod
    def plan(
        cls,
        t_s: float,
        start_enu_m: np.ndarray,
        target_enu_m: np.ndarray,
        yaw_rad: float,
        speed_xy_m_s: float,
        params: ParamTable,
    ) -> GotoPlan:
        start = np.asarray(start_enu_m, dtype=float).copy()
        target = np.asarray(target_enu_m, dtype=float).copy()
        d = target - start
        dist = float(np.linalg.norm(d))
        u = d / dist if dist > 0.0 else np.zeros(3)
        hor, vert = math.hypot(float(u[0]), float(u[1])), float(u[2])
        up = vert >= 0.0
        v_z = params["MPC_Z_V_AUTO_UP"] if up else params["MPC_Z_V_AUTO_DN"]
        a_z = params["MPC_ACC_UP_MAX"] if up else params["MPC_ACC_DOWN_MAX"]
        v_max, a_max = math.inf, math.inf
        if hor > 1e-9:
            v_max, a_max = speed_xy_m_s / hor, params["MPC_ACC_HOR"] / hor
        if abs(vert) > 1e-9:
            v_max, a_max = min(v_max, v_z / abs(vert)), min(a_max, a_z / abs(vert))
        if not math.isfinite(v_max):  # nowhere to go
            v_max, a_max = 1.0, 1.0
        return cls(t_s, start, target, yaw_rad, dist, max(v_max, 1e-3), max(a_max, 1e-3))

    def setpoint(self, t_s: float) -> PositionSetpoint:
        if self.distance_m <= 0.0:
            return PositionSetpoint(self.target_enu_m.copy(), self.yaw_rad)
        u = (self.target_enu_m - self.start_enu_m) / self.distance_m
        d, v, a = trapezoid(self.distance_m, self.v_max, self.a_max, t_s - self.t0_s)
        return PositionSetpoint(
            self.start_enu_m + u * d, self.yaw_rad, vel_ff_enu_m_s=u * v, acc_ff_enu_m_s2=u * a
        )


def trapezoid_duration(distance_m: float, v_max: float, a_max: float) -> float:
    """How long :func:`trapezoid` takes to cover ``distance_m`` (>= 0) and stop."""
    if distance_m <= v_max * v_max / a_max:  # triangular: never reaches v_max
        return 2.0 * math.sqrt(max(distance_m, 0.0) / a_max)
    return 2.0 * v_max / a_max + (distance_m - v_max * v_max / a_max) / v_max


def trapezoid(distance_m: float, v_max: float, a_max: float, t_s: float) -> tuple[float, float, float]:
    """(distance, speed, acceleration) along a rest-to-rest move of ``distance_m`` at ``t_s``: accelerate at
    ``a_max`` up to ``v_max``, cruise, brake at ``a_max`` to stop at the end (``inf``: never brake)."""
    t = max(t_s, 0.0)
    t_acc = v_max / a_max
    if math.isfinite(distance_m) and distance_m < v_max * t_acc:  # triangular profile
        t_acc = math.sqrt(max(distance_m, 0.0) / a_max)
    v_peak = a_max * t_acc
    d_acc = 0.5 * a_max * t_acc * t_acc
    if t < t_acc:
        return 0.5 * a_max * t * t, a_max * t, a_max
    t_brake = (
        t_acc + (distance_m - 2.0 * d_acc) / v_peak if math.isfinite(distance_m) and v_peak > 0 else math.inf
    )
    if t < t_brake:
        return d_acc + v_peak * (t - t_acc), v_peak, 0.0
    tb = t - t_brake
    if tb < t_acc:
        return distance_m - 0.5 * a_max * (t_acc - tb) ** 2, a_max * (t_acc - tb), -a_max
    return distance_m, 0.0, 0.0
