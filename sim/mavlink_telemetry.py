"""The simulated vehicle's MAVLink telemetry: what PX4 streams, from the true state, in NED/FRD.

The state arrives in the app's frames (world ENU, body FLU) and is converted here, once per message,
with :mod:`flowdrone_app.core.frames`. Streams and their default rates (Hz), each changeable with
MAV_CMD_SET_MESSAGE_INTERVAL and requestable with MAV_CMD_REQUEST_MESSAGE:

    HEARTBEAT 1, SYS_STATUS 2, ATTITUDE / ATTITUDE_QUATERNION / LOCAL_POSITION_NED / ODOMETRY 50,
    GLOBAL_POSITION_INT 20, GPS_RAW_INT 5, EXTENDED_SYS_STATE 5, VFR_HUD 4, HOME_POSITION 0.5

(AUTOPILOT_VERSION only on request). The local frame's origin is the start on the ground (ENU
(0, 0, 0) = NED (0, 0, 0)); the global position hangs it at a fixed geodetic origin (PX4 SITL's
default, Zurich) on a flat Earth. ``time_boot_ms`` counts from the vehicle's boot. SYS_STATUS reports
every sensor present and enabled, and healthy once the estimator is ready: MAVSDK reads the GPS bit as
global and local position ok and the PREARM_CHECK bit as ``is_armable``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flowdrone_app.core.frames import flu_to_frd, quat_enu_flu_to_ned_frd, quat_to_euler, quat_to_rotmat
from flowdrone_app.core.types import VehicleState
from sim.mavlink_commander import LandedState
from sim.mavlink_px4 import FlightMode

EARTH_RADIUS_M = 6_378_137.0
PX4_SITL_ORIGIN = (47.397742, 8.545594, 488.0)  # lat deg, lon deg, alt m AMSL (PX4 SITL's home)
BATTERY_MV = 16_200  # a full 4S pack
# PX4 v1.15.0 release: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255

_M = mavlink2
SENSORS = (
    _M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | _M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | _M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | _M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | _M.MAV_SYS_STATUS_SENSOR_GPS
    | _M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | _M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | _M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | _M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | _M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | _M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | _M.MAV_SYS_STATUS_AHRS
    | _M.MAV_SYS_STATUS_SENSOR_BATTERY
    | _M.MAV_SYS_STATUS_PREARM_CHECK
)
NEEDS_ESTIMATOR = _M.MAV_SYS_STATUS_SENSOR_GPS | _M.MAV_SYS_STATUS_AHRS | _M.MAV_SYS_STATUS_PREARM_CHECK
CAPABILITIES = (
    _M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | _M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | _M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | _M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | _M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | _M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)

DEFAULT_RATES_HZ: dict[int, float] = {
    _M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    _M.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    _M.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    _M.MAVLINK_MSG_ID_ODOMETRY: 50.0,
    _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 20.0,
    _M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    _M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    _M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
REQUESTABLE = frozenset([*DEFAULT_RATES_HZ, _M.MAVLINK_MSG_ID_AUTOPILOT_VERSION])
# the shortest stream interval: PX4's MAVLink main loop runs at most every 1.5 ms (MAVLINK_MIN_INTERVAL)
# and sends a stream at most once a loop
MIN_INTERVAL_S = 0.0015


@dataclass(frozen=True, slots=True)
class Snapshot:
    """What the telemetry reports, at one instant (``t_s``: seconds since boot)."""

    t_s: float
    state: VehicleState
    armed: bool
    mode: FlightMode
    landed_state: LandedState
    ready: bool
    home_enu_m: np.ndarray
    thrust_norm: float


class _Ned:
    """The snapshot's state in PX4's frames, computed once."""

    def __init__(self, st: VehicleState) -> None:
        p, v = st.pos_enu_m, st.vel_enu_m_s
        self.pos = (float(p[1]), float(p[0]), -float(p[2]))
        self.vel = (float(v[1]), float(v[0]), -float(v[2]))
        q = quat_enu_flu_to_ned_frd(st.quat_enu_flu)
        self.q = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        self.euler = quat_to_euler(q)
        r = flu_to_frd(st.rate_flu_rad_s)
        self.rate = (float(r[0]), float(r[1]), float(r[2]))
        # velocity in body FRD: R(q)^T v_ned
        vb = quat_to_rotmat(q).T @ np.array(self.vel)
        self.vel_body = (float(vb[0]), float(vb[1]), float(vb[2]))


class Telemetry:
    """Streams the snapshot's messages at their rates through ``mav`` (a pymavlink ``MAVLink``)."""

    def __init__(self, mav: mavlink2.MAVLink, origin: tuple[float, float, float] = PX4_SITL_ORIGIN) -> None:
        self.mav = mav
        self.lat0_deg, self.lon0_deg, self.alt0_m = origin
        self._interval_s = {mid: 1.0 / hz for mid, hz in DEFAULT_RATES_HZ.items()}
        self._next_s = dict.fromkeys(self._interval_s, 0.0)
        self._senders: dict[int, Callable[[Snapshot, _Ned], None]] = {
            _M.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            _M.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            _M.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            _M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            _M.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            _M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            _M.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            _M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            _M.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            _M.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            _M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self.sent = 0

    # --- rates ---------------------------------------------------------------------------------
    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL as PX4's mavlink_receiver takes it; False (PX4: FAILED) for the
        heartbeat, whose rate is fixed, and for a message that is not streamed.

        Below -1e-5 us (-1, -inf) stops the stream, and so does +inf (PX4's rate 1e6 / inf = 0); above
        1e-5 us it is the interval, at least :data:`MIN_INTERVAL_S`; anything else (0, NaN) restores the
        default rate (PX4's ``else`` branch, where NaN also lands).
        """
        if msg_id == _M.MAVLINK_MSG_ID_HEARTBEAT or msg_id not in DEFAULT_RATES_HZ:
            return False
        if interval_us < -1e-5 or interval_us == math.inf:
            self._interval_s.pop(msg_id, None)
            self._next_s.pop(msg_id, None)
            return True
        if interval_us > 1e-5:
            interval = max(interval_us * 1e-6, MIN_INTERVAL_S)
        else:
            interval = 1.0 / DEFAULT_RATES_HZ[msg_id]
        self._interval_s[msg_id] = interval
        self._next_s[msg_id] = now_s
        return True

    def interval_us(self, msg_id: int) -> int:
        """For MESSAGE_INTERVAL: the interval, -1 when stopped, 0 when not available."""
        if msg_id in self._interval_s:
            return round(self._interval_s[msg_id] * 1e6)
        return -1 if msg_id in DEFAULT_RATES_HZ else 0

    def next_due_s(self) -> float:
        return min(self._next_s.values(), default=math.inf)

    def emit_due(self, now_s: float, snapshot: Callable[[], Snapshot]) -> None:
        """Send every stream whose time has come (the snapshot is taken only if one has)."""
        due = [mid for mid, t in self._next_s.items() if t <= now_s]
        if not due:
            return
        snap = snapshot()
        ned = _Ned(snap.state)
        for mid in due:
            self._senders[mid](snap, ned)
            self.sent += 1
            nxt = self._next_s[mid] + self._interval_s[mid]
            self._next_s[mid] = (
                nxt if nxt > now_s else now_s + self._interval_s[mid]
            )  # no bursts after a stall

    def send(self, msg_id: int, snap: Snapshot) -> bool:
        """Send one message now (MAV_CMD_REQUEST_MESSAGE); False if this vehicle has no such message."""
        sender = self._senders.get(msg_id)
        if sender is None:
            return False
        sender(snap, _Ned(snap.state))
        self.sent += 1
        return True

    # --- geodesy -------------------------------------------------------------------------------
    def enu_of_global(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """(east, north) m of a latitude and longitude, on the same flat Earth as the telemetry."""
        north = math.radians(lat_deg - self.lat0_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - self.lon0_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat0_deg))
        return east, north

    def _geo(self, north_m: float, east_m: float) -> tuple[int, int]:
        lat = self.lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon = self.lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0_deg))))
        return round(lat * 1e7), round(lon * 1e7)

    # --- messages ------------------------------------------------------------------------------
    def heartbeat(self, snap: Snapshot) -> None:
        self._heartbeat(snap, None)

    def _heartbeat(self, snap: Snapshot, ned: _Ned | None) -> None:
        base = _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _M.MAV_MODE_FLAG_STABILIZE_ENABLED
        base |= _M.MAV_MODE_FLAG_GUIDED_ENABLED
        if snap.mode is not FlightMode.OFFBOARD:
            base |= _M.MAV_MODE_FLAG_AUTO_ENABLED
        if snap.armed:
            base |= _M.MAV_MODE_FLAG_SAFETY_ARMED
        status = _M.MAV_STATE_ACTIVE if snap.armed else _M.MAV_STATE_STANDBY
        self.mav.heartbeat_send(
            _M.MAV_TYPE_QUADROTOR, _M.MAV_AUTOPILOT_PX4, base, snap.mode.custom_mode, status
        )

    def _sys_status(self, snap: Snapshot, ned: _Ned) -> None:
        health = SENSORS if snap.ready else SENSORS & ~NEEDS_ESTIMATOR
        self.mav.sys_status_send(SENSORS, SENSORS, health, 250, BATTERY_MV, -1, 100, 0, 0, 0, 0, 0, 0)

    def _attitude(self, snap: Snapshot, ned: _Ned) -> None:
        r, p, y = ned.euler
        self.mav.attitude_send(_ms(snap.t_s), r, p, y, *ned.rate)

    def _attitude_quaternion(self, snap: Snapshot, ned: _Ned) -> None:
        self.mav.attitude_quaternion_send(_ms(snap.t_s), *ned.q, *ned.rate)

    def _local_position(self, snap: Snapshot, ned: _Ned) -> None:
        self.mav.local_position_ned_send(_ms(snap.t_s), *ned.pos, *ned.vel)

    def _odometry(self, snap: Snapshot, ned: _Ned) -> None:
        unknown = [math.nan] + [0.0] * 20  # first element NaN: covariance unknown
        self.mav.odometry_send(
            _us(snap.t_s),
            _M.MAV_FRAME_LOCAL_NED,
            _M.MAV_FRAME_BODY_FRD,
            *ned.pos,
            ned.q,
            *ned.vel_body,
            *ned.rate,
            unknown,
            unknown,
            0,
            _M.MAV_ESTIMATOR_TYPE_AUTOPILOT,
            100,
        )

    def _global_position(self, snap: Snapshot, ned: _Ned) -> None:
        n, e, d = ned.pos
        lat, lon = self._geo(n, e)
        home_up = float(snap.home_enu_m[2])
        vn, ve, vd = ned.vel
        self.mav.global_position_int_send(
            _ms(snap.t_s),
            lat,
            lon,
            round((self.alt0_m - d) * 1000),
            round((-d - home_up) * 1000),
            _cm_s(vn),
            _cm_s(ve),
            _cm_s(vd),
            _cdeg(ned.euler[2]),
        )

    def _gps_raw(self, snap: Snapshot, ned: _Ned) -> None:
        n, e, d = ned.pos
        lat, lon = self._geo(n, e)
        vn, ve, _ = ned.vel
        fix = _M.GPS_FIX_TYPE_3D_FIX if snap.ready else _M.GPS_FIX_TYPE_NO_FIX
        cog = _cdeg(math.atan2(ve, vn)) if math.hypot(vn, ve) > 0.1 else 65535
        self.mav.gps_raw_int_send(
            _us(snap.t_s), fix, lat, lon, round((self.alt0_m - d) * 1000), 70, 100,
            min(round(math.hypot(vn, ve) * 100), 65534), cog, 14,
        )  # fmt: skip

    def _extended_sys_state(self, snap: Snapshot, ned: _Ned) -> None:
        self.mav.extended_sys_state_send(_M.MAV_VTOL_STATE_UNDEFINED, int(snap.landed_state))

    def _vfr_hud(self, snap: Snapshot, ned: _Ned) -> None:
        vn, ve, vd = ned.vel
        heading = round(math.degrees(ned.euler[2])) % 360
        throttle = round(100 * min(max(snap.thrust_norm, 0.0), 1.0))
        self.mav.vfr_hud_send(
            math.hypot(vn, ve), math.hypot(vn, ve), heading, throttle, self.alt0_m - ned.pos[2], -vd
        )

    def _home_position(self, snap: Snapshot, ned: _Ned | None) -> None:
        if not snap.ready:
            return  # no home before the estimator has a position
        h = snap.home_enu_m
        north, east, up = float(h[1]), float(h[0]), float(h[2])
        lat, lon = self._geo(north, east)
        self.mav.home_position_send(
            lat, lon, round((self.alt0_m + up) * 1000), north, east, -up, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
            _us(snap.t_s),
        )  # fmt: skip

    def _autopilot_version(self, snap: Snapshot, ned: _Ned | None) -> None:
        self.mav.autopilot_version_send(
            CAPABILITIES, FLIGHT_SW_VERSION, FLIGHT_SW_VERSION, 0, 0,
            b"flowdrn\0", b"\0" * 8, b"\0" * 8, 0, 0, 0x46444D00 + self.mav.srcSystem,
        )  # fmt: skip

    def statustext(self, severity: int, text: str, text_id: int) -> None:
        """STATUSTEXT, in 50-character chunks (MAVLink 2 ``id`` / ``chunk_seq``) when longer."""
        raw = text.encode("ascii", errors="replace")
        if len(raw) <= 50:
            self.mav.statustext_send(severity, raw)
            return
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # a full last chunk needs an empty one to end the text
        for seq, chunk in enumerate(chunks):
            self.mav.statustext_send(severity, chunk, text_id, seq)


def _ms(t_s: float) -> int:
    return int(t_s * 1000) & 0xFFFFFFFF


def _us(t_s: float) -> int:
    return int(t_s * 1e6)


def _cm_s(v_m_s: float) -> int:
    return max(-32767, min(32767, round(v_m_s * 100)))


def _cdeg(angle_rad: float) -> int:
    return round(math.degrees(angle_rad) * 100) % 36000
