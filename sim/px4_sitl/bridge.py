"""``Px4Bridge``: FlowDrone's simulated X500 as PX4 SITL's simulator, over ``simulator_mavlink``, in lockstep.

PX4 SITL started without SIH or Gazebo (``PX4_SIM_MODEL=none_iris``) runs ``simulator_mavlink``, which
connects over TCP to port 4560+N, where its simulator listens (this bridge is the server). Then, per
physics step of 4 ms (250 Hz, PX4's ``IMU_INTEG_RATE`` for simulators):

1. the pybullet vehicle (:mod:`sim.quadrotor`: drag, the mission's gust and turbulence, the sim-only
   mass, drag and thrust scales) steps one physics step under PX4's last motor outputs (its
   ``pwm_out_sim``: quad-X order, 0 .. 1, zero while disarmed), its onboard rate loop bypassed: PX4's
   own rate controller and control allocator fly it;
2. the bridge sends HIL_SENSOR (IMU every step; magnetometer, barometer when due, see
   :mod:`sim.px4_sitl.sensors`), HIL_GPS at 10 Hz and HIL_STATE_QUATERNION (ground truth, 125 Hz),
   time-stamped with the step's time: in lockstep, HIL_SENSOR's time *is* PX4's clock;
3. it waits for PX4's HIL_ACTUATOR_CONTROLS for that step (PX4 sends one once its modules have run)
   and latches them for the next step. Until the first one arrives (PX4 booting) it does not wait.

It never runs faster than ``speed_factor`` times the wall clock (PX4's ``rcS`` scales its failsafe
timeouts by the same ``PX4_SIM_SPEED_FACTOR``), and slower when the CPUs cannot keep up: PX4's time
simply runs slower then, no step is lost or doubled.

The vehicle rests on a kinematic ground (as the sim vehicle's does, :mod:`sim.mavlink_vehicle`): held
still until the motors' thrust exceeds its weight, caught again when it comes down.

The wind is the mission's, keyed (:class:`sim.mavlink_wind.KeyedWind`) when the flight's controller takes
over: ``key`` on the control input (the app sends it at its offboard start, its mission time 0). The
MAST side channel (:class:`sim.mavlink_mast.MastStreamer`: 1 kHz synthetic voltages every 5 ms of
simulated time) streams from the same air, as ``flowdrone sim-vehicle``'s does. The random streams are
the seed's as in ``flowdrone fly --backend sim`` (gust, MAST), the sensors' a stream of their own.

The true state is recorded (``truth_path``: an ``.npz`` of rows ``TRUTH_COLUMNS`` at 50 Hz and the wind's
key time) beside what PX4's EKF2 says, so the flight's metric can be taken from the truth.

Control input (one line each, on stdin when run as a program): ``key`` (start the wind now), ``stop``,
``px4-pgid N`` (PX4's process group). When the app dies (stdin closes) the vehicle flies on: PX4's
offboard-loss failsafe brings it down, as it would a real one; once it has been on the ground disarmed for
10 s (or after 300 s) the bridge stops PX4, which nobody else would, and ends.
Status lines go to ``say``: listening, PX4 connected, lockstep, every 10 s of simulated time the pace.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import select
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.types import VehicleState
from sim.backend import TRUTH_COLUMNS as STATE_TRUTH_COLUMNS
from sim.px4_sitl.sensors import HOME, SensorErrors, SensorModel

SIMULATOR_PORT = 4560  # + instance: where PX4's simulator_mavlink connects
PHYSICS_RATE_HZ = 250.0
GPS_RATE_HZ = 10.0
MAG_RATE_HZ = 100.0
BARO_RATE_HZ = 50.0
TRUTH_EVERY = 2  # HIL_STATE_QUATERNION every 2nd step (125 Hz; PX4 asks for 200 Hz, logs it only)
RECORD_EVERY = 5  # a truth row every 5th step (50 Hz)
SENSOR_STREAM = 11  # the seed's spawn key for the sensors' errors
ORPHAN_SETTLE_S = 10.0  # with the app gone: this long on the ground disarmed, then PX4 is stopped
ORPHAN_LIMIT_S = 300.0  # ... or this long in all (simulated seconds)
ACTUATOR_TIMEOUT_S = 5.0  # wall seconds without PX4's answer in lockstep: PX4 is gone or hung
HARD_LANDING_M_S = 2.0

# HIL_SENSOR fields_updated (PX4's SensorSource)
ACCEL, GYRO, MAG, BARO = 0b111, 0b111000, 0b111000000, 0b1101000000000

# the true state as every simulated vehicle keeps it (sim.backend), then the air, the motors, the ground
TRUTH_COLUMNS = (
    *STATE_TRUTH_COLUMNS,
    "wind_x_enu_m_s", "wind_y_enu_m_s", "wind_z_enu_m_s",
    "u1", "u2", "u3", "u4",
    "on_ground",
)  # fmt: skip


class BridgeError(RuntimeError):
    """The bridge could not start or PX4 broke the lockstep: the message says which."""


def px4_airframe_params(cfg: FlowdroneConfig) -> dict[str, float]:
    """PX4 parameters that make PX4's allocator and position controller match the simulated X500: the
    rotor geometry (CA_ROTOR*: quad-X, PX4's order), the yaw moment ratio, the nominal hover thrust (the
    controllers' ``vehicle.*``, not the sim-only scales), and the rate loop gains of ``sim.rate_loop``."""
    v = cfg.vehicle
    d = v.arm_length_m * math.sqrt(0.5)
    km = v.torque_coeff_nm_s2 / v.thrust_coeff_n_s2
    params: dict[str, float] = {"CA_AIRFRAME": 0, "CA_ROTOR_COUNT": 4}
    # motor 1 front right CCW, 2 rear left CCW, 3 front left CW, 4 rear right CW (FRD, m)
    for i, (px, py, spin) in enumerate(((d, d, 1), (-d, -d, 1), (d, -d, -1), (-d, d, -1))):
        params[f"CA_ROTOR{i}_PX"] = px
        params[f"CA_ROTOR{i}_PY"] = py
        params[f"CA_ROTOR{i}_KM"] = km * spin
    params["MPC_THR_HOVER"] = round(v.mass_kg * 9.80665 / v.max_thrust_n, 4)
    for name, value in cfg.sim.rate_loop.model_dump().items():
        params[name] = float(value)
    return params


@dataclass(frozen=True)
class BridgeOptions:
    instance: int = 0
    seed: int = 0
    speed_factor: float = 1.0
    sensor_noise: float = 1.0  # every sensor error times this (0: perfect sensors)
    gps_wander_m: float | None = None  # None: Gazebo's (mm); else a receiver outdoors (SensorErrors)
    mast_url: str | None = None  # the MAST side channel (udp://HOST:PORT), None: off
    mast_truth: bool = True
    truth_path: Path | None = None
    accept_timeout_s: float = 60.0

    def sensor_errors(self) -> SensorErrors:
        errors = SensorErrors()
        if self.gps_wander_m is not None:
            errors = errors.with_gps_wander(self.gps_wander_m)
        return errors.scaled(self.sensor_noise)

    def validated(self) -> BridgeOptions:
        if not 0 <= self.instance < 10:
            raise ValueError(f"bridge instance {self.instance}: must be 0..9")
        if self.seed < 0:
            raise ValueError(f"bridge seed {self.seed}: must be >= 0")
        if not (math.isfinite(self.speed_factor) and 0.5 <= self.speed_factor <= 10.0):
            raise ValueError(f"bridge speed factor {self.speed_factor}: must be within 0.5 .. 10")
        self.sensor_errors()  # their own range checks
        if not (math.isfinite(self.accept_timeout_s) and 0 < self.accept_timeout_s <= 600):
            raise ValueError(f"bridge accept timeout {self.accept_timeout_s}: must be within 0 .. 600 s")
        return self


class Px4Bridge:
    """One simulated vehicle serving one PX4 SITL; :meth:`listen` then :meth:`run`."""

    def __init__(
        self, cfg: FlowdroneConfig, options: BridgeOptions, say: Callable[[str], None] | None = None
    ) -> None:
        from sim.build import mission_gust, true_drag_model, true_quadrotor_params
        from sim.mavlink_vehicle import seeded_rngs
        from sim.mavlink_wind import KeyedWind
        from sim.px4_onboard import RateGains
        from sim.quadrotor import QuadrotorSim

        self.cfg = cfg
        self.options = o = options.validated()
        self.say = say or (lambda text: None)
        gust_rng, _start_rng, daq_rng = seeded_rngs(o.seed)
        self.wind = KeyedWind(mission_gust(cfg.mission, gust_rng))
        sensor_rng = np.random.default_rng(np.random.SeedSequence(o.seed, spawn_key=(SENSOR_STREAM,)))
        self.sensors = SensorModel(sensor_rng, o.sensor_errors(), HOME)
        self.sim = QuadrotorSim(
            true_quadrotor_params(cfg),
            RateGains.from_params(cfg.sim.rate_loop.model_dump()),
            physics_rate_hz=PHYSICS_RATE_HZ,
            drag=true_drag_model(cfg),
            wind=self.wind,
            kernel=False,  # the motors are PX4's: the Python step drives them directly
        )
        self.sim.disable_collisions()
        self.dt_s = self.sim.dt_s
        sp = cfg.mission.setpoint_enu_m
        self.ground_z_m = 0.0
        self.ground_xy = (float(sp[0]), float(sp[1]))  # below the mission's hover point
        self.ground_quat = np.array([1.0, 0.0, 0.0, 0.0])
        self.on_ground = True
        self.k = 0  # steps taken
        self.motors = (0.0, 0.0, 0.0, 0.0)
        self.armed = False
        self.lockstep = False
        self.actuator_messages = 0
        self.state = self._ground_state(0.0)
        self._prev_vel = np.zeros(3)
        self._next_mag_s = 0.0
        self._next_baro_s = 0.0
        self._next_gps_s = 0.0
        self._last_mag_s = -1.0 / MAG_RATE_HZ
        self._last_gps_s = -1.0 / GPS_RATE_HZ
        self._rows: list[list[float]] = []
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=51)  # a simulator's ids
        self.mast = None
        if o.mast_url is not None:
            from flowdrone_app.backends.mast_link import parse_mast_url
            from sim.mavlink_mast import MastStreamer

            host, port = parse_mast_url(o.mast_url)
            self.mast = MastStreamer(host, port, daq_rng, self.wind, lambda: self.state, truth=o.mast_truth)
        self._server: socket.socket | None = None
        self._conn: socket.socket | None = None
        self._next_mast_s = 0.0
        self.stop_requested = False
        self.px4_pgid: int | None = None  # PX4's process group (told by the app), stopped if it dies
        self.orphaned_at_s: float | None = None
        self._down_since_s: float | None = None

    @property
    def port(self) -> int:
        return SIMULATOR_PORT + self.options.instance

    @property
    def t_s(self) -> float:
        """Simulated time: PX4's clock in lockstep (seconds since the bridge started)."""
        return self.k * self.dt_s

    # --- lifecycle -----------------------------------------------------------------------------
    def listen(self) -> None:
        """Open the TCP server PX4 connects to (loopback only)."""
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            server.bind(("127.0.0.1", self.port))
        except OSError as exc:
            server.close()
            raise BridgeError(
                f"simulator port TCP {self.port} (instance {self.options.instance}) is in use: {exc.strerror}"
            ) from None
        server.listen(1)
        self._server = server
        self.say(f"listening for PX4's simulator_mavlink on TCP 127.0.0.1:{self.port}")

    def close(self) -> None:
        for s in (self._conn, self._server):
            if s is not None:
                s.close()
        self._conn = self._server = None
        if self.mast is not None:
            self.mast.close()
        self.sim.close()
        self.save_truth()

    def save_truth(self) -> None:
        """The true state's record (``.npz``: ``rows``, ``columns``, ``wind_key_s``: NaN when never keyed)."""
        path = self.options.truth_path
        if path is not None and self._rows:
            key = self.wind.key_s
            with open(path, "wb") as f:
                np.savez(
                    f,
                    rows=np.array(self._rows, dtype=float),
                    columns=np.array(TRUTH_COLUMNS),
                    wind_key_s=np.array(math.nan if key is None else key),
                )

    def accept(self) -> None:
        assert self._server is not None
        self._server.settimeout(self.options.accept_timeout_s)
        try:
            conn, _ = self._server.accept()
        except TimeoutError:
            raise BridgeError(
                f"PX4 did not connect to TCP {self.port} within {self.options.accept_timeout_s:.0f} s"
            ) from None
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._conn = conn
        self.say("PX4 connected")

    # --- the lockstep loop ----------------------------------------------------------------------
    def run(self, control: Callable[[], str | None] | None = None) -> None:
        """Serve PX4 until it disconnects or ``stop`` (``control`` is polled for lines every 10 steps)."""
        if self._conn is None:
            self.accept()
        conn = self._conn
        assert conn is not None
        if self.mast is not None:
            self.mast.open_blocking()
        speed = self.options.speed_factor
        wall0 = time.monotonic()
        report_at = 10.0
        while not self.stop_requested:
            self._step()
            self._send_sensors(conn)
            if self.mast is not None and self.t_s >= self._next_mast_s:
                self.mast.send_now()
                self._next_mast_s += 0.005
            if self.lockstep:
                self._await_actuators(conn)
            else:
                self._drain(conn, block=False)
            ahead = wall0 + self.t_s / speed - time.monotonic()
            if ahead > 0:
                time.sleep(ahead)
            if control is not None and self.k % 10 == 0:
                line = control()
                if line is not None:
                    self._control(line)
                self._orphan_watch()
            if self.t_s >= report_at:
                wall = time.monotonic() - wall0
                where = "on the ground" if self.on_ground else f"{self.state.pos_enu_m[2]:.2f} m up"
                armed = "armed" if self.armed else "disarmed"
                pace = f"x{self.t_s / wall:.2f} real time"
                self.say(
                    f"t {self.t_s:.0f} s: {pace}, {self.actuator_messages} actuator messages, "
                    f"{armed}, {where}"
                )
                report_at += 10.0

    def _control(self, line: str) -> None:
        word, _, arg = line.strip().partition(" ")
        if word == "key":
            if self.wind.key(self.t_s):
                self.say(f"wind keyed at t {self.t_s:.3f} s (mission time 0)")
        elif word == "stop":
            self.stop_requested = True
        elif word == "px4-pgid" and arg.strip().isdigit():
            self.px4_pgid = int(arg)
        elif word == "orphaned":
            if self.orphaned_at_s is None:
                self.orphaned_at_s = self.t_s
                self.say(
                    f"the app is gone (t {self.t_s:.2f} s): flying on for PX4's failsafe, until it has "
                    f"landed and disarmed ({ORPHAN_SETTLE_S:.0f} s) or {ORPHAN_LIMIT_S:.0f} s have passed; "
                    "then PX4 is stopped"
                )
        elif word:
            self.say(f"unknown control line {line.strip()!r} (expected key, stop, px4-pgid N)")

    def _orphan_watch(self) -> None:
        """With the app gone, the vehicle still flies (PX4's offboard-loss failsafe brings it down, as
        on a real one); once it has been on the ground disarmed for ORPHAN_SETTLE_S, or after
        ORPHAN_LIMIT_S, PX4 is stopped (nobody else would) and the bridge ends."""
        if self.orphaned_at_s is None:
            return
        if self.armed or not self.on_ground:
            self._down_since_s = None
        elif self._down_since_s is None:
            self._down_since_s = self.t_s
        settled = self._down_since_s is not None and self.t_s - self._down_since_s >= ORPHAN_SETTLE_S
        if settled or self.t_s - self.orphaned_at_s >= ORPHAN_LIMIT_S:
            why = "landed and disarmed" if settled else f"{ORPHAN_LIMIT_S:.0f} s without the app"
            self.say(f"{why} at t {self.t_s:.2f} s: stopping PX4")
            if self.px4_pgid is not None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(self.px4_pgid, signal.SIGTERM)
            self.stop_requested = True

    def _await_actuators(self, conn: socket.socket) -> None:
        """Block until PX4's HIL_ACTUATOR_CONTROLS for this step arrives."""
        before = self.actuator_messages
        deadline = time.monotonic() + ACTUATOR_TIMEOUT_S
        while self.actuator_messages == before and not self.stop_requested:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BridgeError(
                    f"PX4 sent no actuator outputs for {ACTUATOR_TIMEOUT_S:.0f} s at t {self.t_s:.3f} s "
                    "(lockstep broken: PX4 hung or stopped)"
                )
            self._drain(conn, block=True, timeout_s=left)

    def _drain(self, conn: socket.socket, block: bool, timeout_s: float = 0.0) -> None:
        ready, _, _ = select.select([conn], [], [], timeout_s if block else 0.0)
        if not ready:
            return
        data = conn.recv(65536)
        if not data:
            self.stop_requested = True
            self.say(f"PX4 closed the simulator link at t {self.t_s:.3f} s")
            raise ConnectionResetError("PX4 closed the simulator link")
        for msg in self.mav.parse_buffer(data) or ():
            self._on_message(msg)

    def _on_message(self, msg: Any) -> None:
        if msg.get_msgId() != mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
            return  # its HEARTBEAT, its request for HIL_STATE_QUATERNION (sent anyway)
        self.actuator_messages += 1
        if not self.lockstep:
            self.lockstep = True
            self.say(f"lockstep from t {self.t_s:.3f} s (PX4's first actuator outputs)")
        self.armed = bool(msg.mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        c = msg.controls
        if self.armed:
            self.motors = (float(c[0]), float(c[1]), float(c[2]), float(c[3]))
        else:
            self.motors = (0.0, 0.0, 0.0, 0.0)

    # --- physics --------------------------------------------------------------------------------
    def _step(self) -> None:
        sim, t = self.sim, self.t_s
        u = tuple(min(max(x, 0.0), 1.0) if math.isfinite(x) else 0.0 for x in self.motors)
        thrust_n = sum(u) * sim.params.rotor_max_thrust_n
        if self.on_ground:
            if thrust_n <= sim.params.mass_kg * 9.80665:
                self.k += 1
                self.state = self._ground_state(self.t_s)
                self._record(u)
                self._prev_vel = np.zeros(3)
                return
            st = self.state  # lift-off: the rotors have spun up against the ground
            sim.reset(pos_enu_m=st.pos_enu_m, quat_enu_flu=st.quat_enu_flu, t_s=t, rotors_at_hover=True)
            self.on_ground = False
        sim.set_motor_outputs(u)  # type: ignore[arg-type]
        sim.step(1)
        self.k += 1
        st = sim.state()
        if st.pos_enu_m[2] <= self.ground_z_m and st.vel_enu_m_s[2] <= 0.0:
            if st.vel_enu_m_s[2] < -HARD_LANDING_M_S:
                self.say(f"hard landing at {-st.vel_enu_m_s[2]:.1f} m/s (t {self.t_s:.2f} s)")
            from flowdrone_app.core.frames import quat_from_euler, quat_to_euler

            self.on_ground = True
            self.ground_xy = (float(st.pos_enu_m[0]), float(st.pos_enu_m[1]))
            self.ground_quat = quat_from_euler(0.0, 0.0, quat_to_euler(st.quat_enu_flu)[2])
            st = self._ground_state(self.t_s)
        self.state = VehicleState(
            t_s=self.t_s,
            pos_enu_m=st.pos_enu_m,
            vel_enu_m_s=st.vel_enu_m_s,
            quat_enu_flu=st.quat_enu_flu,
            rate_flu_rad_s=st.rate_flu_rad_s,
        )
        self._record(u)

    def _ground_state(self, t_s: float) -> VehicleState:
        x, y = self.ground_xy
        return VehicleState(
            t_s=t_s,
            pos_enu_m=np.array([x, y, self.ground_z_m]),
            vel_enu_m_s=np.zeros(3),
            quat_enu_flu=self.ground_quat,
            rate_flu_rad_s=np.zeros(3),
        )

    def _record(self, u: tuple[float, ...]) -> None:
        if self.k % RECORD_EVERY:
            return
        st = self.state
        w = self.wind.velocity_xyz(self.t_s)
        self._rows.append(
            [
                self.t_s,
                *st.pos_enu_m.tolist(),
                *st.vel_enu_m_s.tolist(),
                *st.quat_enu_flu.tolist(),
                *st.rate_flu_rad_s.tolist(),
                *w,
                *u,
                float(self.on_ground),
            ]
        )

    # --- sensors --------------------------------------------------------------------------------
    def _send_sensors(self, conn: socket.socket) -> None:
        st, t, mav = self.state, self.t_s, self.mav
        accel = (st.vel_enu_m_s - self._prev_vel) / self.dt_s
        self._prev_vel = np.array(st.vel_enu_m_s, dtype=float)
        imu = self.sensors.imu(st, accel, self.dt_s)
        fields = ACCEL | GYRO
        mag = (0.0, 0.0, 0.0)
        if t >= self._next_mag_s:
            mag = tuple(self.sensors.mag_gauss(st, t - self._last_mag_s).tolist())  # type: ignore[assignment]
            self._last_mag_s = t
            self._next_mag_s += 1.0 / MAG_RATE_HZ
            fields |= MAG
        pressure_hpa, pressure_alt, temp_c = 0.0, 0.0, 0.0
        if t >= self._next_baro_s:
            pressure_hpa, pressure_alt, temp_c = self.sensors.baro(st)
            self._next_baro_s += 1.0 / BARO_RATE_HZ
            fields |= BARO
        t_us = round(t * 1e6)
        a, g = imu.accel_frd_m_s2, imu.gyro_frd_rad_s
        out = mav.hil_sensor_encode(
            t_us, a[0], a[1], a[2], g[0], g[1], g[2], mag[0], mag[1], mag[2],
            pressure_hpa, 0.0, pressure_alt, temp_c, fields, 0,
        ).pack(mav)  # fmt: skip
        if t >= self._next_gps_s:
            gps = self.sensors.gps(st, t - self._last_gps_s)
            self._last_gps_s = t
            self._next_gps_s += 1.0 / GPS_RATE_HZ
            vn, ve, vd = gps.vel_ned_m_s.tolist()
            ground_speed = math.hypot(vn, ve)
            cog = round(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) if ground_speed > 0.1 else 65535
            out += mav.hil_gps_encode(
                t_us, 3, round(gps.lat_deg * 1e7), round(gps.lon_deg * 1e7),
                round(gps.alt_amsl_m * 1000), int(gps.eph_m * 100), int(gps.epv_m * 100),
                min(65535, round(ground_speed * 100)),
                *(max(-32768, min(32767, round(x * 100))) for x in (vn, ve, vd)),
                cog, 10, 0, 0,
            ).pack(mav)  # fmt: skip
        if self.k % TRUTH_EVERY == 0:
            out += self._truth_message(st, accel, t_us)
        conn.sendall(out)

    def _truth_message(self, st: VehicleState, accel_enu: np.ndarray, t_us: int) -> bytes:
        from flowdrone_app.core.frames import quat_enu_flu_to_ned_frd

        mav = self.mav
        q = quat_enu_flu_to_ned_frd(st.quat_enu_flu)
        lat, lon = self.sensors.geodetic(float(st.pos_enu_m[0]), float(st.pos_enu_m[1]))
        v = st.vel_enu_m_s
        w = st.rate_flu_rad_s
        mg = 1000.0 / 9.80665

        def i16(x: float) -> int:  # the message's int16 fields (cm/s, mG): a touchdown's spike clipped
            return max(-32768, min(32767, round(x)))

        return bytes(
            mav.hil_state_quaternion_encode(
                t_us, [float(x) for x in q], float(w[0]), float(-w[1]), float(-w[2]),
                round(lat * 1e7), round(lon * 1e7),
                round((self.sensors.alt0_m + float(st.pos_enu_m[2])) * 1000),
                i16(v[1] * 100), i16(v[0] * 100), i16(-v[2] * 100), 0, 0,
                i16(accel_enu[1] * mg), i16(accel_enu[0] * mg), i16(-accel_enu[2] * mg),
            ).pack(mav)
        )  # fmt: skip


# --- the program: ``python -m sim.px4_sitl.bridge`` --------------------------------------------------
def _stdin_lines() -> Callable[[], str | None]:
    """A poll of stdin for one line (None: nothing yet); EOF (the app gone) reads as ``orphaned``."""
    fd = sys.stdin.fileno()
    os.set_blocking(fd, False)
    pending = bytearray()

    def poll() -> str | None:
        try:
            chunk = os.read(fd, 4096)
        except BlockingIOError:
            chunk = None
        if chunk == b"":  # the app is gone: the vehicle flies on for PX4's failsafe (_orphan_watch)
            return "orphaned"
        if chunk:
            pending.extend(chunk)
        if b"\n" in pending:
            line, _, rest = bytes(pending).partition(b"\n")
            pending[:] = rest
            return line.decode("utf-8", "replace")
        return None

    return poll


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim.px4_sitl.bridge",
        description="FlowDrone's simulated X500 as PX4 SITL's simulator (simulator_mavlink, lockstep)",
    )
    parser.add_argument(
        "--config-json", type=Path, required=True, help="the flight's validated configuration"
    )
    parser.add_argument("--instance", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--speed-factor", type=float, default=1.0)
    parser.add_argument("--sensor-noise", type=float, default=1.0)
    parser.add_argument("--gps-wander-m", type=float, default=None)
    parser.add_argument("--mast-url", default=None)
    parser.add_argument("--no-mast-truth", action="store_true")
    parser.add_argument("--truth", type=Path, default=None, help="where the true state is saved (.npz)")
    args = parser.parse_args(argv)

    console = {"open": True}

    def say(text: str) -> None:
        """A line for the app; once the app is gone (its pipe broken) the bridge flies on silently."""
        if not console["open"]:
            return
        try:
            print(f"px4-bridge: {text}", flush=True)
        except OSError:  # BrokenPipeError: nobody reads any more
            console["open"] = False
            with contextlib.suppress(OSError):
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())  # so that the interpreter's exit flush fails no more

    try:
        cfg = FlowdroneConfig.model_validate_json(args.config_json.read_text(encoding="utf-8"))
        options = BridgeOptions(
            instance=args.instance,
            seed=args.seed,
            speed_factor=args.speed_factor,
            sensor_noise=args.sensor_noise,
            gps_wander_m=args.gps_wander_m,
            mast_url=args.mast_url,
            mast_truth=not args.no_mast_truth,
            truth_path=args.truth,
        )
        bridge = Px4Bridge(cfg, options, say)
    except (OSError, ValueError) as exc:
        print(f"px4-bridge: error: {exc}", file=sys.stderr, flush=True)
        return 2
    stop = False

    def on_signal(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True
        bridge.stop_requested = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        bridge.listen()
        bridge.accept()
        bridge.run(_stdin_lines())
    except ConnectionResetError:
        pass  # PX4 stopped: the normal end
    except BridgeError as exc:
        with contextlib.suppress(OSError):
            print(f"px4-bridge: error: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        bridge.close()
        say(
            f"stopped at t {bridge.t_s:.2f} s after {bridge.k} steps, {bridge.actuator_messages} actuator "
            f"messages{' (stopped)' if stop else ''}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
