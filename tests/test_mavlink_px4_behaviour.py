"""``flowdrone sim-vehicle`` answers as PX4 v1.15 does (issue 15): each case sent over real UDP with
pymavlink (or the real MAVSDK, through the app) and PX4's answer checked. docs/SIM_VEHICLE.md says what
PX4 does in each case and where in PX4's sources it was read.

1. Junk on the link (a 2-byte ``fd ff``, truncated frames, bad CRCs) costs only its own datagram.
2. SET_MODE (message #11, QGroundControl's Land / Return / Hold) is decoded and applied as DO_SET_MODE.
3. MAV_CMD_DO_REPOSITION (QGC's Pause and "go to location") holds at the position given.
4. MAV_CMD_NAV_TAKEOFF with an altitude below the vehicle (MAVProxy's ``takeoff 1.5``) is accepted.
5. Message intervals: FAILED where PX4 fails them; every command is answered by one COMMAND_ACK.
6. The sockets bind to loopback unless ``--bind`` says otherwise.
"""

from __future__ import annotations

import asyncio
import math
import re
import socket
import threading
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from test_mavlink_vehicle import HOLD, NAN7, Gcs, options
from test_mavsdk_vehicle import _request, vehicle_process

from flowdrone_app.app import FlightRequest, fly_sync
from flowdrone_app.config import load_config
from sim.mavlink_commander import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    MAV_RESULT_UNSUPPORTED,
)
from sim.mavlink_link import parse_datagram
from sim.mavlink_protocol import INT32_MAX, NAN_AS_INT, ModeRequest, decode_mode_request
from sim.mavlink_px4 import FlightMode, encode_custom_mode
from sim.mavlink_telemetry import MIN_INTERVAL_S, PX4_SITL_ORIGIN
from sim.mavlink_vehicle import MavlinkSimVehicle, main

M = mavlink2
LAND, RETURN, OFFBOARD = (4, 6), (4, 5), (6, 0)
CUSTOM = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
HOME_AMSL_M = PX4_SITL_ORIGIN[2]  # the vehicle starts on z = 0, at the origin's altitude


def _encoder() -> M.MAVLink:
    return M.MAVLink(None, srcSystem=255, srcComponent=190)


def junk_datagrams() -> list[bytes]:
    """What a jammer sends: the 2-byte start of a 255-byte frame, a truncated frame, a frame with a bad
    CRC, a bad frame glued to nothing, and bytes that are no frame at all."""
    mav = _encoder()
    frame = mav.set_attitude_target_encode(0, 1, 1, 128, [1.0, 0, 0, 0], 0.5, 0.5, 0.5, 1.0).pack(mav)
    bad_crc = frame[:-1] + bytes([frame[-1] ^ 0x5A])
    return [b"\xfd\xff", frame[: len(frame) // 2], bad_crc, b"\xfe\x30" + bytes(8), b"not mavlink at all"]


class Jammer:
    """Sends :func:`junk_datagrams` in turn to ``port`` at ``rate_hz`` from a thread of its own."""

    def __init__(self, port: int, rate_hz: float) -> None:
        self.addr = ("127.0.0.1", port)
        self.period_s = 1.0 / rate_hz
        self.sent = 0
        self._stop = threading.Event()
        self._junk = junk_datagrams()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t_next = time.monotonic()
        while not self._stop.is_set():
            self._sock.sendto(self._junk[self.sent % len(self._junk)], self.addr)
            self.sent += 1
            t_next += self.period_s
            self._stop.wait(max(0.0, t_next - time.monotonic()))

    def __enter__(self) -> Jammer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close()


async def acks_for(gcs: Gcs, send, command: int, settle_s: float = 0.3, timeout_s: float = 2.0) -> list[int]:
    """Send with ``send()`` and collect every COMMAND_ACK for ``command``: until the first and
    ``settle_s`` longer, to see a second one if it came."""
    gcs.poll()
    gcs.acks.clear()
    send()
    assert await gcs.pump(timeout_s, lambda: any(a.command == command for a in gcs.acks)), (
        f"no COMMAND_ACK for {command}"
    )
    await gcs.pump(settle_s)
    return [a.result for a in gcs.acks if a.command == command]


async def command_once(gcs: Gcs, cmd: int, *params: float, settle_s: float = 0.3) -> int:
    """A COMMAND_LONG that must be answered by exactly one COMMAND_ACK; its result."""
    p = [*params, *([0.0] * (7 - len(params)))]
    results = await acks_for(gcs, lambda: gcs.conn.mav.command_long_send(1, 1, cmd, 0, *p), cmd, settle_s)
    assert len(results) == 1, f"command {cmd}: {len(results)} ACKs {results}"
    return results[0]


async def command_int_once(gcs: Gcs, cmd: int, *params: float, x: int, y: int, z: float) -> int:
    p = [*params, *([0.0] * (4 - len(params)))]
    frame = M.MAV_FRAME_GLOBAL
    results = await acks_for(
        gcs, lambda: gcs.conn.mav.command_int_send(1, 1, frame, cmd, 0, 0, *p, x, y, z), cmd
    )
    assert len(results) == 1, f"command {cmd}: {len(results)} ACKs {results}"
    return results[0]


async def set_mode_message(gcs: Gcs, base: int, main: int, sub: int) -> int:
    """SET_MODE, the message; PX4's answer is one COMMAND_ACK for MAV_CMD_DO_SET_MODE."""
    custom = encode_custom_mode(main, sub)
    results = await acks_for(gcs, lambda: gcs.conn.mav.set_mode_send(1, base, custom), M.MAV_CMD_DO_SET_MODE)
    assert len(results) == 1, results
    return results[0]


async def airborne(gcs: Gcs, v: MavlinkSimVehicle) -> None:
    """Ready, armed, taken off to MIS_TAKEOFF_ALT (1 m) and holding."""
    await gcs.pump(2.0, lambda: "HEARTBEAT" in gcs.latest and v.commander.ready(v.now_s()))
    assert await command_once(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
    assert await command_once(gcs, M.MAV_CMD_NAV_TAKEOFF, *NAN7) == MAV_RESULT_ACCEPTED
    assert await gcs.pump(6.0, lambda: gcs.mode() == HOLD and abs(gcs.alt_m() - 1.0) < 0.08)


# --- 1. junk on the link ------------------------------------------------------------------------------
def test_each_datagram_is_parsed_on_its_own():
    """The 2-byte ``fd ff`` announces a 255-byte payload: a stream parser over all datagrams (the one
    this link used before) waits for it and swallows the next 7 real frames; parsed per datagram, it
    costs only itself. Within one datagram a good frame after junk is still found."""
    mav = _encoder()
    frames = [mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0).pack(mav) for _ in range(10)]
    stream = M.MAVLink(None)
    stream.robust_parsing = True
    swallowed = [m for d in [b"\xfd\xff", *frames] for m in (stream.parse_buffer(d) or ())]
    assert sum(m.get_type() == "COMMAND_LONG" for m in swallowed) == 3  # what the old link delivered

    parser = M.MAVLink(None)
    first = parse_datagram(parser, b"\xfd\xff")
    assert not first.messages and first.bad_frames == 1 and "truncated" in first.error
    assert all(len(parse_datagram(parser, f).messages) == 1 for f in frames)
    for junk in junk_datagrams():
        r = parse_datagram(parser, junk)
        assert not r.messages and r.junk_bytes == len(junk)
    mixed = parse_datagram(parser, b"\x00junk" + junk_datagrams()[2] + frames[0] + frames[1][:30])
    assert [m.get_type() for m in mixed.messages] == ["COMMAND_LONG"]
    assert mixed.bad_frames == 2 and "CRC" not in mixed.error  # bad CRC, then the truncated one
    two = parse_datagram(parser, frames[0] + frames[1])  # several whole frames in one datagram
    assert len(two.messages) == 2 and two.junk_bytes == 0


def test_a_bad_datagram_over_udp_costs_only_itself_and_is_counted(cfg):
    """``fd ff`` then 10 commands, each in its own datagram: all 10 answered, one bad datagram counted."""

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port)) as v:
                assert await gcs.pump(2.0, lambda: "HEARTBEAT" in gcs.latest)
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    s.sendto(b"\xfd\xff", ("127.0.0.1", v.local_ports[0]))
                gcs.acks.clear()
                for _ in range(10):
                    gcs.conn.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
                await gcs.pump(1.0, lambda: len(gcs.acks) >= 10)
                await gcs.pump(0.2)
                assert [a.result for a in gcs.acks] == [MAV_RESULT_ACCEPTED] * 10
                s = v.link_stats
                assert (s.bad_datagrams, s.bad_frames, s.junk_bytes) == (1, 1, 2)
                assert "truncated" in s.last_error and v.protocol.stats.handler_errors == 0
        finally:
            gcs.close()

    asyncio.run(scenario())


def test_a_1_hz_jammer_does_not_block_ground_station_commands(cfg):
    """A jammer at 1 Hz on the vehicle's port (every kind of junk in turn) while a ground station sends
    20 COMMAND_LONGs, three of them right behind a junk datagram: each gets its one ACK."""

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port)) as v:
                assert await gcs.pump(2.0, lambda: "HEARTBEAT" in gcs.latest)
                port = v.local_ports[0]
                with Jammer(port, 1.0) as jam, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    for k in range(20):
                        if k in (3, 9, 15):
                            s.sendto(junk_datagrams()[k % 5], ("127.0.0.1", port))
                        r = await command_once(gcs, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE)
                        assert r == MAV_RESULT_ACCEPTED
                        await gcs.pump(0.05)
                await gcs.pump(0.1)
                assert gcs.latest["MESSAGE_INTERVAL"].interval_us == 20_000
                assert v.link_stats.bad_datagrams == jam.sent + 3 >= 5
        finally:
            gcs.close()

    asyncio.run(scenario())


def test_a_30_s_mavsdk_offboard_flight_survives_a_20_hz_jammer(tmp_path):
    """The 30 s hover-gust protocol flown by the app through the real MAVSDK against ``sim-vehicle`` in
    its own process, with a 20 Hz jammer on the vehicle's port from before offboard until after the
    landing: the flight completes, no failsafe, the error as in the lockstep sim, and the vehicle counts
    every junk datagram as bad (and no setpoint as one)."""
    cfg = load_config()
    with vehicle_process(seed=0, overrides=[]) as v:
        m = re.search(r"from UDP port (\d+)", v.wait_for("ready", 1.0))
        assert m is not None
        with Jammer(int(m[1]), 20.0) as jam:
            res = fly_sync(_request(v, tmp_path, daq="none", controller="baseline", seed=0), cfg)
            v.wait_for("Disarmed", 20.0)
        v.stop()
        stopped = v.wait_for("stopped after", 1.0)
    assert res.success and res.loop["ticks"] == 1200
    assert not any("Failsafe" in line for line in v.lines)
    counts = re.search(r"\((\d+) setpoints received, longest gap (\d+) ms; (\d+) bad datagrams", stopped)
    assert counts is not None, stopped
    setpoints, gap_ms, bad = (int(g) for g in counts.groups())
    assert bad == jam.sent > 20 * 30  # every junk datagram dropped as bad, counted once
    assert setpoints >= 1200 and gap_ms < 200, stopped  # the app's 40 Hz (and MAVSDK's repeats) all in
    print(f"\n20 Hz jammer: {jam.sent} junk datagrams; vehicle: {stopped}")
    sim = fly_sync(FlightRequest(controller="baseline", seed=0, log_dir=tmp_path), cfg)
    assert res.metrics.max_error_m == pytest.approx(sim.metrics.max_error_m, rel=0.05)


# --- 2. SET_MODE ------------------------------------------------------------------------------------
def test_set_mode_and_do_set_mode_decode_alike():
    """The one decoding both paths use, as PX4's Commander decodes DO_SET_MODE."""
    cases = {
        (CUSTOM | 128, 4, 3): ModeRequest(FlightMode.HOLD),  # MAVSDK's Hold (129: also armed)
        (CUSTOM, 4, 6): ModeRequest(FlightMode.LAND),
        (CUSTOM, 4, 5): ModeRequest(FlightMode.RETURN),
        (CUSTOM, 4, 2): ModeRequest(FlightMode.TAKEOFF),
        (CUSTOM, 6, 0): ModeRequest(FlightMode.OFFBOARD),
        (CUSTOM, 6, 9): ModeRequest(FlightMode.OFFBOARD),  # the sub mode is ignored
        (CUSTOM, 3, 0): ModeRequest(FlightMode.POSITION),
        (CUSTOM, 3, 2): ModeRequest(FlightMode.POSITION),  # any sub mode but Slow
        (CUSTOM, 3, 1): ModeRequest(None, "POSITION_SLOW"),
        (CUSTOM, 4, 0): ModeRequest(None, "AUTO_MISSION"),  # AUTO without a sub mode: Mission
        (CUSTOM, 4, 4): ModeRequest(None, "AUTO_MISSION"),
        (CUSTOM, 4, 99): ModeRequest(None, "AUTO_SUB_99"),  # "Unsupported auto mode"
        (CUSTOM, 1, 0): ModeRequest(None, "MANUAL"),
        (CUSTOM, 7, 0): ModeRequest(None, "STABILIZED"),
        (CUSTOM, 42, 0): ModeRequest(None),  # a main mode PX4 does not decode: nothing changes
        (M.MAV_MODE_FLAG_AUTO_ENABLED, 0, 0): ModeRequest(None, "AUTO_MISSION"),
        (M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED, 0, 0): ModeRequest(
            FlightMode.POSITION
        ),
        (M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED, 0, 0): ModeRequest(None, "MANUAL"),
        (0, 4, 3): ModeRequest(None),  # no custom flag, no base flag: nothing
    }
    for (base, main_mode, sub), want in cases.items():
        assert decode_mode_request(base, main_mode, sub) == want, (base, main_mode, sub)


def test_set_mode_messages_fly_hold_return_and_land_as_qgc_sends_them(cfg):
    """QGC on PX4 sends SET_MODE, not DO_SET_MODE: each is answered by one COMMAND_ACK for
    MAV_CMD_DO_SET_MODE (PX4 makes the message a command and its Commander ACKs it) and the heartbeat
    shows the new mode at once. A mode this vehicle lacks is TEMPORARILY_REJECTED and nothing changes."""

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port, disarm_land_s=5.0)) as v:
                await airborne(gcs, v)
                assert await set_mode_message(gcs, CUSTOM, 1, 0) == MAV_RESULT_TEMPORARILY_REJECTED
                assert gcs.mode() == HOLD and any("MANUAL unavailable" in t for t in gcs.texts)
                for mode in (RETURN, HOLD, LAND):
                    t0 = time.monotonic()
                    assert await set_mode_message(gcs, CUSTOM, *mode) == MAV_RESULT_ACCEPTED
                    assert await gcs.pump(0.2, lambda m=mode: gcs.mode() == m), mode
                    assert time.monotonic() - t0 < 0.6  # the heartbeat at once, not at 1 Hz
                assert v.mode is FlightMode.LAND
                assert await gcs.pump(6.0, lambda: v.commander.on_ground)
                s = v.protocol.stats
                assert s.set_mode_messages == 4 and s.handler_errors == 0
        finally:
            gcs.close()

    asyncio.run(scenario())


# --- 3. DO_REPOSITION -------------------------------------------------------------------------------
def test_reposition_pauses_goes_to_a_location_and_refuses_one_outside_the_geofence(cfg):
    """QGC's Pause (all NaN) holds where it is; "go to location" (COMMAND_INT, degrees * 1e7, altitude
    AMSL) flies there in Hold; a target 1 km away (GF_MAX_HOR_DIST 100 m) is not flown: ACCEPTED (PX4's
    Commander takes the mode change) with "Reposition is outside geofence". Without the change-mode
    flag: UNSUPPORTED; PX4's receiver DENIES NaN bits sent as ints and INT32_MAX sent as floats."""
    lat0, lon0, _ = PX4_SITL_ORIGIN
    north, east, up = 3.0, -2.0, 2.0
    lat = lat0 + math.degrees(north / 6_378_137.0)
    lon = lon0 + math.degrees(east / (6_378_137.0 * math.cos(math.radians(lat0))))
    change = M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    rep = M.MAV_CMD_DO_REPOSITION

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port)) as v:
                await airborne(gcs, v)
                assert await command_once(gcs, rep, -1, 0, 0, math.nan, 0, 0, 0) == MAV_RESULT_UNSUPPORTED
                assert await command_once(gcs, rep, -1, 3, 0, *[math.nan] * 4) == MAV_RESULT_UNSUPPORTED
                # Pause
                here = v.state.pos_enu_m.copy()
                assert await command_once(gcs, rep, -1, change, 0, *[math.nan] * 4) == MAV_RESULT_ACCEPTED
                assert v.mode is FlightMode.HOLD
                await gcs.pump(1.0)
                assert np.linalg.norm(v.state.pos_enu_m - here) < 0.1
                # go to location, as QGC sends it
                x, y = round(lat * 1e7), round(lon * 1e7)
                r = await command_int_once(gcs, rep, -1, change, 0, math.nan, x=x, y=y, z=HOME_AMSL_M + up)
                assert r == MAV_RESULT_ACCEPTED
                target = np.array([east, north, up])
                modes: set[FlightMode] = set()

                def there() -> bool:  # arrived and settled (the 3.7 m move overshoots by ~0.3 m)
                    modes.add(v.mode)
                    st = v.state
                    return bool(
                        np.linalg.norm(st.pos_enu_m - target) < 0.1 and np.linalg.norm(st.vel_enu_m_s) < 0.1
                    )

                assert await gcs.pump(8.0, there), v.state.pos_enu_m
                assert modes == {FlightMode.HOLD} and gcs.mode() == HOLD
                await gcs.pump(1.0)
                assert np.linalg.norm(v.state.pos_enu_m - target) < 0.1  # and holds there
                # only a new altitude: same place, lower
                r = await command_once(
                    gcs, rep, -1, change, 0, math.nan, math.nan, math.nan, HOME_AMSL_M + 1.5
                )
                assert r == MAV_RESULT_ACCEPTED
                low = np.array([east, north, 1.5])
                assert await gcs.pump(5.0, lambda: np.linalg.norm(v.state.pos_enu_m - low) < 0.15)
                # 1 km north: outside the geofence, not flown
                far = lat0 + math.degrees(1000.0 / 6_378_137.0)
                held = v.state.pos_enu_m.copy()
                gcs.texts.clear()
                r = await command_once(gcs, rep, -1, change, 0, math.nan, far, lon0, HOME_AMSL_M + 1.5)
                assert r == MAV_RESULT_ACCEPTED
                assert await gcs.pump(1.0, lambda: any("outside geofence" in t for t in gcs.texts))
                await gcs.pump(1.0)
                assert np.linalg.norm(v.state.pos_enu_m - held) < 0.15 and v.mode is FlightMode.HOLD
                # coordinates no autopilot takes
                r = await command_int_once(
                    gcs, rep, -1, change, 0, math.nan, x=NAN_AS_INT, y=NAN_AS_INT, z=500
                )
                assert r == MAV_RESULT_DENIED
                f32_int32_max = float(np.float32(INT32_MAX))
                r = await command_once(gcs, rep, -1, change, 0, math.nan, f32_int32_max, f32_int32_max, 500)
                assert r == MAV_RESULT_DENIED
                r = await command_int_once(
                    gcs, rep, -1, change, 0, math.nan, x=INT32_MAX, y=INT32_MAX, z=math.nan
                )
                assert r == MAV_RESULT_ACCEPTED  # INT32_MAX: not given, a pause
                assert v.protocol.stats.handler_errors == 0
        finally:
            gcs.close()

    asyncio.run(scenario())


def test_a_reposition_while_disarmed_only_changes_the_mode(cfg):
    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port)) as v:
                await gcs.pump(1.0, lambda: v.commander.ready(v.now_s()))
                assert await command_once(gcs, M.MAV_CMD_DO_SET_MODE, CUSTOM, 3, 0) == MAV_RESULT_ACCEPTED
                assert v.mode is FlightMode.POSITION
                r = await command_once(
                    gcs,
                    M.MAV_CMD_DO_REPOSITION,
                    -1,
                    1,
                    0,
                    math.nan,
                    PX4_SITL_ORIGIN[0],
                    PX4_SITL_ORIGIN[1],
                    600,
                )
                assert r == MAV_RESULT_ACCEPTED and v.mode is FlightMode.HOLD
                await gcs.pump(0.5)
                assert not v.armed and v.state.pos_enu_m[2] == 0.0
        finally:
            gcs.close()

    asyncio.run(scenario())


# --- 4. NAV_TAKEOFF ---------------------------------------------------------------------------------
def test_mavproxy_takeoff_1_5_is_accepted_and_stays_landed_as_px4_v1_15(cfg):
    """MAVProxy's ``takeoff 1.5`` sends param7 = 1.5 (PX4 reads it as m AMSL, 486.5 m below home):
    ACCEPTED (not DENIED), "Already higher than takeoff altitude", the takeoff target is where the
    vehicle is, so it never spools up; it disarms itself after COM_DISARM_PRFLT. Then param7 = home +
    2 m takes off to 2 m, NaN to MIS_TAKEOFF_ALT (1 m)."""

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port, disarm_preflight_s=1.0)) as v:
                await gcs.pump(1.0, lambda: v.commander.ready(v.now_s()))
                assert await command_once(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
                assert await command_once(gcs, M.MAV_CMD_NAV_TAKEOFF, *NAN7[:6], 1.5) == MAV_RESULT_ACCEPTED
                assert await gcs.pump(0.5, lambda: any("Already higher than takeoff" in t for t in gcs.texts))
                assert v.mode is FlightMode.TAKEOFF
                assert await gcs.pump(2.0, lambda: not gcs.armed())
                assert v.state.pos_enu_m[2] == 0.0 and v.mode is FlightMode.HOLD
                assert any("auto preflight disarming" in t for t in gcs.texts)

                assert await command_once(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
                r = await command_once(gcs, M.MAV_CMD_NAV_TAKEOFF, *NAN7[:6], HOME_AMSL_M + 2.0)
                assert r == MAV_RESULT_ACCEPTED
                assert await gcs.pump(6.0, lambda: gcs.mode() == HOLD and abs(gcs.alt_m() - 2.0) < 0.08)
                # in the air, a takeoff to MIS_TAKEOFF_ALT (1 m) does not descend
                assert await command_once(gcs, M.MAV_CMD_NAV_TAKEOFF, *NAN7) == MAV_RESULT_ACCEPTED
                await gcs.pump(1.5)
                assert abs(v.state.pos_enu_m[2] - 2.0) < 0.1 and v.mode is FlightMode.HOLD
        finally:
            gcs.close()

    asyncio.run(scenario())


# --- 5. message intervals and one ACK a command -----------------------------------------------------
def test_message_intervals_are_answered_as_px4s_mavlink_receiver_does(cfg):
    """SET_MESSAGE_INTERVAL: FAILED for the heartbeat, an unknown or NaN message id (PX4's
    set_message_interval errors); a NaN interval restores the default rate and +inf stops the stream
    (PX4's rate 1e6 / inf = 0), a 1 us interval is capped at PX4's 1.5 ms loop. GET_MESSAGE_INTERVAL
    and REQUEST_MESSAGE(MESSAGE_INTERVAL) of id 70000: one ACK (ACCEPTED) and MESSAGE_INTERVAL(0)."""
    set_i, get_i = M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL
    att = M.MAVLINK_MSG_ID_ATTITUDE

    async def rate(gcs: Gcs, kind: str, seconds: float = 0.5) -> float:
        n0 = gcs.counts.get(kind, 0)
        await gcs.pump(seconds)
        return (gcs.counts.get(kind, 0) - n0) / seconds

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port)) as v:
                assert await gcs.pump(2.0, lambda: "HEARTBEAT" in gcs.latest)
                assert (
                    await command_once(gcs, set_i, M.MAVLINK_MSG_ID_HEARTBEAT, 100_000) == MAV_RESULT_FAILED
                )
                assert await command_once(gcs, set_i, 70000, 100_000) == MAV_RESULT_FAILED
                assert await command_once(gcs, set_i, math.nan, 100_000) == MAV_RESULT_FAILED
                assert await command_once(gcs, set_i, att, 100_000) == MAV_RESULT_ACCEPTED
                assert 7 <= await rate(gcs, "ATTITUDE") <= 13
                assert await command_once(gcs, set_i, att, math.nan) == MAV_RESULT_ACCEPTED  # default
                assert 40 <= await rate(gcs, "ATTITUDE") <= 60
                assert await command_once(gcs, set_i, att, math.inf) == MAV_RESULT_ACCEPTED  # stopped
                await gcs.pump(0.1)
                assert await rate(gcs, "ATTITUDE") == 0.0
                assert await command_once(gcs, set_i, att, 1.0) == MAV_RESULT_ACCEPTED  # 1 us
                assert 100 <= await rate(gcs, "ATTITUDE") <= 1.05 / MIN_INTERVAL_S
                assert abs(v.state.t_s - v.now_s()) < 0.02  # the physics keeps up all the same
                assert await command_once(gcs, get_i, att) == MAV_RESULT_ACCEPTED
                await gcs.pump(0.1)
                assert gcs.latest["MESSAGE_INTERVAL"].interval_us == round(MIN_INTERVAL_S * 1e6)
                assert await command_once(gcs, set_i, att, 0) == MAV_RESULT_ACCEPTED  # default again
                for ask in (
                    (get_i, 70000),
                    (M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_MESSAGE_INTERVAL, 70000),
                ):
                    assert await command_once(gcs, *ask) == MAV_RESULT_ACCEPTED
                    await gcs.pump(0.1)
                    mi = gcs.latest.pop("MESSAGE_INTERVAL")
                    assert (mi.message_id, mi.interval_us) == (70000 & 0xFFFF, 0)  # PX4's uint16 field
                assert await command_once(gcs, get_i, math.nan) == MAV_RESULT_DENIED
                assert await command_once(gcs, M.MAV_CMD_REQUEST_MESSAGE, 70000) == MAV_RESULT_DENIED
                assert v.protocol.stats.handler_errors == 0
        finally:
            gcs.close()

    asyncio.run(scenario())


def test_every_command_is_answered_once_even_with_nonsense_parameters(cfg, monkeypatch):
    """Every command the vehicle knows (and one it does not), with NaN, inf and huge parameters: one
    COMMAND_ACK each. A failure after the ACK (the requested message cannot be sent) is reported, not
    ACKed a second time."""
    nonsense = ([math.nan] * 7, [math.inf] * 7, [-math.inf] * 7, [1e30] * 7, [-1.0] * 7)

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port)) as v:
                assert await gcs.pump(2.0, lambda: v.commander.ready(v.now_s()))
                commands = [*v.protocol._commands, M.MAV_CMD_DO_SET_HOME]
                for cmd in commands:
                    for params in nonsense:
                        await command_once(gcs, cmd, *params, settle_s=0.05)  # asserts exactly one ACK
                assert v.protocol.stats.handler_errors == 0

                def broken(*a: object) -> None:
                    raise RuntimeError("cannot send")

                monkeypatch.setattr(v.telemetry, "send", broken)
                r = await command_once(gcs, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
                assert r == MAV_RESULT_ACCEPTED and v.protocol.stats.handler_errors == 1
                assert any("Internal error on COMMAND_LONG" in t for t in gcs.texts)
        finally:
            gcs.close()

    asyncio.run(scenario())


# --- 6. the bind address ----------------------------------------------------------------------------
def test_the_sockets_bind_to_loopback_by_default(cfg):
    async def scenario() -> None:
        async with MavlinkSimVehicle(cfg, options(9)) as v:
            for link in v.links:
                assert link._transport is not None
                assert link._transport.get_extra_info("sockname")[0] == "127.0.0.1"

    asyncio.run(scenario())


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--bind", "no-such-host.invalid"], "--bind 'no-such-host.invalid': cannot resolve host"),
        (["--bind", "::1"], "--bind '::1': IPv6 is not supported"),
        (["--bind", " "], "--bind ' ': expected an IPv4 address or host name"),
        (["--bind", "224.0.0.1"], "multicast"),
        (["--url", "udpin://0.0.0.0:14551"], "listens on 0.0.0.0, beyond loopback and not the bind address"),
        (["--url", "udpout://192.0.2.7:14550"], "192.0.2.7 is beyond loopback, unreachable from --bind"),
    ],
)
def test_a_bad_bind_exits_2_with_a_clear_error(args, message, capsys):
    assert main(["--mast-url", "none", "--duration-s", "0.5", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sim-vehicle: error: ") and message in err, err


def test_binding_beyond_loopback_warns(capsys):
    port = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    port.bind(("127.0.0.1", 0))
    try:
        url = f"udpout://127.0.0.1:{port.getsockname()[1]}"
        assert main(["--url", url, "--mast-url", "none", "--duration-s", "0.5", "--bind", "0.0.0.0"]) == 0
        out = capsys.readouterr()
        assert "sim-vehicle: warning: MAVLink bound to every interface (--bind 0.0.0.0)" in out.err
        assert "bound to 0.0.0.0" in out.out
        assert main(["--url", url, "--mast-url", "none", "--duration-s", "0.5"]) == 0
        assert "warning" not in capsys.readouterr().err  # loopback: nothing to warn about
    finally:
        port.close()
