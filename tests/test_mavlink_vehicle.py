"""The real-time PX4-like MAVLink vehicle (``sim.mavlink_vehicle``) and the MAST side channel.

Real parts only: pymavlink and the real MAVSDK library on real UDP sockets over loopback, the real
pybullet simulator. Every test takes its own free ports, so tests can run in parallel.
"""

from __future__ import annotations

import asyncio
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.config.builders import build_px4
from flowdrone_app.backends.daq import DaqError
from flowdrone_app.backends.mast_link import (
    HEADER_SIZE,
    MAX_SAMPLES,
    MastLinkError,
    UdpMastDaq,
    decode_packet,
    encode_packet,
    parse_mast_url,
)
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.core.frames import quat_ned_frd_to_enu_flu
from flowdrone_app.core.types import PositionSetpoint, VehicleState
from flowdrone_app.runtime.clock import WallClock
from sim.mavlink_commander import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    AttitudeSetpoint,
    Commander,
    LandedState,
    PositionTarget,
    RateSetpoint,
    ReturnPlan,
)
from sim.mavlink_link import parse_link_url
from sim.mavlink_params import ParamError, ParamTable
from sim.mavlink_protocol import decode_setpoint
from sim.mavlink_px4 import FlightMode, decode_custom_mode, encode_custom_mode
from sim.mavlink_vehicle import MavlinkSimVehicle, SimVehicleOptions, main, seeded_rngs
from sim.mavlink_wind import KeyedWind
from sim.wind import ConstantWind

os.environ.setdefault("MAVLINK20", "1")  # the ground station speaks MAVLink 2 (read when the dialect loads)
from pymavlink import mavutil

ROOT = Path(__file__).resolve().parents[1]
HOVER_ENU_M = np.array([0.0, 0.0, 1.0])
HOLD = (4, 3)
OFFBOARD = (6, 0)
NAN7 = (math.nan,) * 7


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def options(port: int, **kw: object) -> SimVehicleOptions:
    base: dict[str, object] = {
        "urls": (f"udpout://127.0.0.1:{port}",),
        "mast_url": None,
        "ready_after_s": 0.5,
        "estimator": "ideal",  # the truth in telemetry: the PX4-like errors are tested on their own
        "of_loss_timeout_s": 0.3,
        "disarm_land_s": 0.3,
    }
    base.update(kw)
    return SimVehicleOptions(**base)  # type: ignore[arg-type]


class HoverPilot:
    """The app's flow in miniature: NED telemetry -> ENU state -> PX4 controller -> FRD rates + thrust."""

    def __init__(self, cfg, dt_s: float = 0.025) -> None:
        self.ctl = build_px4(cfg)
        self.norm_per_n = cfg.vehicle.thrust_n_to_norm(1.0)
        self.sp = PositionSetpoint(HOVER_ENU_M)
        self.dt_s = dt_s

    def command(self, pos_ned, vel_ned, q_ned_frd) -> tuple[tuple[float, float, float], float]:
        st = VehicleState(
            t_s=0.0,
            pos_enu_m=np.array([pos_ned[1], pos_ned[0], -pos_ned[2]]),
            vel_enu_m_s=np.array([vel_ned[1], vel_ned[0], -vel_ned[2]]),
            quat_enu_flu=quat_ned_frd_to_enu_flu(np.asarray(q_ned_frd, dtype=float)),
            rate_flu_rad_s=np.zeros(3),
        )
        out = self.ctl.step(st, self.sp, self.dt_s)
        r = out.rate_sp_flu_rad_s
        return (float(r[0]), -float(r[1]), -float(r[2])), out.thrust_n * self.norm_per_n


class Gcs:
    """A ground station on pymavlink, polled from the event loop: listens where the vehicle sends."""

    def __init__(self) -> None:
        self.conn = mavutil.mavlink_connection(
            "udpin:127.0.0.1:0", dialect="common", source_system=255, source_component=190
        )
        self.latest: dict[str, object] = {}
        self.texts: list[str] = []
        self.acks: list[object] = []
        self.counts: dict[str, int] = {}

    @property
    def port(self) -> int:
        return self.conn.port.getsockname()[1]

    def close(self) -> None:
        self.conn.close()

    def poll(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            kind = m.get_type()
            if kind == "BAD_DATA":
                continue
            self.latest[kind] = m
            self.counts[kind] = self.counts.get(kind, 0) + 1
            if kind == "STATUSTEXT":
                self.texts.append(m.text)
            elif kind == "COMMAND_ACK":
                self.acks.append(m)

    async def pump(self, seconds: float, until=None) -> bool:
        """Receive for ``seconds`` or until ``until()`` holds (then True)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.poll()
            if until is not None and until():
                return True
            await asyncio.sleep(0.002)
        return until is None

    async def command(self, cmd: int, *params: float, timeout_s: float = 2.0) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.poll()  # udpin answers the last sender: it must have heard the vehicle first
        self.acks.clear()
        self.conn.mav.command_long_send(1, 1, cmd, 0, *p)
        ok = await self.pump(timeout_s, lambda: any(a.command == cmd for a in self.acks))
        assert ok, f"no COMMAND_ACK for command {cmd}"
        return next(a.result for a in self.acks if a.command == cmd)

    def mode(self) -> tuple[int, int]:
        return decode_custom_mode(self.latest["HEARTBEAT"].custom_mode)

    def armed(self) -> bool:
        return bool(self.latest["HEARTBEAT"].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def alt_m(self) -> float:
        return -self.latest["LOCAL_POSITION_NED"].z

    def send_rates(self, rates_frd: tuple[float, float, float], thrust: float) -> None:
        self.conn.mav.set_attitude_target_send(0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], *rates_frd, thrust)

    def hover_setpoint(self, pilot: HoverPilot) -> None:
        lp, aq = self.latest["LOCAL_POSITION_NED"], self.latest["ATTITUDE_QUATERNION"]
        rates, thrust = pilot.command((lp.x, lp.y, lp.z), (lp.vx, lp.vy, lp.vz), (aq.q1, aq.q2, aq.q3, aq.q4))
        self.send_rates(rates, thrust)


async def stream(gcs: Gcs, pilot: HoverPilot, stop: asyncio.Event, rate_hz: float = 40.0) -> int:
    """Send hover setpoints at ``rate_hz`` until ``stop``; how many were sent."""
    n, t_next = 0, time.monotonic()
    while not stop.is_set():
        gcs.poll()
        gcs.hover_setpoint(pilot)
        n += 1
        t_next += 1.0 / rate_hz
        await asyncio.sleep(max(0.0, t_next - time.monotonic()))
    return n


# --- the pure parts ---------------------------------------------------------------------------------
def test_px4_custom_mode_encoding():
    assert FlightMode.HOLD.custom_mode == encode_custom_mode(4, 3) == (4 << 16) | (3 << 24)
    assert decode_custom_mode(FlightMode.OFFBOARD.custom_mode) == OFFBOARD
    assert FlightMode.LAND.px4_name == "AUTO_LAND" and FlightMode.TAKEOFF.px4_name == "AUTO_TAKEOFF"


def test_params_bytewise_ints_and_ranges():
    params = ParamTable({"COM_OF_LOSS_T": 0.5})
    assert params["COM_OF_LOSS_T"] == 0.5
    wire = params.wire_value("COM_OBL_RC_ACT")  # PX4 sends the int32's bytes in the float
    assert struct.unpack("<i", struct.pack("<f", wire))[0] == 5
    assert params.from_wire("COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 4))[0], 6) == 4
    with pytest.raises(ParamError, match="out of range"):
        params.set("COM_OF_LOSS_T", -1.0)
    with pytest.raises(ParamError, match="read-only"):
        params.set("MAV_SYS_ID", 2)
    with pytest.raises(ParamError, match="unknown parameter"):
        params.set("NOPE", 1)
    with pytest.raises(ParamError, match="out of range"):
        params.set("COM_OBL_RC_ACT", 2)  # Manual: needs an RC, which this vehicle has not
    assert SimVehicleOptions(of_loss_action="return").param_table()["COM_OBL_RC_ACT"] == 3
    with pytest.raises(ConfigError, match="--of-loss-action 'rtl': expected one of hold, land, return"):
        SimVehicleOptions(of_loss_action="rtl").validated()


def test_keyed_wind_is_calm_until_keyed_then_starts_at_zero():
    wind = KeyedWind(ConstantWind((3.0, 0.0, 0.0)))
    assert np.all(wind.velocity_enu_m_s(5.0) == 0.0)
    assert wind.key(2.0) and not wind.key(4.0)  # the first OFFBOARD entry only
    t = np.array([1.0, 1.999, 2.0, 10.0])
    np.testing.assert_array_equal(wind.velocities_enu_m_s(t)[:, 0], [0.0, 0.0, 3.0, 3.0])


def test_seeded_rngs_match_the_lockstep_app(cfg):
    """Same seed, same gust and same MAST as ``flowdrone fly --backend sim`` (app.fly + make_vehicle)."""
    from flowdrone_app.flight_setup import build_mission
    from flowdrone_app.backends.factory import make_vehicle
    from flowdrone_app.runtime.clock import VirtualClock
    from sim.mavlink_mast import MastStreamer
    from sim.mast import SyntheticMast

    seed = 7
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    vehicle_rng, daq_rng = rng.spawn(2)
    lockstep = make_vehicle("sim", cfg, build_mission("hover-gust", cfg), VirtualClock(), vehicle_rng)
    _gust, _start, our_daq_rng = seeded_rngs(seed)
    ours = MavlinkSimVehicle(cfg, SimVehicleOptions(seed=seed, mast_url=None, estimator="ideal"))
    t = np.linspace(0.0, 30.0, 301)
    np.testing.assert_array_equal(
        ours.wind.profile.velocities_enu_m_s(t), lockstep.wind.velocities_enu_m_s(t)
    )
    air = np.tile([[3.0, 0.5, 0.1]], (50, 1))
    theirs = SyntheticMast.unit(daq_rng, serial=1).sample(air)  # what sim.daq.SimDaq builds from daq_rng
    streamer = MastStreamer("127.0.0.1", 9, our_daq_rng, ours.wind, lambda: ours.state)
    np.testing.assert_array_equal(streamer.daq.mast.sample(air), theirs)


def _commander(cfg, **params: float) -> Commander:
    return Commander(
        ParamTable(params),
        build_px4(cfg),
        thrust_norm_per_n=cfg.vehicle.thrust_n_to_norm(1.0),
        home_enu_m=np.zeros(3),
        ready_after_s=1.0,
    )


def _state(z: float) -> VehicleState:
    return VehicleState(0.0, np.array([0.0, 0.0, z]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))


def test_commander_offboard_rules_and_land_failsafe(cfg):
    c = _commander(cfg, COM_OBL_RC_ACT=4, COM_OF_LOSS_T=0.5)
    ground = _state(0.0)
    assert c.arm(0.5, ground).result == MAV_RESULT_TEMPORARILY_REJECTED  # not ready yet
    assert c.arm(1.5, ground).accepted
    assert c.takeoff(1.5, ground, None).accepted
    c.update(1.6, _state(0.5), on_ground=False)
    sp = RateSetpoint((0.0, 0.0, 0.0), 0.5)
    c.on_setpoint(2.0, sp)
    assert not c.offboard_signal_ok(2.0)  # one setpoint is no stream
    c.on_setpoint(2.6, sp)
    assert not c.offboard_signal_ok(2.6)  # 0.6 s apart: below 2 Hz
    c.on_setpoint(2.7, sp)
    assert c.offboard_signal_ok(2.7) and not c.offboard_signal_ok(3.3)
    assert c.set_mode(2.8, _state(1.0), FlightMode.OFFBOARD).accepted
    assert c.disarm(2.9).result == MAV_RESULT_DENIED  # in the air
    c.update(3.1, _state(1.0), on_ground=False)
    assert c.mode is FlightMode.OFFBOARD
    c.update(3.25, _state(1.0), on_ground=False)  # 0.55 s after the last setpoint
    assert c.mode is FlightMode.LAND
    assert any("Failsafe" in e.text and "landing" in e.text for e in c.events)
    assert c.disarm(3.3, force=True).accepted and not c.armed  # param2 21196: even in the air


def test_return_plan_climbs_flies_home_descends_and_lands(cfg):
    """Far from home: up to RTL_RETURN_ALT, straight home, down to RTL_DESCEND_ALT, then Land's descent;
    every leg continuous and within its speed limit."""
    params = ParamTable({"RTL_RETURN_ALT": 4.0, "RTL_DESCEND_ALT": 2.5})
    start = VehicleState(0.0, np.array([8.0, 6.0, 2.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    plan = ReturnPlan.plan(10.0, start, np.array([0.0, 0.0, 0.0]), params)
    assert plan.return_z_m == 4.0 and plan.descend_z_m == 2.5
    t = 10.0 + np.arange(0.0, plan.climb_s + plan.cruise_s + plan.descend_s + 2.0, 0.01)
    sps = [plan.setpoint(x) for x in t]
    pos = np.array([sp.pos_enu_m for sp in sps])
    vel = np.array([sp.vel_ff_enu_m_s for sp in sps])
    assert np.allclose(pos[0], [8.0, 6.0, 2.0])
    assert np.abs(np.diff(pos, axis=0)).max() < 0.06  # no jump: at most 5 m/s for 10 ms
    climb = t - 10.0 < plan.climb_s
    assert np.allclose(pos[climb, :2], [8.0, 6.0]) and pos[climb, 2].max() <= 4.0 + 1e-9
    assert vel[climb, 2].max() <= params["MPC_Z_V_AUTO_UP"] + 1e-9
    cruise = ~climb & (t - 10.0 < plan.climb_s + plan.cruise_s)
    assert np.allclose(pos[cruise, 2], 4.0)
    assert np.linalg.norm(vel[cruise, :2], axis=1).max() <= params["MPC_XY_CRUISE"] + 1e-9
    home = t - 10.0 >= plan.climb_s + plan.cruise_s
    assert np.allclose(pos[home, :2], 0.0) and np.all(np.diff(pos[home, 2]) <= 1e-12)
    assert not plan.landing(t[home][0]) and plan.landing(t[-1])
    assert -vel[-1, 2] == pytest.approx(params["MPC_LAND_SPEED"])  # the last leg is Land's descent
    near = VehicleState(0.0, np.array([1.0, 0.5, 1.0]), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    short = ReturnPlan.plan(0.0, near, np.zeros(3), params)  # within RTL_MIN_DIST: no climb
    assert short.return_z_m == 1.0 and short.climb_s == 0.0 and short.descend_s == 0.0


def test_commander_return_on_command_and_as_the_offboard_loss_failsafe(cfg):
    c = _commander(cfg, COM_OBL_RC_ACT=3, COM_OF_LOSS_T=0.5)
    assert c.set_mode(0.5, _state(0.0), FlightMode.RETURN).result == MAV_RESULT_TEMPORARILY_REJECTED
    assert c.arm(1.5, _state(0.0)).accepted and c.takeoff(1.5, _state(0.0), None).accepted
    c.update(1.6, _state(0.5), on_ground=False)
    sp = RateSetpoint((0.0, 0.0, 0.0), 0.5)
    for t in (2.0, 2.1, 2.2):
        c.on_setpoint(t, sp)
    assert c.set_mode(2.2, _state(1.0), FlightMode.OFFBOARD).accepted
    c.update(2.75, _state(1.0), on_ground=False)  # 0.55 s without a setpoint
    assert c.mode is FlightMode.RETURN
    assert any("Failsafe" in e.text and "returning" in e.text for e in c.events)
    c.update(2.8, _state(1.0), on_ground=False)
    assert c.landed_state() is LandedState.LANDING  # at home already: straight to the landing leg


def test_commander_refuses_takeoff_when_disarmed(cfg):
    c = _commander(cfg)
    assert c.takeoff(2.0, _state(0.0), None).result == MAV_RESULT_TEMPORARILY_REJECTED


def test_decode_setpoints_frames_and_masks():
    from pymavlink.dialects.v20 import common as m

    mav = m.MAVLink(None)
    rates = mav.set_attitude_target_encode(0, 1, 1, 128, [0.0] * 4, 0.1, -0.2, 0.3, 0.6)
    assert decode_setpoint(rates) == RateSetpoint((0.1, -0.2, 0.3), 0.6)
    yaw_ignored = mav.set_attitude_target_encode(0, 1, 1, 128 | 4, [0.0] * 4, 0.1, 0.2, 0.3, 2.0)
    assert decode_setpoint(yaw_ignored) == RateSetpoint((0.1, 0.2, 0.0), 1.0)  # clipped to 0..1
    # attitude: facing East in NED (yaw 90 deg) is facing +X ENU: the identity in ENU/FLU
    q_east = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    att = decode_setpoint(mav.set_attitude_target_encode(0, 1, 1, 7, q_east, 0, 0, 0, 0.5))
    assert isinstance(att, AttitudeSetpoint)
    np.testing.assert_allclose(att.quat_enu_flu, [1.0, 0.0, 0.0, 0.0], atol=1e-6)
    assert decode_setpoint(mav.set_attitude_target_encode(0, 1, 1, 7, [0.0] * 4, 0, 0, 0, 0.5)) is None
    pos = mav.set_position_target_local_ned_encode(
        0, 1, 1, 1, 0b100111111000, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0
    )
    assert decode_setpoint(pos) == PositionTarget((2.0, 1.0, 3.0), None, math.pi / 2)  # NED -> ENU
    vel = mav.set_position_target_local_ned_encode(
        0, 1, 1, 1, 0b110111000111, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
    )
    assert decode_setpoint(vel) == PositionTarget(None, (0.0, 1.0, -0.0), None)
    partial = mav.set_position_target_local_ned_encode(
        0, 1, 1, 1, 0b110111111011, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0
    )
    body = mav.set_position_target_local_ned_encode(
        0, 1, 1, 8, 0b110111111000, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, 0
    )
    assert decode_setpoint(partial) is None and decode_setpoint(body) is None


def test_telemetry_is_ned_frd_on_the_wire(cfg):
    """The state ENU/FLU goes out NED/FRD: encoded by pymavlink, parsed back, compared."""
    from pymavlink.dialects.v20 import common as m

    from flowdrone_app.core.frames import quat_from_euler
    from sim.mavlink_commander import LandedState
    from sim.mavlink_telemetry import Snapshot, Telemetry

    class Capture:
        def __init__(self) -> None:
            self.frames: list[bytes] = []

        def write(self, b: bytes) -> None:
            self.frames.append(b)

    cap = Capture()
    tel = Telemetry(m.MAVLink(cap, srcSystem=1, srcComponent=1))
    # 2 m East, 1 m North, 3 m up, moving East at 1 m/s, facing North (ENU yaw 90 deg), rolling right
    st = VehicleState(
        1.5, np.array([2.0, 1.0, 3.0]), np.array([1.0, 0.0, 0.0]), quat_from_euler(0.0, 0.0, math.pi / 2),
        np.array([0.1, 0.2, 0.3]),
    )  # fmt: skip
    snap = Snapshot(1.5, st, True, FlightMode.OFFBOARD, LandedState.IN_AIR, True, np.zeros(3), 0.5)
    tel.emit_due(0.0, lambda: snap)
    tel.heartbeat(snap)
    parser = m.MAVLink(None)
    msgs = {}
    for frame in cap.frames:
        for msg in parser.parse_buffer(frame) or ():
            msgs[msg.get_type()] = msg
    lp, att, aq, od = (
        msgs["LOCAL_POSITION_NED"],
        msgs["ATTITUDE"],
        msgs["ATTITUDE_QUATERNION"],
        msgs["ODOMETRY"],
    )
    np.testing.assert_allclose([lp.x, lp.y, lp.z, lp.vx, lp.vy, lp.vz], [1, 2, -3, 0, 1, 0], atol=1e-6)
    assert att.yaw == pytest.approx(0.0, abs=1e-6) and lp.time_boot_ms == 1500  # facing North: NED yaw 0
    np.testing.assert_allclose([att.rollspeed, att.pitchspeed, att.yawspeed], [0.1, -0.2, -0.3], atol=1e-6)
    np.testing.assert_allclose([aq.q1, aq.q2, aq.q3, aq.q4], [1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose([od.vx, od.vy, od.vz], [0, 1, 0], atol=1e-6)  # body FRD: to the right
    assert msgs["GLOBAL_POSITION_INT"].relative_alt == 3000 and msgs["HOME_POSITION"].z == 0.0
    hb = msgs["HEARTBEAT"]
    assert decode_custom_mode(hb.custom_mode) == OFFBOARD and hb.system_status == m.MAV_STATE_ACTIVE


# --- the MAST link ----------------------------------------------------------------------------------
@pytest.mark.parametrize("truth", [False, True])
def test_mast_packet_round_trip(truth):
    rng = np.random.default_rng(0)
    volts = rng.uniform(-10, 10, (7, 5))
    wind = rng.normal(size=(7, 3)) if truth else None
    air = rng.normal(size=(7, 3)) if truth else None
    data = encode_packet(
        42, 1.25, volts, lost_before=True, mission_time=True, wind_t0_boot_s=3.5,
        truth_wind_enu_m_s=wind, truth_air_rel_flu_m_s=air,
    )  # fmt: skip
    assert len(data) == HEADER_SIZE + 7 * (20 + (24 if truth else 0))
    pkt = decode_packet(data)
    assert (pkt.seq, pkt.t0_s, pkt.n, pkt.lost_before, pkt.mission_time) == (42, 1.25, 7, True, True)
    assert pkt.boot_t0_s() == 4.75
    np.testing.assert_allclose(pkt.volts, volts, rtol=1e-6)
    np.testing.assert_allclose(pkt.times_s(), 1.25 + np.arange(7) / 1000)
    if truth:
        np.testing.assert_allclose(pkt.truth_wind_enu_m_s, wind, rtol=1e-6)
        np.testing.assert_allclose(pkt.truth_air_rel_flu_m_s, air, rtol=1e-6)
    else:
        assert pkt.truth_wind_enu_m_s is None and pkt.truth_air_rel_flu_m_s is None


GOOD = encode_packet(3, 0.5, np.zeros((4, 5)), truth_wind_enu_m_s=np.zeros((4, 3)))


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"XXXX" + GOOD[4:], "not a MAST packet: magic"),
        (GOOD[:10], "truncated: 10 bytes, the header alone"),
        (GOOD[:-1], "packet 3 truncated"),
        (GOOD + b"\0", "packet 3 too long"),
        (GOOD[:4] + b"\x09" + GOOD[5:], "version 9 is not supported"),
        (GOOD[:5] + b"\x80" + GOOD[6:], "unknown flags 0x80"),
    ],
)
def test_bad_mast_packets_raise_clear_errors(data, match):
    with pytest.raises(MastLinkError, match=match) as err:
        decode_packet(data)
    assert isinstance(err.value, DaqError)


def test_encode_refuses_what_it_cannot_carry():
    with pytest.raises(ValueError, match="shape"):
        encode_packet(0, 0.0, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="do not fit"):
        encode_packet(0, 0.0, np.zeros((MAX_SAMPLES + 1, 5)))
    with pytest.raises(ValueError, match="wind time 0"):
        encode_packet(0, 0.0, np.zeros((1, 5)), mission_time=True)


def test_parse_mast_url():
    assert parse_mast_url("udp://127.0.0.1:14600") == ("127.0.0.1", 14600)
    for bad in ("127.0.0.1:14600", "tcp://h:1", "udp://h", "udp://h:99999"):
        with pytest.raises(MastLinkError, match="MAST link URL"):
            parse_mast_url(bad)


def test_udp_mast_daq_in_order_overrun_on_gap_never_blocks():
    async def scenario() -> None:
        clock = WallClock()
        async with UdpMastDaq(clock, "127.0.0.1", 0) as daq:
            daq.start()
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            addr = ("127.0.0.1", daq.port)

            def send(seq: int, k0: int, n: int = 5, **kw: object) -> None:
                v = np.arange(k0, k0 + n, dtype=float)[:, None] * np.ones((1, 5))
                wind = np.ones((n, 3)) * seq
                tx.sendto(encode_packet(seq, k0 / 1000, v, truth_wind_enu_m_s=wind, **kw), addr)  # type: ignore[arg-type]

            t0 = time.perf_counter()
            empty = await daq.read_new()  # nothing yet: an empty block, at once
            assert empty.n == 0 and not empty.overrun and time.perf_counter() - t0 < 0.01
            for seq in range(3):
                send(seq, 5 * seq)
            await asyncio.sleep(0.05)
            block = await daq.read_new()
            assert block.n == 15 and not block.overrun
            np.testing.assert_array_equal(block.volts[:, 0], np.arange(15))
            np.testing.assert_allclose(np.diff(block.t_s), 0.001, atol=1e-9)
            assert block.truth_wind_enu_m_s is not None and block.truth_wind_enu_m_s[-1, 0] == 2
            send(5, 25)  # packets 3 and 4 lost
            await asyncio.sleep(0.05)
            gap = await daq.read_new()
            assert gap.overrun and gap.n == 5 and daq.stats.lost_packets == 2
            assert gap.t_s[0] - block.t_s[-1] == pytest.approx(0.011, abs=1e-9)  # 25 ms vs 14 ms
            send(6, 30)
            await asyncio.sleep(0.05)
            assert not (await daq.read_new()).overrun
            send(7, 35, lost_before=True)  # the sender says it lost samples
            tx.sendto(b"garbage", addr)
            await asyncio.sleep(0.05)
            flagged = await daq.read_new()
            assert flagged.overrun and daq.stats.bad_packets == 1 and "truncated" in daq.stats.last_error
            tx.close()

    asyncio.run(scenario())


def test_udp_mast_daq_names_a_port_in_use():
    async def scenario() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
            busy.bind(("127.0.0.1", 0))
            port = busy.getsockname()[1]
            with pytest.raises(MastLinkError, match=f"udp://127.0.0.1:{port}: the port is in use"):
                async with UdpMastDaq(WallClock(), "127.0.0.1", port):
                    pass

    asyncio.run(scenario())


# --- the vehicle: URLs and the command line ---------------------------------------------------------
def test_link_urls():
    assert str(parse_link_url("udpout:127.0.0.1:14540")) == "udpout://127.0.0.1:14540"
    assert parse_link_url("udpin://0.0.0.0:14550").mode == "udpin"
    for bad in (
        "udp://:14540",
        "tcp:127.0.0.1:5760",
        "udpout://127.0.0.1",
        "udpout://h:70000",
        "/dev/ttyACM0",
    ):
        with pytest.raises(ConfigError, match="--url"):
            parse_link_url(bad)


def test_registering_the_cli_needs_no_pybullet():
    """``flowdrone`` registers ``sim-vehicle`` from this module: importing it must not load pybullet."""
    code = "import sys, sim.mavlink_vehicle; sys.exit('pybullet' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=60).returncode == 0


def test_cli_bad_url_and_port_in_use_exit_2(capsys):
    assert main(["--url", "tcp:127.0.0.1:5760"]) == 2
    assert "not a UDP MAVLink URL" in capsys.readouterr().err
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        assert main(["--url", f"udpin://127.0.0.1:{port}", "--mast-url", "none", "--duration-s", "1"]) == 2
    assert f"127.0.0.1:{port}: the port is in use" in capsys.readouterr().err
    assert main(["--mast-url", "udp://nowhere", "--duration-s", "1"]) == 2
    assert "--mast-url" in capsys.readouterr().err
    for bad in ("/no/such/folder/truth.npz", "truth.csv"):
        assert main(["--truth-out", bad, "--duration-s", "1"]) == 2
        assert f"--truth-out {bad}" in capsys.readouterr().err


def _readline(proc: subprocess.Popen, timeout_s: float) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout_s)
    assert ready, "the vehicle printed nothing"
    return proc.stdout.readline()


def test_cli_runs_until_sigterm_and_ignore_setpoints_refuses_offboard():
    """``python -m sim.mavlink_vehicle --ignore-setpoints``: a stream is sent, none arrives, OFFBOARD is
    refused; SIGTERM ends it cleanly (exit 0)."""
    gcs = Gcs()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.mavlink_vehicle", "--url", f"udpout://127.0.0.1:{gcs.port}",
         "--mast-url", "none", "--ignore-setpoints", "--ready-after-s", "0", "--estimator", "ideal"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = _readline(proc, 30.0)
        assert "ready: MAVLink udpout://127.0.0.1:" in line and "IGNORING SETPOINTS" in line

        async def scenario() -> int:
            assert await gcs.pump(5.0, lambda: "HEARTBEAT" in gcs.latest)
            assert gcs.latest["HEARTBEAT"].autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
            for _ in range(12):  # 0.3 s of a 40 Hz stream
                gcs.send_rates((0.0, 0.0, 0.0), 0.5)
                await gcs.pump(0.025)
            return await gcs.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)

        assert asyncio.run(scenario()) == MAV_RESULT_TEMPORARILY_REJECTED
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "Switching to Offboard denied" in out and "stopped after" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        gcs.close()


# --- the vehicle, flown ---------------------------------------------------------------------------
def test_ground_station_flight_offboard_rules_failsafe_and_land(cfg):
    """pymavlink as the ground station: PX4 heartbeats, arming refused until ready, takeoff to 1 m,
    OFFBOARD refused without a stream and accepted with one, the loss failsafe to Hold, land, disarm."""
    M = mavutil.mavlink

    async def scenario() -> None:
        gcs = Gcs()
        pilot = HoverPilot(cfg)
        events: list[str] = []
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port), on_event=events.append) as v:
                assert await gcs.pump(2.0, lambda: "HEARTBEAT" in gcs.latest)
                hb = gcs.latest["HEARTBEAT"]
                assert (hb.autopilot, hb.type) == (M.MAV_AUTOPILOT_PX4, M.MAV_TYPE_QUADROTOR)
                assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and not gcs.armed()
                assert gcs.mode() == HOLD and hb.system_status == M.MAV_STATE_STANDBY
                assert v.now_s() < 0.4
                assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_TEMPORARILY_REJECTED
                assert any("Arming denied" in t for t in gcs.texts)

                def armable() -> bool:
                    s = gcs.latest.get("SYS_STATUS")
                    return s is not None and bool(
                        s.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
                    )

                assert await gcs.pump(2.0, armable)
                assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
                await gcs.pump(0.05, lambda: gcs.armed())
                assert gcs.armed() and gcs.latest["HEARTBEAT"].system_status == M.MAV_STATE_ACTIVE
                assert await gcs.command(M.MAV_CMD_NAV_TAKEOFF, *NAN7) == MAV_RESULT_ACCEPTED
                t_takeoff = time.monotonic()
                assert await gcs.pump(5.0, lambda: gcs.mode() == HOLD and abs(gcs.alt_m() - 1.0) < 0.1)
                assert time.monotonic() - t_takeoff < 3.0 and gcs.armed()
                assert gcs.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_IN_AIR

                # OFFBOARD without a setpoint stream: refused, and said why
                assert await gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV_RESULT_TEMPORARILY_REJECTED
                assert any("Offboard denied" in t for t in gcs.texts)

                # with a 40 Hz hover stream: accepted; the altitude holds
                stop = asyncio.Event()
                sender = asyncio.create_task(stream(gcs, pilot, stop))
                await asyncio.sleep(0.3)
                count0 = v.setpoint_count
                assert count0 >= 8
                assert await gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV_RESULT_ACCEPTED
                assert v.mode is FlightMode.OFFBOARD and v.wind.key_s is not None
                alts = []
                for _ in range(50):
                    await asyncio.sleep(0.02)
                    alts.append(gcs.alt_m())
                assert gcs.mode() == OFFBOARD
                assert max(abs(a - 1.0) for a in alts) < 0.1
                stop.set()
                sent = await sender
                t_stop = time.monotonic()
                gaps = np.diff(np.array(v.setpoint_arrivals))
                assert v.setpoint_count == sent and 0.02 < float(np.median(gaps)) < 0.03

                # the stream stops: the failsafe holds after COM_OF_LOSS_T (0.3 s)
                assert await gcs.pump(2.0, lambda: gcs.mode() == HOLD)
                assert 0.2 < time.monotonic() - t_stop < 0.8
                assert any("Failsafe: offboard lost" in t for t in gcs.texts)
                await gcs.pump(0.4)
                held = v.state.pos_enu_m.copy()
                counts0 = dict(gcs.counts)
                await gcs.pump(0.8)
                assert np.linalg.norm(v.state.pos_enu_m - held) < 0.1
                assert abs(v.state.pos_enu_m[2] - 1.0) < 0.15
                rates = {k: (gcs.counts[k] - counts0.get(k, 0)) / 0.8 for k in gcs.counts}
                for fast in ("ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "ODOMETRY"):
                    assert rates[fast] >= 40.0, (fast, rates[fast])  # 50 Hz
                assert 0.5 <= rates.get("HEARTBEAT", 0.0) <= 3.0
                assert abs(v.state.t_s - v.now_s()) < 0.02  # the physics keeps up with the wall clock

                # land: down, landed, disarmed by itself (COM_DISARM_LAND 0.3 s)
                assert await gcs.command(M.MAV_CMD_NAV_LAND, *NAN7) == MAV_RESULT_ACCEPTED
                assert await gcs.pump(6.0, lambda: not gcs.armed())
                assert gcs.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND
                assert v.state.pos_enu_m[2] == 0.0 and v.mode is FlightMode.LAND
                # disarming on the ground when already disarmed is fine; unknown commands are UNSUPPORTED
                assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == MAV_RESULT_ACCEPTED
                assert await gcs.command(M.MAV_CMD_DO_REPOSITION) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
                # COMMAND_INT too: the autopilot version on request, after its ACK
                gcs.acks.clear()
                gcs.conn.mav.command_int_send(1, 1, 0, M.MAV_CMD_REQUEST_MESSAGE, 0, 0, 148, 0, 0, 0, 0, 0, 0)
                assert await gcs.pump(2.0, lambda: "AUTOPILOT_VERSION" in gcs.latest and bool(gcs.acks))
                assert gcs.acks[0].result == MAV_RESULT_ACCEPTED
                assert gcs.latest["AUTOPILOT_VERSION"].capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                assert v.protocol.stats.handler_errors == 0
        finally:
            gcs.close()
        assert any("OFFBOARD -> AUTO_LOITER (offboard loss failsafe)" in e for e in events)

    asyncio.run(scenario())


def test_return_flies_home_and_lands_in_the_physics(cfg):
    """A ground station flies the vehicle 3.6 m from home (offboard position targets), then commands
    Return: it climbs to RTL_RETURN_ALT, flies home, descends and lands there, and disarms, in AUTO_RTL
    throughout."""
    M = mavutil.mavlink
    target_enu = (3.0, -2.0, 1.5)

    async def scenario() -> None:
        gcs = Gcs()
        try:
            async with MavlinkSimVehicle(cfg, options(gcs.port)) as v:
                assert await gcs.pump(2.0, lambda: "HEARTBEAT" in gcs.latest)
                for name, value in (("RTL_RETURN_ALT", 2.5), ("RTL_MIN_DIST", 1.0), ("RTL_DESCEND_ALT", 2.0)):
                    gcs.conn.mav.param_set_send(1, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
                assert await gcs.pump(1.0, lambda: v.params["RTL_DESCEND_ALT"] == 2.0)
                await gcs.pump(0.6)  # preflight checks pass 0.5 s after boot
                assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
                assert await gcs.command(M.MAV_CMD_NAV_TAKEOFF, *NAN7) == MAV_RESULT_ACCEPTED
                assert await gcs.pump(5.0, lambda: gcs.mode() == HOLD and abs(gcs.alt_m() - 1.0) < 0.1)

                stop = asyncio.Event()

                async def position_stream() -> None:
                    x, y, z = target_enu
                    while not stop.is_set():
                        gcs.conn.mav.set_position_target_local_ned_send(
                            0, 1, 1, 1, 0b110111111000, y, x, -z, 0, 0, 0, 0, 0, 0, 0, 0
                        )
                        await asyncio.sleep(0.05)

                sender = asyncio.create_task(position_stream())
                await gcs.pump(0.3)
                assert await gcs.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV_RESULT_ACCEPTED
                away = await gcs.pump(8.0, lambda: np.linalg.norm(v.state.pos_enu_m - target_enu) < 0.15)
                stop.set()
                await sender
                assert away, v.state.pos_enu_m
                assert await gcs.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == MAV_RESULT_ACCEPTED
                assert v.mode is FlightMode.RETURN
                top, modes, landing = 0.0, set(), False

                def watch() -> bool:
                    nonlocal top, landing
                    top = max(top, float(v.state.pos_enu_m[2]))
                    modes.add(v.mode)
                    landing |= v.commander.landed_state() is LandedState.LANDING
                    return not gcs.armed()

                assert await gcs.pump(20.0, watch), (v.state.pos_enu_m, v.mode)
                assert 2.35 < top < 2.7  # climbed to RTL_RETURN_ALT first
                assert np.linalg.norm(v.state.pos_enu_m[:2]) < 0.15 and v.state.pos_enu_m[2] == 0.0
                assert modes == {FlightMode.RETURN} and landing  # landed by Return itself, not by Land
                assert any("Disarmed by landing" in t for t in gcs.texts)
        finally:
            gcs.close()

    asyncio.run(scenario())


def test_mavsdk_flies_the_vehicle(cfg, tmp_path):
    """The real MAVSDK: connect, health ok, arm, take off, AttitudeRate offboard for ~1 s, stop (Hold),
    land, disarm; the vehicle keeps its true state (``--truth-out``) when it stops."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import AttitudeRate, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    port = free_udp_port()
    pilot = HoverPilot(cfg)

    async def follow(gen, latest: dict, key: str) -> None:
        async for value in gen:
            latest[key] = value

    async def until(ok, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not ok():
            assert time.monotonic() < deadline, f"{what}: not within {timeout_s} s"
            await asyncio.sleep(0.01)

    async def scenario() -> None:
        async with MavlinkSimVehicle(cfg, options(port, disarm_land_s=5.0, truth_out=truth_out)) as v:
            mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            tasks: list[asyncio.Task] = []
            try:
                await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
                system = await mavsdk.first_autopilot(timeout_s=5.0)
                assert system is not None
                tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
                latest: dict[str, object] = {}
                for key in (
                    "health",
                    "position_velocity_ned",
                    "attitude_quaternion",
                    "landed_state",
                    "armed",
                ):
                    gen = getattr(tel, f"subscribe_{key}")()
                    tasks.append(asyncio.create_task(follow(gen, latest, key)))

                def healthy() -> bool:
                    h = latest.get("health")
                    return h is not None and h.is_local_position_ok and h.is_home_position_ok and h.is_armable

                await until(healthy, 5.0, "health ok")
                await action.set_takeoff_altitude(1.0)  # PARAM_SET MIS_TAKEOFF_ALT, as the app does
                assert await action.get_takeoff_altitude() == pytest.approx(1.0)
                await tel.set_rate_position_velocity_ned(50.0)  # SET_MESSAGE_INTERVAL
                await action.arm()
                await action.takeoff()
                await until(lambda: v.mode is FlightMode.HOLD and v.state.pos_enu_m[2] > 0.93, 5.0, "takeoff")
                await until(lambda: latest.get("landed_state") == LandedState.IN_AIR, 2.0, "in air")

                def setpoint() -> AttitudeRate:
                    pv, q = latest["position_velocity_ned"], latest["attitude_quaternion"]
                    p, vel = pv.position, pv.velocity
                    rates, thrust = pilot.command(
                        (p.north_m, p.east_m, p.down_m),
                        (vel.north_m_s, vel.east_m_s, vel.down_m_s),
                        (q.w, q.x, q.y, q.z),
                    )
                    return AttitudeRate(*(math.degrees(r) for r in rates), thrust)

                # PX4 takes offboard only from a setpoint stream (> 2 Hz): stream first, as the app does
                for _ in range(8):
                    await offboard.set_attitude_rate(setpoint())
                    await asyncio.sleep(0.025)
                await offboard.start()
                assert v.mode is FlightMode.OFFBOARD
                count0, alts = v.setpoint_count, []
                for _ in range(40):  # ~1 s at 40 Hz
                    await offboard.set_attitude_rate(setpoint())
                    alts.append(v.state.pos_enu_m[2])
                    await asyncio.sleep(0.025)
                assert v.setpoint_count - count0 >= 40  # ours, plus MAVSDK's own re-sends
                assert max(abs(a - 1.0) for a in alts) < 0.15
                await offboard.stop()  # MAVSDK: DO_SET_MODE(129, 4, 3), PX4 Hold
                assert v.mode is FlightMode.HOLD
                await action.land()
                await until(lambda: latest.get("landed_state") == LandedState.ON_GROUND, 6.0, "landed")
                await action.disarm()
                await until(lambda: latest.get("armed") is False, 2.0, "disarmed")
                assert not v.armed and v.state.pos_enu_m[2] == 0.0
                assert v.protocol.stats.handler_errors == 0 and not v.protocol.stats.unsupported_commands
            finally:
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
                mavsdk.destroy()

    truth_out = tmp_path / "truth.npz"
    asyncio.run(scenario())
    from sim.backend import TRUTH_COLUMNS

    with np.load(truth_out) as z:
        rows, columns, key_s = z["rows"], [str(c) for c in z["columns"]], float(z["wind_key_s"])
    assert columns == list(TRUTH_COLUMNS) and rows.shape[1] == len(TRUTH_COLUMNS)
    assert np.allclose(np.diff(rows[:, 0]), 0.02, atol=0.005)  # 50 Hz of vehicle time
    assert rows[0, 0] < key_s < rows[-1, 0]  # the wind keyed at the first OFFBOARD entry
    flying = rows[rows[:, 0] > key_s]
    assert 0.85 < flying[:50, 3].mean() < 1.15 and rows[-1, 3] == 0.0  # hovered at 1 m, landed
    assert np.allclose(np.linalg.norm(rows[:, 7:11], axis=1), 1.0)


def test_two_vehicles_side_by_side_with_their_mast_streams(cfg):
    """Two vehicles on their own ports, each with its MAST stream into its own UdpMastDaq."""
    M = mavutil.mavlink

    async def scenario() -> None:
        clock = WallClock()
        gcs_a, gcs_b = Gcs(), Gcs()
        try:
            async with (
                UdpMastDaq(clock, "127.0.0.1", 0) as daq_a,
                UdpMastDaq(clock, "127.0.0.1", 0) as daq_b,
                MavlinkSimVehicle(
                    cfg, options(gcs_a.port, mast_url=f"udp://127.0.0.1:{daq_a.port}", ready_after_s=0.2)
                ) as a,
                MavlinkSimVehicle(
                    cfg,
                    options(gcs_b.port, mast_url=f"udp://127.0.0.1:{daq_b.port}", ready_after_s=0.2, seed=1),
                ) as b,
            ):
                await asyncio.sleep(0.3)
                daq_a.start()
                daq_b.start()
                assert await gcs_a.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_ACCEPTED
                assert await gcs_a.command(M.MAV_CMD_NAV_TAKEOFF, *NAN7) == MAV_RESULT_ACCEPTED
                assert await gcs_a.pump(4.0, lambda: abs(gcs_a.alt_m() - 1.0) < 0.1)
                await gcs_b.pump(0.2)
                assert a.armed and not b.armed and b.state.pos_enu_m[2] == 0.0  # independent vehicles
                assert gcs_b.mode() == HOLD and not gcs_b.armed()
                blocks = {"a": [await daq_a.read_new()], "b": [await daq_b.read_new()]}
                for _ in range(10):
                    await asyncio.sleep(0.025)
                    blocks["a"].append(await daq_a.read_new())
                    blocks["b"].append(await daq_b.read_new())
                for name, daq in (("a", daq_a), ("b", daq_b)):
                    t = np.concatenate([blk.t_s for blk in blocks[name]])
                    assert not any(blk.overrun for blk in blocks[name])
                    np.testing.assert_allclose(np.diff(t), 0.001, atol=1e-6)
                    assert 0.2 < t[-1] - t[0] < 6.0 and abs(clock.now() - daq._t_mission0 - t[-1]) < 0.05
                    assert np.all(np.abs(np.concatenate([blk.volts for blk in blocks[name]])) <= 10.0)
                assert a.mast is not None and a.mast.samples_sent > 1000
        finally:
            gcs_a.close()
            gcs_b.close()

    asyncio.run(scenario())
