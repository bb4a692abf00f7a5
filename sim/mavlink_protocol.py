"""The simulated vehicle's side of the MAVLink conversation: commands, setpoints, parameters, pings.

Each incoming message is handled as it arrives (the physics runs in the same event loop, so nothing
is shared across threads). What PX4 answers, as far as a companion computer or ground station sees:

* COMMAND_LONG / COMMAND_INT, each answered with a COMMAND_ACK to its sender:
  COMPONENT_ARM_DISARM (param2 21196 forces), DO_SET_MODE (PX4 custom modes: Hold, Takeoff, Land,
  Return, Offboard, Position; others DENIED), NAV_TAKEOFF (param7 = altitude AMSL, NaN: MIS_TAKEOFF_ALT),
  NAV_LAND, NAV_RETURN_TO_LAUNCH,
  REQUEST_MESSAGE / GET_HOME_POSITION / REQUEST_AUTOPILOT_CAPABILITIES (ACK, then the message; an
  unknown message DENIED; HOME_POSITION TEMPORARILY_REJECTED before the estimator is ready),
  SET_MESSAGE_INTERVAL / GET_MESSAGE_INTERVAL; anything else UNSUPPORTED. A refusal also goes out as
  a STATUSTEXT saying why.
* SET_ATTITUDE_TARGET (body rates FRD rad/s + thrust 0..1 with the attitude ignored, as MAVSDK's
  AttitudeRate sends with type_mask 128; or an attitude quaternion NED/FRD + thrust) and
  SET_POSITION_TARGET_LOCAL_NED (position, position + velocity, or velocity, in MAV_FRAME_LOCAL_NED):
  each one's arrival (``time.monotonic()``) is recorded in :attr:`Px4Protocol.setpoint_arrivals`.
* PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET (:mod:`sim.mavlink_params`), PING, TIMESYNC,
  and MISSION_REQUEST_LIST (answered with an empty plan: this vehicle flies no missions).

Messages addressed to another system or component are ignored, as are the types not listed.
"""

from __future__ import annotations

import collections
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from pymavlink.dialects.v20 import common as mavlink2

from sim.mavlink_commander import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    SEVERITY_CRITICAL,
    SEVERITY_INFO,
    AttitudeSetpoint,
    CommandResult,
    Event,
    OffboardSetpoint,
    PositionTarget,
    RateSetpoint,
)
from sim.mavlink_params import ParamError
from sim.mavlink_px4 import FlightMode, flight_mode_of, px4_mode_name
from sim.mavlink_telemetry import REQUESTABLE

if TYPE_CHECKING:
    from sim.mavlink_vehicle import MavlinkSimVehicle

_M = mavlink2
AUTOPILOT_COMPONENT = _M.MAV_COMP_ID_AUTOPILOT1
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: arm/disarm without checks
# a command's reply: the COMMAND_ACK's result, and what to send after the ACK (a requested message)
CommandReply = tuple[CommandResult, Callable[[], None] | None]


@dataclass
class ProtocolStats:
    messages_in: int = 0
    commands: int = 0
    unsupported_commands: list[int] = field(default_factory=list)
    invalid_setpoints: int = 0
    handler_errors: int = 0


class Px4Protocol:
    """Answers what arrives on the vehicle's links, acting through its commander and telemetry."""

    def __init__(self, vehicle: MavlinkSimVehicle, mav: mavlink2.MAVLink) -> None:
        self.vehicle = vehicle
        self.mav = mav
        self.sysid = vehicle.options.sysid
        self.ignore_setpoints = vehicle.options.ignore_setpoints
        self.stats = ProtocolStats()
        self.setpoint_arrivals: collections.deque[float] = collections.deque(maxlen=1_000_000)
        # the thrust field of each, as sent (float32): it tells the app's own setpoints from MAVSDK's
        # 20 Hz repeats of the last one, for the call-to-arrival benchmark
        self.setpoint_thrusts: collections.deque[float] = collections.deque(maxlen=1_000_000)
        self.setpoint_count = 0
        self.setpoints_dropped = 0

    # --- dispatch ------------------------------------------------------------------------------
    def on_message(self, msg: Any, arrival_s: float) -> None:
        """One message off a link, with its arrival time (``time.monotonic()``)."""
        self.stats.messages_in += 1
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return
        try:
            handler(self, msg, arrival_s)
        except Exception as exc:  # a message the vehicle cannot digest must not stop it
            self.stats.handler_errors += 1
            self._event(SEVERITY_CRITICAL, f"Internal error on {msg.get_type()}: {type(exc).__name__}: {exc}")
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                self._ack(msg, MAV_RESULT_FAILED)

    def _for_me(self, msg: Any) -> bool:
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, AUTOPILOT_COMPONENT)

    def _event(self, severity: int, text: str) -> None:
        self.vehicle.commander.events.append(Event(self.vehicle.now_s(), severity, text))

    def _refuse(self, result: int, text: str) -> CommandResult:
        self._event(SEVERITY_CRITICAL, text)
        return CommandResult(result, text)

    def _ack(self, msg: Any, result: int) -> None:
        self.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    # --- setpoints -----------------------------------------------------------------------------
    def _on_setpoint(self, msg: Any, arrival_s: float) -> None:
        if not self._for_me(msg):
            return
        if self.ignore_setpoints:
            self.setpoints_dropped += 1  # the fault injection: as if it never arrived
            return
        sp = decode_setpoint(msg)
        if sp is None:
            self.stats.invalid_setpoints += 1
            return
        self.setpoint_arrivals.append(arrival_s)
        self.setpoint_thrusts.append(float(getattr(msg, "thrust", math.nan)))
        self.setpoint_count += 1
        self.vehicle.commander.on_setpoint(arrival_s - self.vehicle.boot_monotonic_s, sp)

    # --- commands ------------------------------------------------------------------------------
    def _on_command_long(self, msg: Any, arrival_s: float) -> None:
        self._on_command(
            msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        )

    def _on_command_int(self, msg: Any, arrival_s: float) -> None:
        self._on_command(
            msg, (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        )

    def _on_command(self, msg: Any, params: tuple[float, ...]) -> None:
        if not self._for_me(msg):
            return
        self.stats.commands += 1
        handler = self._commands.get(msg.command)
        after: Callable[[], None] | None = None
        if handler is None:
            self.stats.unsupported_commands.append(msg.command)
            result = CommandResult(MAV_RESULT_UNSUPPORTED)
        else:
            result, after = handler(self, params)
        self._ack(msg, result.result)
        if after is not None:
            after()  # the message a request asked for, after its ACK (as PX4 does)

    def _cmd_arm_disarm(self, p: tuple[float, ...]) -> CommandReply:
        force = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
        v = self.vehicle
        if p[0] == 1.0:
            return v.commander.arm(v.now_s(), v.state, force=force), None
        if p[0] == 0.0:
            return v.commander.disarm(v.now_s(), force=force), None
        return self._refuse(MAV_RESULT_DENIED, f"ARM_DISARM param1 {p[0]}: expected 0 or 1"), None

    def _cmd_set_mode(self, p: tuple[float, ...]) -> CommandReply:
        if not (math.isfinite(p[0]) and math.isfinite(p[1])):
            return self._refuse(MAV_RESULT_DENIED, "Mode change denied: no mode given"), None
        base, main = int(p[0]), round(p[1])
        sub = round(p[2]) if math.isfinite(p[2]) else 0
        if not base & _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._refuse(MAV_RESULT_DENIED, f"Mode change denied: base mode {base}, not custom"), None
        mode = flight_mode_of(main, sub)
        if mode is None:
            return self._refuse(MAV_RESULT_DENIED, f"Mode {px4_mode_name(main, sub)} unavailable here"), None
        v = self.vehicle
        now = v.now_s()
        result = v.commander.set_mode(now, v.state, mode)
        if result.accepted and mode is FlightMode.OFFBOARD and v.wind.key(now):
            self._event(SEVERITY_INFO, f"Wind time 0: offboard start, {now:.3f} s after boot")
        return result, None

    def _cmd_takeoff(self, p: tuple[float, ...]) -> CommandReply:
        v = self.vehicle
        home_amsl_m = v.options.origin[2] + float(v.commander.home_enu_m[2])
        alt = p[6] - home_amsl_m if math.isfinite(p[6]) else None
        return v.commander.takeoff(v.now_s(), v.state, alt), None

    def _cmd_land(self, p: tuple[float, ...]) -> CommandReply:
        v = self.vehicle
        return v.commander.land(v.now_s(), v.state), None

    def _cmd_return(self, p: tuple[float, ...]) -> CommandReply:
        v = self.vehicle
        return v.commander.return_home(v.now_s(), v.state), None

    def _cmd_request_message(self, p: tuple[float, ...]) -> CommandReply:
        if not math.isfinite(p[0]):
            return CommandResult(MAV_RESULT_DENIED), None
        return self._request(round(p[0]))

    def _cmd_home(self, p: tuple[float, ...]) -> CommandReply:
        return self._request(_M.MAVLINK_MSG_ID_HOME_POSITION)

    def _cmd_capabilities(self, p: tuple[float, ...]) -> CommandReply:
        return self._request(_M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _request(self, msg_id: int) -> CommandReply:
        v = self.vehicle
        if msg_id not in REQUESTABLE:
            return CommandResult(MAV_RESULT_DENIED), None
        if msg_id == _M.MAVLINK_MSG_ID_HOME_POSITION and not v.commander.ready(v.now_s()):
            return CommandResult(MAV_RESULT_TEMPORARILY_REJECTED), None  # no home before a position
        return CommandResult(MAV_RESULT_ACCEPTED), lambda: v.telemetry.send(msg_id, v.snapshot())

    def _cmd_set_interval(self, p: tuple[float, ...]) -> CommandReply:
        v = self.vehicle
        ok = math.isfinite(p[0]) and v.telemetry.set_interval(round(p[0]), p[1], v.now_s())
        return CommandResult(MAV_RESULT_ACCEPTED if ok else MAV_RESULT_DENIED), None

    def _cmd_get_interval(self, p: tuple[float, ...]) -> CommandReply:
        if not math.isfinite(p[0]):
            return CommandResult(MAV_RESULT_DENIED), None
        msg_id = round(p[0])
        interval = self.vehicle.telemetry.interval_us(msg_id)
        return CommandResult(MAV_RESULT_ACCEPTED), lambda: self.mav.message_interval_send(msg_id, interval)

    _commands: ClassVar[dict[int, Callable[[Px4Protocol, tuple[float, ...]], CommandReply]]] = {
        _M.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        _M.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        _M.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        _M.MAV_CMD_NAV_LAND: _cmd_land,
        _M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_return,
        _M.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        _M.MAV_CMD_GET_HOME_POSITION: _cmd_home,
        _M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_capabilities,
        _M.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
        _M.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
    }

    # --- parameters, pings, missions -----------------------------------------------------------
    def _send_param(self, name: str) -> None:
        params = self.vehicle.params
        d = params.definition(name)
        self.mav.param_value_send(
            name.encode("ascii"), params.wire_value(name), d.mav_type, len(params), params.index(name)
        )

    def _on_param_request_list(self, msg: Any, arrival_s: float) -> None:
        if self._for_me(msg):
            for name in self.vehicle.params.names:
                self._send_param(name)

    def _on_param_request_read(self, msg: Any, arrival_s: float) -> None:
        if not self._for_me(msg):
            return
        params = self.vehicle.params
        with contextlib.suppress(ParamError):  # PX4 stays silent about parameters it does not have
            self._send_param(params.name_at(msg.param_index) if msg.param_index >= 0 else _name(msg.param_id))

    def _on_param_set(self, msg: Any, arrival_s: float) -> None:
        if not self._for_me(msg):
            return
        params, name = self.vehicle.params, _name(msg.param_id)
        try:
            value = params.set(name, params.from_wire(name, msg.param_value, msg.param_type))
        except ParamError as exc:
            self._refuse(MAV_RESULT_DENIED, f"Param set denied: {exc}")
            with contextlib.suppress(ParamError):
                self._send_param(name)  # the unchanged value, as PX4 answers a refused set
            return
        self._event(SEVERITY_INFO, f"{name} = {value:g}")
        self._send_param(name)

    def _on_ping(self, msg: Any, arrival_s: float) -> None:
        if msg.target_system == 0:  # a request: answer its sender
            self.mav.ping_send(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_timesync(self, msg: Any, arrival_s: float) -> None:
        if msg.tc1 == 0:
            self.mav.timesync_send(int(self.vehicle.now_s() * 1e9), msg.ts1)

    def _on_mission_request_list(self, msg: Any, arrival_s: float) -> None:
        if self._for_me(msg):
            self.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type)

    _handlers: ClassVar[dict[str, Callable[[Px4Protocol, Any, float], None]]] = {
        "SET_ATTITUDE_TARGET": _on_setpoint,
        "SET_POSITION_TARGET_LOCAL_NED": _on_setpoint,
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "PING": _on_ping,
        "TIMESYNC": _on_timesync,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
    }


def _name(raw: str | bytes) -> str:
    text = raw.decode("ascii", errors="replace") if isinstance(raw, bytes) else raw
    return text.split("\0", 1)[0]


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def decode_setpoint(msg: Any) -> OffboardSetpoint | None:
    """SET_ATTITUDE_TARGET / SET_POSITION_TARGET_LOCAL_NED -> a setpoint; None if not flyable here."""
    if msg.get_type() == "SET_ATTITUDE_TARGET":
        return _decode_attitude_target(msg)
    mask = msg.type_mask
    if msg.coordinate_frame != _M.MAV_FRAME_LOCAL_NED:
        return None
    pos_bits, vel_bits = mask & 0b111, mask & 0b111000
    if pos_bits not in (0, 0b111) or vel_bits not in (0, 0b111000) or (pos_bits and vel_bits):
        return None  # some axes only, or neither position nor velocity
    pos = None if pos_bits else (float(msg.x), float(msg.y), float(msg.z))
    vel = None if vel_bits else (float(msg.vx), float(msg.vy), float(msg.vz))
    yaw = None if mask & _M.POSITION_TARGET_TYPEMASK_YAW_IGNORE else float(msg.yaw)
    if not _finite(*(pos or ()), *(vel or ()), *((yaw,) if yaw is not None else ())):
        return None
    return PositionTarget.from_ned(pos, vel, yaw)


def _decode_attitude_target(msg: Any) -> OffboardSetpoint | None:
    mask = msg.type_mask
    # thrust ignored: NaN, which the commander replaces by the last thrust
    thrust = math.nan if mask & _M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE else float(msg.thrust)
    if math.isinf(thrust):
        return None
    if math.isfinite(thrust):
        thrust = min(max(thrust, 0.0), 1.0)
    if mask & _M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
        rates = (
            0.0 if mask & _M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE else float(msg.body_roll_rate),
            0.0 if mask & _M.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE else float(msg.body_pitch_rate),
            0.0 if mask & _M.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE else float(msg.body_yaw_rate),
        )
        return RateSetpoint(rates, thrust) if _finite(*rates) else None
    q = tuple(float(c) for c in msg.q)
    if not _finite(*q) or not 0.5 < math.sqrt(sum(c * c for c in q)) < 1.5:
        return None
    return AttitudeSetpoint.from_ned_frd((q[0], q[1], q[2], q[3]), thrust)
