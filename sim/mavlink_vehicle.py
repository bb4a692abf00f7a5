"""``MavlinkSimVehicle``: the bundled simulator in real time, behind a PX4-like MAVLink interface.

The real MAVSDK library (the app's ``MavsdkVehicle``) and any ground station (QGroundControl,
pymavlink) fly it as they would fly PX4 SITL: HEARTBEAT (autopilot PX4, quadrotor, PX4 custom modes),
COMMAND_LONG / COMMAND_INT with COMMAND_ACK, offboard setpoints, parameters and telemetry in NED/FRD.
MAVLink 2 with pymavlink's ``common`` dialect.

Parts, each in its own module:

* physics: ``sim.quadrotor.QuadrotorSim`` built by ``sim.build.build_quadrotor`` (the same pybullet
  vehicle, PX4 rate loop and mixer as the lockstep backend), stepped at 240 Hz and caught up with the
  wall clock (``time.monotonic()`` since boot) every few milliseconds: step ``k`` is due at boot +
  ``k * dt``, so it never drifts. The simulator's own ground plane would kick a body resting at z = 0
  out (its collision box reaches below the centre), so the body is taken out of pybullet's collisions
  and sits on a kinematic ground at the start height instead: held still while landed, let go when
  the commanded thrust exceeds its weight, caught again when it comes down;
* :mod:`sim.mavlink_commander`: arming, modes (Hold, Takeoff, Land fly the PX4 position controller
  port, ``flowdrone_app.config.builders.build_px4``; Offboard flies the setpoints), the offboard rules
  and failsafe;
* :mod:`sim.mavlink_protocol`: the MAVLink conversation (commands and ACKs, setpoints, parameters);
* :mod:`sim.mavlink_telemetry`: the streams; :mod:`sim.mavlink_params`: the parameters;
* :mod:`sim.mavlink_link`: the UDP links, bound to ``--bind`` (loopback unless asked; a warning when
  not), each datagram parsed on its own so that bad data costs only itself (counted in
  :attr:`MavlinkSimVehicle.link_stats`); :mod:`sim.mavlink_mast`: the MAST side channel
  (:mod:`flowdrone_app.backends.mast_link`), 1 kHz voltages sent every 5 ms;
* :mod:`sim.mavlink_wind`: the wind, keyed to the first OFFBOARD entry.

Randomness is derived exactly as ``flowdrone fly`` does for the lockstep backend
(``flowdrone_app.app.fly`` and ``flowdrone_app.backends.factory.make_vehicle``), see :func:`seeded_rngs`,
so a seed gives the same gust and the same MAST as ``fly --backend sim --seed N``.

Wind time 0 is the moment the vehicle first enters OFFBOARD: the wind-tunnel operator's fans are keyed
to the controller taking over (the paper, Sec. V-A), and the app's mission time 0 is its offboard
start. There is no wind before.

Every setpoint that arrives is stamped (``time.monotonic()``, in ``setpoint_arrivals``) and counted
(``setpoint_count``), for latency and gap benchmarks.

Link faults, as PX4's MAV_CMD_INJECT_FAILURE names them (``--inject-fault link:TYPE@T:S``, repeatable;
:mod:`flowdrone_app.core.faults`): from mission time T (s since the first OFFBOARD entry, the app's
mission time 0) for S s, the incoming setpoints are ``off`` (all dropped: PX4's offboard-loss failsafe
fires after COM_OF_LOSS_T, as for a real loss), ``delayed`` (each reaches the rate loop 0.3 s after it
arrived, in order; the loss timer counts it then) or ``intermittent`` (every other one dropped).
Heartbeats, commands and telemetry are not touched. A line says when each starts and ends; the counts
are ``setpoints_dropped``, ``setpoints_delayed`` and ``link_faults`` (per fault).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import math
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from flowdrone_app.backends.daq import DaqError
from flowdrone_app.backends.mast_link import DEFAULT_URL as DEFAULT_MAST_URL
from flowdrone_app.backends.mast_link import SEND_PERIOD_S, MastLinkError, parse_mast_url
from flowdrone_app.config.loader import ConfigError
from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.faults import Fault, FaultSpecError
from flowdrone_app.core.frames import quat_from_euler, quat_to_euler
from flowdrone_app.core.types import VehicleState
from sim.mavlink_commander import SEVERITY_WARNING, Commander, Event, LandedState
from sim.mavlink_link import (
    Fanout,
    LinkStats,
    LinkUrl,
    MavlinkLink,
    check_bind,
    exposure_warning,
    parse_link_url,
)
from sim.mavlink_params import OBL_ACT_HOLD, OBL_ACT_LAND, OBL_ACT_RETURN, ParamError, ParamTable
from sim.mavlink_protocol import AUTOPILOT_COMPONENT, LinkFaultRecord, Px4Protocol
from sim.mavlink_px4 import FlightMode
from sim.mavlink_estimate import ESTIMATORS, EstimateModel, check_origin_offset
from sim.mavlink_telemetry import PX4_SITL_ORIGIN, Snapshot, Telemetry
from sim.mavlink_wind import KeyedWind
from sim.vehicle_cli import DEFAULT_BIND, DEFAULT_URL, OF_LOSS_ACTION_NAMES, add_sim_vehicle_parser

if TYPE_CHECKING:  # pybullet is imported when a vehicle is built, not with this module (the CLI)
    from sim.mavlink_mast import MastStreamer
    from sim.quadrotor import QuadrotorSim

_M = mavlink2
HARD_LANDING_M_S = 2.0  # a touchdown faster than this is reported


def seeded_rngs(seed: int) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """(gust, start, daq) generators, derived exactly as ``flowdrone fly`` derives them for the sim."""
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    vehicle_rng, daq_rng = rng.spawn(2)
    gust_rng, start_rng = vehicle_rng.spawn(2)
    return gust_rng, start_rng, daq_rng


_OPTION_OF_PARAM = {
    "COM_OF_LOSS_T": "--of-loss-timeout-s",
    "MIS_TAKEOFF_ALT": "--takeoff-alt-m",
    "COM_DISARM_LAND": "--disarm-land-s",
    "COM_DISARM_PRFLT": "disarm_preflight_s",
}


OF_LOSS_ACTIONS = dict(zip(OF_LOSS_ACTION_NAMES, (OBL_ACT_HOLD, OBL_ACT_LAND, OBL_ACT_RETURN), strict=True))


PX4_SITL_READY_S = 36.0  # PX4 v1.15.2 SITL (SIH): "Ready for takeoff!" 35.1-36.5 s after boot
MAX_READY_AFTER_S = 600.0
ESTIMATE_STREAM = 7  # the seed's spawn key for the estimate's errors
TRUTH_PERIOD_S = 0.02  # --truth-out: the true state at 50 Hz, as the PX4 simulator bridge keeps it


@dataclass(frozen=True)
class SimVehicleOptions:
    """How the vehicle runs; PX4 parameter names where PX4 has one (defaults are PX4's)."""

    urls: tuple[str, ...] = (DEFAULT_URL,)
    bind: str = DEFAULT_BIND  # the MAVLink sockets' local address (--bind); loopback unless asked
    mast_url: str | None = DEFAULT_MAST_URL  # None: no MAST side channel
    mast_truth: bool = True  # send the true wind and relative air with the voltages
    seed: int = 0
    of_loss_action: str = "hold"  # COM_OBL_RC_ACT: "hold" (5), "land" (4) or "return" (3)
    of_loss_timeout_s: float = 1.0  # COM_OF_LOSS_T
    takeoff_alt_m: float | None = None  # MIS_TAKEOFF_ALT; None: the mission's hover height (1 m)
    disarm_land_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    ready_after_s: float = PX4_SITL_READY_S  # preflight checks pass this long after boot (EKF2 converging)
    estimator: str = (
        "px4-sitl"  # what the telemetry reports: EKF2-like errors (sim.mavlink_estimate), or "ideal"
    )
    origin_offset_enu_m: tuple[float, float, float] | None = None  # estimate - truth at boot; None: drawn
    ignore_setpoints: bool = False  # fault injection: drop every incoming setpoint, as a broken link would
    faults: tuple[Fault, ...] = ()  # --inject-fault: link faults only (link:off / delayed / intermittent)
    sysid: int = 1
    origin: tuple[float, float, float] = PX4_SITL_ORIGIN  # lat deg, lon deg, alt m AMSL of ENU (0, 0, 0)
    start_enu_m: tuple[float, float, float] | None = None  # None: under the mission's setpoint, on z = 0
    truth_out: Path | None = None  # --truth-out: the true state kept here (.npz) when the vehicle stops

    def validated(self) -> SimVehicleOptions:
        """Check every option; :class:`ConfigError` names the bad one."""
        if not self.urls:
            raise ConfigError("the vehicle needs at least one --url")
        check_bind([parse_link_url(url) for url in self.urls], self.bind)
        if self.mast_url is not None:
            try:
                parse_mast_url(self.mast_url)
            except MastLinkError as exc:
                raise ConfigError(f"--mast-url: {exc}") from None
        if self.of_loss_action not in OF_LOSS_ACTIONS:
            raise ConfigError(
                f"--of-loss-action {self.of_loss_action!r}: expected one of {', '.join(OF_LOSS_ACTIONS)}"
            )
        if self.seed < 0:
            raise ConfigError(f"--seed {self.seed}: must be >= 0")
        if not 1 <= self.sysid <= 254:
            raise ConfigError(f"--sysid {self.sysid}: must be 1..254")
        if not (math.isfinite(self.ready_after_s) and 0 <= self.ready_after_s <= MAX_READY_AFTER_S):
            raise ConfigError(
                f"--ready-after-s {self.ready_after_s}: must be within 0 .. {MAX_READY_AFTER_S:g} s"
            )
        self._check_estimator()
        self._check_truth_out()
        for fault in self.faults:
            if fault.target != "link":
                raise ConfigError(
                    f"--inject-fault {fault.text!r}: the sim vehicle injects link faults only "
                    f"(link:off, link:delayed, link:intermittent), not {fault.target} faults"
                )
        try:
            self.param_table()
        except ParamError as exc:
            raise ConfigError(f"{_OPTION_OF_PARAM.get(exc.name, 'vehicle parameter')}: {exc}") from None
        return self

    def _check_truth_out(self) -> None:
        if self.truth_out is not None:
            out = Path(self.truth_out)
            if out.suffix != ".npz" or out.is_dir() or not out.parent.is_dir():
                raise ConfigError(
                    f"--truth-out {out}: a .npz file in an existing folder (the true state is kept there)"
                )

    def _check_estimator(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"--estimator {self.estimator!r}: expected one of {', '.join(ESTIMATORS)}")
        if self.origin_offset_enu_m is not None:
            try:
                check_origin_offset(self.origin_offset_enu_m)
            except ValueError as exc:
                raise ConfigError(f"--origin-offset-m: {exc}") from None

    def param_table(self, mission_hover_alt_m: float = 1.0) -> ParamTable:
        return ParamTable(
            {
                "COM_OF_LOSS_T": self.of_loss_timeout_s,
                "COM_OBL_RC_ACT": OF_LOSS_ACTIONS[self.of_loss_action],
                "MIS_TAKEOFF_ALT": mission_hover_alt_m if self.takeoff_alt_m is None else self.takeoff_alt_m,
                "COM_DISARM_LAND": self.disarm_land_s,
                "COM_DISARM_PRFLT": self.disarm_preflight_s,
                "MAV_SYS_ID": self.sysid,
            }
        )


class MavlinkSimVehicle:
    """The real-time simulated PX4 vehicle. ``async with`` starts it (links, physics, telemetry)."""

    name = "sim-mavlink"

    def __init__(
        self,
        cfg: FlowdroneConfig,
        options: SimVehicleOptions | None = None,
        on_event: Callable[[str], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.options = (options or SimVehicleOptions()).validated()
        self.on_event = on_event
        o = self.options
        sp = cfg.mission.setpoint_enu_m
        start = o.start_enu_m if o.start_enu_m is not None else (sp[0], sp[1], 0.0)
        self.start_enu_m = np.array(start, dtype=float)
        self.params = o.param_table(mission_hover_alt_m=float(sp[2] - self.start_enu_m[2]))
        self.link_urls: list[LinkUrl] = [parse_link_url(u) for u in o.urls]
        gust_rng, _start_rng, self._daq_rng = seeded_rngs(o.seed)
        from sim.build import mission_gust

        self.wind = KeyedWind(mission_gust(cfg.mission, gust_rng))
        self.boot_monotonic_s = 0.0
        self.links: list[MavlinkLink] = []
        self.mast: MastStreamer | None = None
        self._sim: QuadrotorSim | None = None
        self._commander: Commander | None = None
        self._telemetry: Telemetry | None = None
        self._protocol: Px4Protocol | None = None
        self._task: asyncio.Task[None] | None = None
        self._k = 0
        self._state: VehicleState | None = None
        self._on_ground = True
        self._ground_xy = (float(self.start_enu_m[0]), float(self.start_enu_m[1]))
        self._ground_quat = np.array([1.0, 0.0, 0.0, 0.0])  # level, heading kept from the touchdown
        self._command_thrust = 0.0
        self._next_mast_s = 0.0
        self._announced: tuple[bool, FlightMode] | None = None
        self._home_announced: tuple[float, ...] | None = None
        self._text_id = 0
        self._truth_rows: list[list[float]] = []
        self._next_truth_s = 0.0

    # --- lifecycle -----------------------------------------------------------------------------
    async def __aenter__(self) -> Self:
        try:
            await self._open()
        except BaseException:
            self._close()
            raise
        return self

    async def _open(self) -> None:
        from flowdrone_app.config.builders import build_px4
        from sim.build import build_quadrotor
        from sim.mavlink_mast import MastStreamer

        o = self.options
        self._sim = sim = build_quadrotor(self.cfg, self.wind)
        sim.disable_collisions()  # its ground plane would kick a vehicle resting at z = 0 upward
        # what EKF2 would report (its own random stream: the gust, start and MAST draws stay the seed's);
        # the flight modes fly it, as PX4's do, and the telemetry reports it
        est_rng = np.random.default_rng(np.random.SeedSequence(o.seed, spawn_key=(ESTIMATE_STREAM,)))
        self.estimate = EstimateModel(o.estimator, est_rng, o.origin_offset_enu_m)
        self._commander = Commander(
            self.params,
            build_px4(self.cfg),
            thrust_norm_per_n=self.cfg.vehicle.thrust_n_to_norm(1.0),
            home_enu_m=self.start_enu_m + self.estimate.origin_offset_enu_m,  # in the estimate's frame
            ready_after_s=o.ready_after_s,
            nav_rate_hz=self.cfg.sim.control_rate_hz,
        )
        self.links = [MavlinkLink(url, self._on_message, o.bind, self._say) for url in self.link_urls]
        mav = mavlink2.MAVLink(Fanout(self.links), srcSystem=o.sysid, srcComponent=AUTOPILOT_COMPONENT)
        self._telemetry = Telemetry(mav, o.origin)
        self._protocol = Px4Protocol(self, mav)
        if o.mast_url is not None:
            host, port = parse_mast_url(o.mast_url)
            self.mast = MastStreamer(
                host, port, self._daq_rng, self.wind, self._current_state, truth=o.mast_truth, bind=o.bind
            )
        # boot: time 0, on the ground (before a link can deliver the first message)
        self.boot_monotonic_s = time.monotonic()
        self._k = 0
        self._on_ground = True
        self._state = self._ground_state(0.0)
        for link in self.links:
            await link.open()
        if self.mast is not None:
            await self.mast.open()
        self._task = asyncio.create_task(self._run(), name="sim-vehicle")

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        self._close()

    def _close(self) -> None:
        self.keep_truth()
        for link in self.links:
            link.close()
        if self.mast is not None:
            self.mast.close()
        if self._sim is not None:
            self._sim.close()  # the only thing to make safe: pybullet's client
            self._sim = None

    async def wait(self) -> None:
        """Until the vehicle's loop ends (it only ends by failing: this raises its error)."""
        if self._task is None:
            raise RuntimeError("MavlinkSimVehicle used outside 'async with'")
        await asyncio.shield(self._task)

    # --- what tests and benchmarks look at ----------------------------------------------------
    @property
    def commander(self) -> Commander:
        if self._commander is None:
            raise RuntimeError("MavlinkSimVehicle used outside 'async with'")
        return self._commander

    @property
    def state(self) -> VehicleState:
        """The true state now (ENU/FLU; ``t_s`` is seconds since boot)."""
        return self._current_state()

    @property
    def estimated_state(self) -> VehicleState:
        """What EKF2 would report now (the truth with ``options.estimator``'s errors): what the flight
        modes fly and the telemetry reports, as on PX4."""
        return self.estimate.estimate(self._current_state())

    @property
    def mode(self) -> FlightMode:
        return self.commander.mode

    @property
    def armed(self) -> bool:
        return self.commander.armed

    @property
    def landed_state(self) -> LandedState:
        return self.commander.landed_state()

    @property
    def telemetry(self) -> Telemetry:
        if self._telemetry is None:
            raise RuntimeError("MavlinkSimVehicle used outside 'async with'")
        return self._telemetry

    @property
    def protocol(self) -> Px4Protocol:
        """The MAVLink conversation: its ``stats`` and the setpoint records."""
        if self._protocol is None:
            raise RuntimeError("MavlinkSimVehicle used outside 'async with'")
        return self._protocol

    @property
    def setpoint_arrivals(self) -> collections.deque[float]:
        """``time.monotonic()`` at the arrival of each setpoint received (the last million)."""
        return self.protocol.setpoint_arrivals

    @property
    def setpoint_count(self) -> int:
        """Setpoints received and flown (not those dropped by ``ignore_setpoints`` or a link fault; a
        delayed one counts when it reaches the rate loop)."""
        return self._protocol.setpoint_count if self._protocol is not None else 0

    @property
    def setpoints_dropped(self) -> int:
        """Setpoints lost on purpose: by ``ignore_setpoints`` or a link fault (off, intermittent)."""
        return self._protocol.setpoints_dropped if self._protocol is not None else 0

    @property
    def setpoints_delayed(self) -> int:
        """Setpoints a ``link:delayed`` fault held back (each reached the rate loop 0.3 s late)."""
        faults = self._protocol.link_faults if self._protocol is not None else None
        return faults.delayed if faults is not None else 0

    @property
    def link_faults(self) -> list[LinkFaultRecord]:
        """Each ``--inject-fault`` and what it did (``seen``, ``dropped``, ``delayed``, started, ended)."""
        faults = self._protocol.link_faults if self._protocol is not None else None
        return faults.records if faults is not None else []

    @property
    def link_stats(self) -> LinkStats:
        """What arrived on all links together, and what of it was dropped as bad data."""
        total = LinkStats()
        for link in self.links:
            s = link.stats
            total.datagrams += s.datagrams
            total.bytes_in += s.bytes_in
            total.frames += s.frames
            total.bad_datagrams += s.bad_datagrams
            total.bad_frames += s.bad_frames
            total.junk_bytes += s.junk_bytes
            total.last_error = s.last_error or total.last_error
        return total

    @property
    def local_ports(self) -> list[int]:
        """The UDP port each link sends from (udpout) or listens on (udpin)."""
        return [link.local_port for link in self.links]

    def now_s(self) -> float:
        """Seconds since boot (wall clock)."""
        return time.monotonic() - self.boot_monotonic_s

    def _current_state(self) -> VehicleState:
        if self._state is None:
            raise RuntimeError("MavlinkSimVehicle used outside 'async with'")
        return self._state

    # --- the real-time loop -------------------------------------------------------------------
    async def _run(self) -> None:
        assert self._sim is not None and self._telemetry is not None
        dt = self._sim.dt_s
        telemetry = self._telemetry
        if self.mast is not None:  # the first sample at boot, t = 0: on the 1 kHz grid
            await self.mast.send()
            self._next_mast_s = SEND_PERIOD_S
        while True:
            now = self.now_s()
            self._advance(now)
            self._after_change()
            if self.mast is not None and now >= self._next_mast_s:
                await self.mast.send()
                self._next_mast_s += SEND_PERIOD_S
                if self._next_mast_s <= now:  # late (a stall): the next packet catches up, no burst
                    self._next_mast_s = now + SEND_PERIOD_S
            telemetry.emit_due(now, self.snapshot)
            wake = min((self._k + 1) * dt, self._next_mast_s if self.mast is not None else math.inf)
            wake = min(wake, telemetry.next_due_s())
            await asyncio.sleep(max(0.0, wake - self.now_s()))

    def _advance(self, now_s: float) -> None:
        """Step the physics up to the wall clock: step ``k`` covers [k dt, (k + 1) dt)."""
        assert self._sim is not None
        dt = self._sim.dt_s
        k_due = math.floor(now_s / dt + 1e-9)
        while self._k < k_due:
            self._physics_step(self._k * dt, dt)
            self._k += 1

    def _physics_step(self, t_s: float, dt_s: float) -> None:
        sim, commander = self._sim, self._commander
        assert sim is not None and commander is not None and self._state is not None
        if self._protocol is not None and self._protocol.link_faults is not None:
            self._protocol.release_setpoints(t_s)  # a delayed setpoint reaches the rate loop now
        cmd = commander.update(t_s, self.estimate.estimate(self._state), self._on_ground)
        self._command_thrust = cmd.thrust_norm
        if self._on_ground:
            if not (commander.armed and cmd.thrust_norm > sim.hover_thrust_norm):
                self._state = self._ground_state(t_s + dt_s)
                self._record_truth(self._state)
                return
            # lift-off: the rotors spun up against the ground; the thrust now exceeds the weight
            st = self._state
            sim.reset(pos_enu_m=st.pos_enu_m, quat_enu_flu=st.quat_enu_flu, t_s=t_s, rotors_at_hover=True)
            self._on_ground = False
        sim.set_command(cmd)
        sim.step(1)
        st = sim.state()
        ground_z = float(self.start_enu_m[2])
        if st.pos_enu_m[2] <= ground_z and st.vel_enu_m_s[2] <= 0.0:
            vz = float(st.vel_enu_m_s[2])
            if vz < -HARD_LANDING_M_S:
                commander.events.append(Event(t_s, SEVERITY_WARNING, f"Hard landing at {-vz:.1f} m/s"))
            self._on_ground = True
            self._ground_xy = (float(st.pos_enu_m[0]), float(st.pos_enu_m[1]))
            self._ground_quat = quat_from_euler(0.0, 0.0, quat_to_euler(st.quat_enu_flu)[2])
            st = self._ground_state(st.t_s)
        self._state = st
        self._record_truth(st)

    def _record_truth(self, st: VehicleState) -> None:
        if self.options.truth_out is None or st.t_s + 1e-9 < self._next_truth_s:
            return
        self._truth_rows.append(
            [
                st.t_s,
                *st.pos_enu_m.tolist(),
                *st.vel_enu_m_s.tolist(),
                *st.quat_enu_flu.tolist(),
                *st.rate_flu_rad_s.tolist(),
            ]
        )
        self._next_truth_s = st.t_s + TRUTH_PERIOD_S

    def keep_truth(self) -> Path | None:
        """The true state so far into ``--truth-out`` (rows, columns, wind_key_s: the wind's start, NaN
        if never keyed), as the PX4 simulator bridge keeps it; None without ``--truth-out``."""
        out = self.options.truth_out
        if out is None or not self._truth_rows:
            return None
        from sim.backend import TRUTH_COLUMNS

        key = self.wind.key_s
        try:
            np.savez_compressed(
                out,
                rows=np.array(self._truth_rows),
                columns=np.array(TRUTH_COLUMNS),
                wind_key_s=np.array(math.nan if key is None else key),
            )
        except OSError as exc:
            self._say(f"the true state could not be kept in {out}: {exc}")
            return None
        return Path(out)

    def _ground_state(self, t_s: float) -> VehicleState:
        """At rest on the ground where it came down (level, its heading kept)."""
        x, y = self._ground_xy
        return VehicleState(
            t_s=t_s,
            pos_enu_m=np.array([x, y, float(self.start_enu_m[2])]),
            vel_enu_m_s=np.zeros(3),
            quat_enu_flu=self._ground_quat,
            rate_flu_rad_s=np.zeros(3),
        )

    def snapshot(self) -> Snapshot:
        """What the telemetry reports now."""
        c = self.commander
        return Snapshot(
            t_s=self._current_state().t_s,
            state=self.estimated_state,  # what EKF2 would say, not the truth
            armed=c.armed,
            mode=c.mode,
            landed_state=c.landed_state(),
            ready=c.ready(self.now_s()),
            home_enu_m=c.home_enu_m,  # set from the estimate at arming, as PX4 sets it
            thrust_norm=self._command_thrust,
        )

    def _after_change(self) -> None:
        """Say what happened: STATUSTEXTs and lines for the events, a heartbeat at once on a change."""
        c, telemetry = self.commander, self._telemetry
        assert telemetry is not None
        for event in c.events:
            self._text_id = self._text_id % 65535 + 1
            telemetry.statustext(event.severity, event.text, self._text_id)
            if self.on_event is not None:
                self.on_event(f"[{event.t_s:8.3f} s] {event.text}")
        c.events.clear()
        status = (c.armed, c.mode)
        if status != self._announced:
            self._announced = status
            snap = self.snapshot()
            telemetry.heartbeat(snap)
            telemetry.send(_M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, snap)
        # a home position as soon as there is one, and whenever it moves (arming sets it)
        home = tuple(c.home_enu_m.tolist()) if c.ready(self.now_s()) else None
        if home is not None and home != self._home_announced:
            self._home_announced = home
            telemetry.send(_M.MAVLINK_MSG_ID_HOME_POSITION, self.snapshot())

    def _say(self, text: str) -> None:
        if self.on_event is not None:
            self.on_event(f"[{self.now_s():8.3f} s] {text}")

    def _on_message(self, msg: Any, arrival_s: float) -> None:
        self.protocol.on_message(msg, arrival_s)
        self._after_change()


# --- command line ---------------------------------------------------------------------------------
def options_from_args(args: argparse.Namespace, cfg: FlowdroneConfig) -> SimVehicleOptions:
    mast_url = None if args.mast_url.strip().lower() == "none" else args.mast_url
    seed = cfg.sim.seed if args.seed is None else args.seed
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise ConfigError(f"--duration-s {args.duration_s}: must be positive")
    try:
        faults = tuple(Fault.parse(text) for text in args.inject_fault or ())
    except FaultSpecError as exc:
        raise ConfigError(str(exc)) from None
    return SimVehicleOptions(
        urls=tuple(args.url or (DEFAULT_URL,)),
        bind=args.bind,
        mast_url=mast_url,
        mast_truth=not args.no_mast_truth,
        seed=seed,
        of_loss_action=args.of_loss_action,
        of_loss_timeout_s=args.of_loss_timeout_s,
        takeoff_alt_m=args.takeoff_alt_m,
        disarm_land_s=args.disarm_land_s,
        ready_after_s=args.ready_after_s,
        estimator=args.estimator,
        origin_offset_enu_m=_origin_offset(args.origin_offset_m),
        ignore_setpoints=args.ignore_setpoints,
        faults=faults,
        sysid=args.sysid,
        truth_out=args.truth_out,
    ).validated()


def _origin_offset(text: str | None) -> tuple[float, float, float] | None:
    if text is None:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(
            f"--origin-offset-m {text!r}: expected E,N,U in metres, e.g. 0.4,0.5,-1.6"
        ) from None
    if len(values) != 3:
        raise ConfigError(f"--origin-offset-m {text!r}: expected three numbers E,N,U")
    return (values[0], values[1], values[2])


def _say(line: str) -> None:
    print(f"sim-vehicle: {line}", flush=True)


def _warn(line: str) -> None:
    print(f"sim-vehicle: warning: {line}", file=sys.stderr, flush=True)


async def serve(
    cfg: FlowdroneConfig,
    options: SimVehicleOptions,
    duration_s: float | None = None,
    say: Callable[[str], None] = _say,
    warn: Callable[[str], None] = _warn,
) -> None:
    """Run one vehicle until SIGINT / SIGTERM or ``duration_s``; says when it is ready and what happens,
    and warns when its MAVLink links can be reached from beyond this machine."""
    exposed = exposure_warning([parse_link_url(u) for u in options.urls], options.bind)
    if exposed is not None:
        warn(exposed)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):  # not the main thread
            loop.add_signal_handler(sig, stop.set)
    try:
        async with MavlinkSimVehicle(cfg, options, on_event=say) as vehicle:
            links = ", ".join(
                f"{url} (from UDP port {port})" if url.mode == "udpout" else f"{url}"
                for url, port in zip(vehicle.link_urls, vehicle.local_ports, strict=True)
            )
            mast = f"{options.mast_url} (1 kHz, every 5 ms)" if options.mast_url else "off"
            p = vehicle.params
            say(
                f"ready: MAVLink {links}, bound to {options.bind}, sysid {options.sysid}; MAST {mast}; "
                f"seed {options.seed}; takeoff {p['MIS_TAKEOFF_ALT']:g} m; offboard loss "
                f"{p['COM_OF_LOSS_T']:g} s -> {options.of_loss_action}"
                + ("; IGNORING SETPOINTS (fault injection)" if options.ignore_setpoints else "")
                + (
                    f"; fault injection {', '.join(f.text for f in options.faults)} (mission time)"
                    if options.faults
                    else ""
                )
            )
            waiters = [asyncio.ensure_future(stop.wait()), asyncio.ensure_future(vehicle.wait())]
            timeout = duration_s if duration_s is not None else None
            done, pending = await asyncio.wait(waiters, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()
            for task in done:
                task.result()  # the vehicle's loop failing raises here
            faults = (
                f"; link faults: {vehicle.setpoints_dropped} dropped, {vehicle.setpoints_delayed} delayed"
                if options.faults
                else ""
            )
            ls = vehicle.link_stats
            bad = (
                f"; {ls.bad_datagrams} bad datagrams dropped ({ls.bad_frames} bad frames, "
                f"{ls.junk_bytes} bytes; last: {ls.last_error})"
                if ls.bad_datagrams
                else ""
            )
            arrivals = np.array(vehicle.setpoint_arrivals)
            gap = f", longest gap {1000 * float(np.diff(arrivals).max()):.0f} ms" if arrivals.size > 1 else ""
            say(
                f"stopped after {vehicle.now_s():.1f} s ({vehicle.setpoint_count} setpoints received{gap}"
                f"{faults}{bad}; {ls.frames} frames in {ls.datagrams} datagrams)"
            )
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(sig)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim.mavlink_vehicle [options]``: the same as ``flowdrone sim-vehicle [options]``."""
    parser = argparse.ArgumentParser(prog="python -m sim.mavlink_vehicle")
    sub = parser.add_subparsers(dest="command", required=True)
    add_sim_vehicle_parser(sub)
    args = parser.parse_args(["sim-vehicle", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args))
    except (ConfigError, DaqError) as exc:
        print(f"sim-vehicle: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
