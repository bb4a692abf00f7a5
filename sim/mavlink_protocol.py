"""The simulated vehicle's side of the MAVLink conversation: commands, setpoints, parameters, pings.

Each incoming message is handled as it arrives (the physics runs in the same event loop, so nothing
is shared across threads). What PX4 answers, as far as a companion computer or ground station sees:

* COMMAND_LONG / COMMAND_INT, each answered with exactly one COMMAND_ACK to its sender:
  COMPONENT_ARM_DISARM (param2 21196 forces), DO_SET_MODE (PX4 custom modes, decoded as PX4's Commander
  does by :func:`decode_mode_request`: Hold, Takeoff, Land, Return, Offboard, Position are flown; other
  modes TEMPORARILY_REJECTED), NAV_TAKEOFF (param7 = altitude AMSL; NaN: MIS_TAKEOFF_ALT; never below
  the current altitude), NAV_LAND, NAV_RETURN_TO_LAUNCH, DO_REPOSITION (with the change-mode flag: Hold
  at the position given, NaN keeps the current; without it UNSUPPORTED, as PX4),
  REQUEST_MESSAGE / GET_HOME_POSITION / REQUEST_AUTOPILOT_CAPABILITIES (ACK, then the message; an
  unknown message DENIED; HOME_POSITION TEMPORARILY_REJECTED before the estimator is ready),
  SET_MESSAGE_INTERVAL (FAILED for the heartbeat and unknown messages, as PX4) / GET_MESSAGE_INTERVAL
  (and REQUEST_MESSAGE of MESSAGE_INTERVAL); anything else UNSUPPORTED. A refusal also goes out as a
  STATUSTEXT saying why. As PX4's mavlink_receiver: COMMAND_INT carries latitude and longitude as
  degrees * 1e7 in x, y (both INT32_MAX: not given, NaN) and is DENIED when x and y both hold NaN's bit
  pattern; a COMMAND_LONG whose param5 and param6 are both INT32_MAX as floats is DENIED.
* SET_MODE (message #11, what QGroundControl sends on PX4 for Land, Return, Hold): decoded and applied
  as DO_SET_MODE is; PX4 turns it into a DO_SET_MODE command, so its Commander's answer goes out as a
  COMMAND_ACK for MAV_CMD_DO_SET_MODE (176), and the heartbeat shows the new mode at once.
* SET_ATTITUDE_TARGET (body rates FRD rad/s + thrust 0..1 with the attitude ignored, as MAVSDK's
  AttitudeRate sends with type_mask 128; or an attitude quaternion NED/FRD + thrust) and
  SET_POSITION_TARGET_LOCAL_NED (position, position + velocity, or velocity, in MAV_FRAME_LOCAL_NED):
  each one's arrival (``time.monotonic()``) is recorded in :attr:`Px4Protocol.setpoint_arrivals`.
  Link faults (``--inject-fault link:TYPE@T:S``, :class:`LinkFaults`) act on these setpoints only: they
  are dropped or delayed before the commander sees them; heartbeats, commands and telemetry are not.
* PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET (:mod:`sim.mavlink_params`), PING, TIMESYNC,
  and MISSION_REQUEST_LIST (answered with an empty plan: this vehicle flies no missions).

Messages addressed to another system or component are ignored, as are the types not listed.
"""

from __future__ import annotations

import collections
import contextlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from flowdrone_app.core.faults import LINK_DELAY_S, Fault
from flowdrone_app.core.types import VehicleState
from sim.mavlink_commander import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
    SEVERITY_CRITICAL,
    SEVERITY_INFO,
    SEVERITY_WARNING,
    AttitudeSetpoint,
    CommandResult,
    Commander,
    Event,
    OffboardSetpoint,
    PositionTarget,
    RateSetpoint,
)
from sim.mavlink_params import ParamError, ParamTable
from sim.mavlink_px4 import FlightMode, Px4MainMode, decode_custom_mode, px4_mode_name
from sim.mavlink_telemetry import REQUESTABLE, Snapshot, Telemetry
from sim.mavlink_wind import KeyedWind


class VehicleOptions(Protocol):
    """What the protocol reads of the vehicle's options (``sim.mavlink_vehicle.SimVehicleOptions``)."""

    sysid: int
    ignore_setpoints: bool
    faults: tuple[Fault, ...]
    origin: tuple[float, float, float]  # lat deg, lon deg, alt m AMSL of ENU (0, 0, 0)


class ProtocolHost(Protocol):
    """What the protocol needs of the vehicle it speaks for (``sim.mavlink_vehicle.MavlinkSimVehicle``):
    typed here, so that the protocol does not import the vehicle that imports it."""

    options: VehicleOptions
    params: ParamTable
    boot_monotonic_s: float
    wind: KeyedWind

    @property
    def commander(self) -> Commander: ...

    @property
    def telemetry(self) -> Telemetry: ...

    @property
    def state(self) -> VehicleState: ...

    @property
    def estimated_state(self) -> VehicleState: ...

    def now_s(self) -> float: ...

    def snapshot(self) -> Snapshot: ...


_M = mavlink2
AUTOPILOT_COMPONENT = _M.MAV_COMP_ID_AUTOPILOT1
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: arm/disarm without checks
INT32_MAX = 2**31 - 1  # COMMAND_INT x, y: not given
NAN_AS_INT = 0x7FF80000  # a float NaN's bits sent as an int32 (PX4: DENIED)
# COMMAND_LONG param5 and param6 this close to float32(INT32_MAX): a COMMAND_INT's "not given" sent in a
# COMMAND_LONG (PX4: DENIED); float32's neighbours of 2**31
_INT32_MAX_AS_FLOAT = (2147483520.0, 2147483904.0)
REPOSITION_CHANGE_MODE = 1  # MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, the only flag PX4 takes
# a command's reply: the COMMAND_ACK's result, and what to send after the ACK (a requested message)
CommandReply = tuple[CommandResult, Callable[[], None] | None]


@dataclass
class ProtocolStats:
    messages_in: int = 0
    commands: int = 0
    unsupported_commands: list[int] = field(default_factory=list)
    invalid_setpoints: int = 0
    handler_errors: int = 0
    set_mode_messages: int = 0
    acks: int = 0


_LINK_EFFECT = {
    "off": "every setpoint dropped",
    "delayed": f"setpoints reach the rate loop {LINK_DELAY_S:g} s late",
    "intermittent": "every other setpoint dropped",
}


@dataclass
class LinkFaultRecord:
    """One link fault and what it did: setpoints that arrived while it was active, dropped, delayed."""

    fault: Fault
    seen: int = 0
    dropped: int = 0
    delayed: int = 0
    started: bool = False
    ended: bool = False
    _parity: int = field(default=0, repr=False)  # intermittent: drops the 1st, 3rd, ... of its window

    def summary(self) -> str:
        if self.fault.kind == "delayed":
            return f"{self.delayed} setpoints delayed {LINK_DELAY_S:g} s"
        return f"{self.dropped} of {self.seen} setpoints dropped"


class LinkFaults:
    """``link:off`` / ``link:delayed`` / ``link:intermittent`` on the incoming setpoints.

    Times are s since boot; a fault's T counts from :attr:`t0_s`, the first OFFBOARD entry (the app's
    mission time 0, also wind time 0); before it no fault is active. While faults overlap, off drops
    everything, intermittent drops every other setpoint, delayed delays what is not dropped.

    A delayed setpoint is queued with its release time (arrival + :data:`LINK_DELAY_S`) and handed on
    in order when it is due (:meth:`due`, every physics step): the commander, so its offboard-loss
    timer, sees it then, as PX4 would. After the fault, setpoints still wait behind the queued ones
    (a link's latency drains; nothing overtakes), then flow at once again. ``emit(t_s, text)`` hears of
    each fault's start and end.
    """

    def __init__(self, faults: Sequence[Fault], emit: Callable[[float, str], None]) -> None:
        self.records = [LinkFaultRecord(f) for f in faults]
        self.emit = emit
        self.t0_s: float | None = None
        self.dropped = 0
        self.delayed = 0
        self._queue: collections.deque[tuple[float, OffboardSetpoint, float]] = collections.deque()
        self._last_release_s = -math.inf

    @property
    def queued(self) -> int:
        return len(self._queue)

    def phase(self, t_s: float) -> None:
        """Announce the faults that started or ended by ``t_s`` (once each, stamped with their own time)."""
        if self.t0_s is None:
            return
        mission_t = t_s - self.t0_s
        for r in self.records:
            f = r.fault
            if not r.started and mission_t >= f.at_s:
                r.started = True
                self.emit(
                    self.t0_s + f.at_s,
                    f"Fault injection: {f.text} started ({_LINK_EFFECT[f.kind]} for {f.for_s:g} s)",
                )
            if r.started and not r.ended and mission_t >= f.at_s + f.for_s:
                r.ended = True
                self.emit(self.t0_s + f.at_s + f.for_s, f"Fault injection: {f.text} over: {r.summary()}")

    def admit(self, t_s: float) -> float | None:
        """A setpoint arrived at ``t_s``: None if the link loses it, else when it reaches the rate loop."""
        self.phase(t_s)
        release_s = t_s
        if self.t0_s is not None:
            mission_t = t_s - self.t0_s
            active = [r for r in self.records if r.fault.active(mission_t)]
            for r in active:
                r.seen += 1
            lost = next((r for r in active if r.fault.kind == "off"), None)
            if lost is None:
                for r in active:
                    if r.fault.kind == "intermittent":
                        r._parity ^= 1
                        if r._parity and lost is None:
                            lost = r
            if lost is not None:
                lost.dropped += 1
                self.dropped += 1
                return None
            late = next((r for r in active if r.fault.kind == "delayed"), None)
            if late is not None:
                late.delayed += 1
                self.delayed += 1
                release_s = t_s + LINK_DELAY_S
        if self._queue:  # nothing overtakes what is still on its way
            release_s = max(release_s, self._last_release_s)
        return release_s

    def hold(self, release_s: float, setpoint: OffboardSetpoint, thrust: float) -> None:
        self._queue.append((release_s, setpoint, thrust))
        self._last_release_s = release_s

    def due(self, t_s: float) -> list[tuple[float, OffboardSetpoint, float]]:
        """The queued setpoints due by ``t_s``, in order: (release time, setpoint, thrust as sent)."""
        self.phase(t_s)
        out = []
        q = self._queue
        while q and q[0][0] <= t_s:
            out.append(q.popleft())
        return out


class Px4Protocol:
    """Answers what arrives on the vehicle's links, acting through its commander and telemetry."""

    def __init__(self, vehicle: ProtocolHost, mav: mavlink2.MAVLink) -> None:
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
        self.setpoints_dropped = 0  # by --ignore-setpoints or a link fault
        faults = vehicle.options.faults
        self.link_faults: LinkFaults | None = LinkFaults(faults, self._fault_event) if faults else None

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
            self._internal_error(msg, exc)  # a command's FAILED (if it had no ACK yet) is _on_command's

    def _internal_error(self, msg: Any, exc: Exception) -> None:
        self.stats.handler_errors += 1
        self._event(SEVERITY_CRITICAL, f"Internal error on {msg.get_type()}: {type(exc).__name__}: {exc}")

    def _for_me(self, msg: Any) -> bool:
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, AUTOPILOT_COMPONENT)

    def _event(self, severity: int, text: str) -> None:
        self.vehicle.commander.events.append(Event(self.vehicle.now_s(), severity, text))

    def _fault_event(self, t_s: float, text: str) -> None:
        self.vehicle.commander.events.append(Event(t_s, SEVERITY_WARNING, text))

    def _refuse(self, result: int, text: str) -> CommandResult:
        self._event(SEVERITY_CRITICAL, text)
        return CommandResult(result, text)

    def _ack(self, msg: Any, result: int, command: int | None = None) -> None:
        self.stats.acks += 1
        self.mav.command_ack_send(
            msg.command if command is None else command,
            result,
            0,
            0,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )

    # --- setpoints -----------------------------------------------------------------------------
    def _on_setpoint(self, msg: Any, arrival_s: float) -> None:
        if not self._for_me(msg):
            return
        if self.ignore_setpoints:
            self.setpoints_dropped += 1  # the fault injection: as if it never arrived
            return
        t_s = arrival_s - self.vehicle.boot_monotonic_s
        faults = self.link_faults
        release_s = t_s
        if faults is not None:
            admitted = faults.admit(t_s)
            if admitted is None:
                self.setpoints_dropped += 1  # a link fault lost it
                return
            release_s = admitted
        sp = decode_setpoint(msg)
        if sp is None:
            self.stats.invalid_setpoints += 1
            return
        thrust = float(getattr(msg, "thrust", math.nan))
        if faults is not None and release_s > t_s:
            faults.hold(release_s, sp, thrust)  # released by release_setpoints(), every physics step
            return
        self._deliver(t_s, arrival_s, sp, thrust)

    def release_setpoints(self, t_s: float) -> None:
        """Hand the delayed setpoints due by ``t_s`` (s since boot) on to the commander; announce the
        link faults that start or end. The vehicle calls it before each physics step."""
        if self.link_faults is not None:
            for release_s, sp, thrust in self.link_faults.due(t_s):
                self._deliver(release_s, self.vehicle.boot_monotonic_s + release_s, sp, thrust)

    def _deliver(self, t_s: float, arrival_s: float, sp: OffboardSetpoint, thrust: float) -> None:
        """A setpoint reaches the rate loop at ``t_s`` (s since boot; ``time.monotonic()`` ``arrival_s``):
        recorded (a delayed one when it is released), counted, flown."""
        self.setpoint_arrivals.append(arrival_s)
        self.setpoint_thrusts.append(thrust)
        self.setpoint_count += 1
        self.vehicle.commander.on_setpoint(t_s, sp)

    # --- commands ------------------------------------------------------------------------------
    def _on_command_long(self, msg: Any, arrival_s: float) -> None:
        if not self._for_me(msg):
            return
        lo, hi = _INT32_MAX_AS_FLOAT
        if lo <= msg.param5 <= hi and lo <= msg.param6 <= hi:
            self.stats.commands += 1
            self._event(SEVERITY_CRITICAL, f"Command {msg.command} denied: param5/param6 are INT32_MAX")
            self._ack(msg, MAV_RESULT_DENIED)  # PX4: a COMMAND_INT's "not given" in a COMMAND_LONG
            return
        self._on_command(
            msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        )

    def _on_command_int(self, msg: Any, arrival_s: float) -> None:
        if not self._for_me(msg):
            return
        if msg.x == NAN_AS_INT and msg.y == NAN_AS_INT:
            self.stats.commands += 1
            self._event(SEVERITY_CRITICAL, f"Command {msg.command} denied: x/y hold a NaN sent as an int")
            self._ack(msg, MAV_RESULT_DENIED)
            return
        if msg.x == INT32_MAX and msg.y == INT32_MAX:
            lat, lon = math.nan, math.nan
        else:
            lat, lon = msg.x / 1e7, msg.y / 1e7
        self._on_command(msg, (msg.param1, msg.param2, msg.param3, msg.param4, lat, lon, float(msg.z)))

    def _on_command(self, msg: Any, params: tuple[float, ...]) -> None:
        """Exactly one COMMAND_ACK: the handler's result, or FAILED if it raised; a failure in what is
        sent after the ACK (a requested message) is counted and reported, never ACKed again."""
        self.stats.commands += 1
        handler = self._commands.get(msg.command)
        after: Callable[[], None] | None = None
        if handler is None:
            self.stats.unsupported_commands.append(msg.command)
            result = CommandResult(MAV_RESULT_UNSUPPORTED)
        else:
            try:
                result, after = handler(self, params)
            except Exception as exc:
                self._internal_error(msg, exc)
                result, after = CommandResult(MAV_RESULT_FAILED), None
        self._ack(msg, result.result)
        if after is not None:
            try:
                after()  # the message a request asked for, after its ACK (as PX4 does)
            except Exception as exc:
                self._internal_error(msg, exc)

    def _cmd_arm_disarm(self, p: tuple[float, ...]) -> CommandReply:
        force = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
        v = self.vehicle
        if p[0] == 1.0:
            return v.commander.arm(v.now_s(), v.estimated_state, force=force), None
        if p[0] == 0.0:
            return v.commander.disarm(v.now_s(), force=force), None
        return self._refuse(MAV_RESULT_DENIED, f"ARM_DISARM param1 {p[0]}: expected 0 or 1"), None

    def _cmd_set_mode(self, p: tuple[float, ...]) -> CommandReply:
        return self.apply_mode(_uint8(p[0]), _uint8(p[1]), _uint8(p[2])), None

    def _on_set_mode(self, msg: Any, arrival_s: float) -> None:
        """SET_MODE, the message: PX4's mavlink_receiver makes it a DO_SET_MODE command (to any component
        of the target system) and its Commander ACKs that command."""
        if msg.target_system not in (0, self.sysid):
            return
        self.stats.set_mode_messages += 1
        main, sub = decode_custom_mode(msg.custom_mode)
        result = self.apply_mode(msg.base_mode, main, sub)
        self._ack(msg, result.result, command=_M.MAV_CMD_DO_SET_MODE)

    def apply_mode(self, base_mode: int, main: int, sub: int) -> CommandResult:
        """A mode change, from DO_SET_MODE or SET_MODE alike (:func:`decode_mode_request`)."""
        req = decode_mode_request(base_mode, main, sub)
        if req.unavailable:
            return self._refuse(MAV_RESULT_TEMPORARILY_REJECTED, f"Mode {req.unavailable} unavailable here")
        if req.mode is None:
            return CommandResult(MAV_RESULT_ACCEPTED)  # PX4: no mode asked for, nothing changes
        v = self.vehicle
        now = v.now_s()
        result = v.commander.set_mode(now, v.estimated_state, req.mode)
        if result.accepted and req.mode is FlightMode.OFFBOARD and v.wind.key(now):
            self._event(SEVERITY_INFO, f"Wind time 0: offboard start, {now:.3f} s after boot")
            if self.link_faults is not None:
                self.link_faults.t0_s = now  # the faults' mission time 0 too
        return result

    def _home_amsl_m(self) -> float:
        v = self.vehicle
        return v.options.origin[2] + float(v.commander.home_enu_m[2])

    def _cmd_takeoff(self, p: tuple[float, ...]) -> CommandReply:
        v = self.vehicle
        alt = p[6] - self._home_amsl_m() if math.isfinite(p[6]) else None
        return v.commander.takeoff(v.now_s(), v.estimated_state, alt), None

    def _cmd_land(self, p: tuple[float, ...]) -> CommandReply:
        v = self.vehicle
        return v.commander.land(v.now_s(), v.estimated_state), None

    def _cmd_return(self, p: tuple[float, ...]) -> CommandReply:
        v = self.vehicle
        return v.commander.return_home(v.now_s(), v.estimated_state), None

    def _cmd_reposition(self, p: tuple[float, ...]) -> CommandReply:
        """MAV_CMD_DO_REPOSITION as PX4 v1.15: Commander switches to Hold when param2 has the change-mode
        flag (and nothing else: UNSUPPORTED), Navigator then holds at param5/6/7 (lat, lon deg, alt m
        AMSL; NaN: the current one) at param1 m/s (<= 0 or NaN: MPC_XY_CRUISE), heading param4 (rad,
        NED; NaN: kept). Non-finite coordinates count as not given, as PX4_ISFINITE makes them."""
        flags = _uint32(p[1])
        if not flags & REPOSITION_CHANGE_MODE or flags & ~REPOSITION_CHANGE_MODE:
            return CommandResult(MAV_RESULT_UNSUPPORTED), None
        v = self.vehicle
        lat, lon, alt = p[4], p[5], p[6]
        xy, invalid = None, ""
        if math.isfinite(lat) and math.isfinite(lon):
            if -90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0:
                xy = v.telemetry.enu_of_global(lat, lon)
            else:
                invalid = f"latitude {lat:g}, longitude {lon:g} deg are not on Earth"
        z = alt - v.options.origin[2] if math.isfinite(alt) else None
        yaw = math.pi / 2 - p[3] if math.isfinite(p[3]) else None
        speed = p[0] if math.isfinite(p[0]) and p[0] > 0.0 else None
        return v.commander.reposition(v.now_s(), v.estimated_state, xy, z, yaw, speed, invalid), None

    def _cmd_request_message(self, p: tuple[float, ...]) -> CommandReply:
        if not math.isfinite(p[0]):
            return CommandResult(MAV_RESULT_DENIED), None
        msg_id = round(p[0])
        if msg_id == _M.MAVLINK_MSG_ID_MESSAGE_INTERVAL:  # PX4: the interval of the message in param2
            return self._cmd_get_interval(p[1:])
        return self._request(msg_id)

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
        """PX4 answers FAILED when the stream cannot be set (the heartbeat, a message it does not stream,
        a NaN id); the interval itself is never refused (:meth:`Telemetry.set_interval`)."""
        v = self.vehicle
        ok = math.isfinite(p[0]) and v.telemetry.set_interval(round(p[0]), p[1], v.now_s())
        return CommandResult(MAV_RESULT_ACCEPTED if ok else MAV_RESULT_FAILED), None

    def _cmd_get_interval(self, p: tuple[float, ...]) -> CommandReply:
        """ACCEPTED, then MESSAGE_INTERVAL (0: not streamed), as PX4 answers even an unknown id; its
        uint16 message_id field carries the id as C truncates it. A non-finite id is DENIED here."""
        if not math.isfinite(p[0]):
            return CommandResult(MAV_RESULT_DENIED), None
        msg_id = round(p[0])
        interval = self.vehicle.telemetry.interval_us(msg_id)
        return CommandResult(MAV_RESULT_ACCEPTED), lambda: self.mav.message_interval_send(
            msg_id & 0xFFFF, interval
        )

    _commands: ClassVar[dict[int, Callable[[Px4Protocol, tuple[float, ...]], CommandReply]]] = {
        _M.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        _M.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        _M.MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        _M.MAV_CMD_NAV_LAND: _cmd_land,
        _M.MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_return,
        _M.MAV_CMD_DO_REPOSITION: _cmd_reposition,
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
        "SET_MODE": _on_set_mode,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "PING": _on_ping,
        "TIMESYNC": _on_timesync,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
    }


# the main modes PX4's Commander decodes besides those flown here: none of them is (no RC, no pilot)
_OTHER_MAIN_MODES = (Px4MainMode.MANUAL, Px4MainMode.ALTCTL, Px4MainMode.ACRO, Px4MainMode.STABILIZED)


@dataclass(frozen=True, slots=True)
class ModeRequest:
    """What a mode change asks for: the mode to fly, or PX4's name of one this vehicle lacks; neither:
    nothing to change (PX4 answers ACCEPTED and stays)."""

    mode: FlightMode | None
    unavailable: str = ""


def decode_mode_request(base_mode: int, main: int, sub: int) -> ModeRequest:
    """DO_SET_MODE (param1..3) and SET_MODE (base_mode, custom_mode's main and sub mode) alike, as PX4
    v1.15's Commander decodes them (VEHICLE_CMD_DO_SET_MODE).

    With MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: PX4's main mode, and for AUTO its sub mode (0: Mission; one
    PX4 does not know: "Unsupported auto mode"); POSCTL's sub mode 1 is Position Slow, any other is
    Position; OFFBOARD ignores the sub mode; an unknown main mode asks for nothing. Without it, the base
    mode's flags: AUTO -> Mission, MANUAL_INPUT with GUIDED -> Position, with STABILIZE -> Stabilized,
    alone -> Manual; no flag asks for nothing.
    """
    if base_mode & _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        if main == Px4MainMode.OFFBOARD:
            return ModeRequest(FlightMode.OFFBOARD)
        if main == Px4MainMode.POSCTL:
            return ModeRequest(None, "POSITION_SLOW") if sub == 1 else ModeRequest(FlightMode.POSITION)
        if main == Px4MainMode.AUTO:
            if sub == 0:
                return ModeRequest(None, "AUTO_MISSION")
            for mode in FlightMode:
                if mode.value == (Px4MainMode.AUTO, sub):
                    return ModeRequest(mode)
            return ModeRequest(None, px4_mode_name(main, sub))  # Mission, Follow, ..., or unsupported
        if main in _OTHER_MAIN_MODES:
            return ModeRequest(None, px4_mode_name(main, sub))
        return ModeRequest(None)  # a main mode PX4's Commander does not decode (Rattitude, ...)
    if base_mode & _M.MAV_MODE_FLAG_AUTO_ENABLED:
        return ModeRequest(None, "AUTO_MISSION")
    if base_mode & _M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED:
        if base_mode & _M.MAV_MODE_FLAG_GUIDED_ENABLED:
            return ModeRequest(FlightMode.POSITION)
        return ModeRequest(None, "STABILIZED" if base_mode & _M.MAV_MODE_FLAG_STABILIZE_ENABLED else "MANUAL")
    return ModeRequest(None)


def _uint8(v: float) -> int:
    """A command parameter as PX4 casts it to uint8_t (non-finite: 0, as ARM's conversion gives)."""
    return int(v) & 0xFF if math.isfinite(v) else 0


def _uint32(v: float) -> int:
    return int(v) & 0xFFFFFFFF if math.isfinite(v) else 0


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
