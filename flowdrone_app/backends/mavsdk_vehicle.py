"""``MavsdkVehicle``: a PX4 autopilot (hardware, SITL, or ``flowdrone sim-vehicle``) through MAVSDK.

The companion computer's side of the paper's setup: connect, wait for the autopilot and its health,
arm, take off to the mission's hover point, start offboard, stream ``set_attitude_rate`` (body FRD,
deg/s, thrust 0..1) at the control rate, then stop offboard (Hold), land and disarm.

Frames are converted here, once: telemetry (NED position and velocity, NED/FRD attitude, FRD body
rates) becomes the app's ENU/FLU :class:`VehicleState`, in the mission's frame: anchored where the
vehicle armed, directly below the mission's hover point, never at the estimator's origin (PX4's local
origin is where EKF2 started, and at rest on the ground PX4 SITL reports -0.25 .. +1.7 m of height and
0.1 .. 0.9 m of x/y, different at every boot); commands (FLU rad/s, thrust in N) become
FRD deg/s and PX4's normalized thrust through the hover-thrust calibration
(``vehicle.hover_thrust_norm``, ``VehicleConfig.thrust_n_to_norm``).

Time: the mission's waits (health, settle, landing) and the control loop run on the flight's clock,
which against PX4 SITL at a speed factor is the autopilot's own (``autopilot_time``: PX4's
timestamps), so a timeout of N s is N s of PX4's time whatever the speed.

Telemetry arrives on MAVSDK's own thread: its callbacks only store the newest sample with its
arrival time (one attribute assignment each), so reading the state never waits and the age of the
link is always known. Setpoints are sent with the plugin's synchronous call, which only queues a
MAVLink message (no acknowledgement exists for setpoints), so a tick never waits on the executor.

Safety at this edge:

* MAVSDK re-sends the last setpoint every 50 ms by itself, so a dead control loop would keep the
  vehicle flying a stale command. :meth:`emergency_stop` (thread-safe, synchronous: the loop
  watchdog calls it from its own thread while the event loop is stalled) stops offboard, which puts
  PX4 in Hold, and commands Land. ``__aexit__`` with an exception (a failed coroutine, Ctrl-C) does
  the same.
* Telemetry older than ``link.link_lost_s`` is a lost link: ``read_state`` raises (the flight
  aborts; PX4's own offboard-loss failsafe takes over if the app cannot reach it).
* If the vehicle leaves offboard for any mode the app did not ask for (a ground station's Hold or
  Return, the autopilot's own failsafe, a pilot taking over with the RC), the app stops commanding,
  ends the flight with the reason and sends no Hold or Land, not even on the way out: whoever took over
  stays in charge (a Land from the app would undo a Return home or a pilot's landing spot).
* Every refused command raises :class:`VehicleError` with MAVSDK's result code; nothing is swallowed.
  Events (mode changes, link gaps, failsafes) are kept in :attr:`events` for the flight log.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import numpy as np

from flowdrone_app.backends.vehicle import VehicleError
from flowdrone_app.config.models import GRAVITY_M_S2, FlowdroneConfig
from flowdrone_app.core.frames import quat_ned_frd_to_enu_flu
from flowdrone_app.core.px4_units import px4_rate_thrust
from flowdrone_app.core.settle import SettleTest
from flowdrone_app.core.types import RateThrustCommand, VehicleState, WindEstimate
from flowdrone_app.core.clock import Clock

log = logging.getLogger(__name__)

# PX4 modes flown by a pilot on the RC (leaving offboard for one is a takeover; the events say "pilot")
PILOT_MODES = frozenset({"MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED", "RATTITUDE"})
OFFBOARD_PRESTREAM_S = 0.5  # hover setpoints streamed before offboard is asked for
OFFBOARD_CONFIRM_S = 2.0  # after the acknowledgement, the telemetry must show OFFBOARD within this
READY_PROGRESS_S = 5.0  # while waiting for the autopilot's health, say what is missing this often
URL_SCHEMES = ("udpin://", "udpout://", "tcpin://", "tcpout://", "serial://")


def check_url(url: str) -> str:
    """A MAVSDK connection URL, or ValueError naming what is wrong with it."""
    if not url.startswith(URL_SCHEMES):
        raise ValueError(
            f"--url {url!r}: expected one of {', '.join(s + '...' for s in URL_SCHEMES)} "
            "(e.g. udpin://0.0.0.0:14540 for PX4 SITL, serial:///dev/ttyAMA0:921600 for a Pixhawk)"
        )
    if not url.startswith("serial://"):
        host, _, port = url.split("://", 1)[1].rpartition(":")
        if not host:
            raise ValueError(f"--url {url!r}: name the address, e.g. udpin://0.0.0.0:14540")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"--url {url!r}: port {port!r} is not a UDP/TCP port number")
    return url


@dataclass(frozen=True, slots=True)
class _Sample:
    """One telemetry value and when it arrived (``time.monotonic()``)."""

    value: Any
    t_mono: float


class MavsdkVehicle:
    name = "mavsdk"

    def __init__(
        self,
        cfg: FlowdroneConfig,
        clock: Clock,
        hover_point_enu_m: np.ndarray,
        url: str | None = None,
        autopilot_holds: bool = False,
    ) -> None:
        """``autopilot_holds``: never start offboard; at the hover point the mission starts with the
        autopilot's own position controller holding it (PX4's Hold: ``--controller px4-hold``)."""
        self.autopilot_holds = autopilot_holds
        self._holding = False
        self._offboard_confirmed = False
        self._mode_before_offboard = ""
        self._confirm_by_s = 0.0
        self.cfg = cfg
        self.link = cfg.link
        self.clock = clock
        self.url = check_url(url or cfg.link.url)
        self.hover_point_enu_m = np.asarray(hover_point_enu_m, dtype=float)
        self._thrust_norm_per_n = cfg.vehicle.thrust_n_to_norm(1.0)
        self._mavsdk: Any = None
        self._system: Any = None
        self._plugins: dict[str, Any] = {}
        self._subscriptions: list[tuple[Any, Callable[[Any], None], Any]] = []
        self._latest: dict[str, _Sample] = {}
        self._t0_s = 0.0
        self._offboard_active = False
        self._in_air = False
        self._handed_over: str | None = None  # the mode someone else put the vehicle in, mid-offboard
        self._stopped = threading.Event()  # emergency stop done: send nothing more
        self._stop_lock = threading.Lock()
        self.events: list[dict[str, Any]] = []
        # every setpoint handed to MAVSDK: (time.monotonic(), normalized thrust), for the latency bench
        self.sent: list[tuple[float, float]] = []
        self._last_mode: str | None = None
        # the mission frame's origin in the autopilot's local frame (ENU): set at arming
        self._anchor_enu_m = np.zeros(3)

    # --- connection -----------------------------------------------------------------------------
    async def __aenter__(self) -> Self:
        try:
            from mavsdk import ComponentType, Configuration, Mavsdk
        except ImportError as exc:  # pragma: no cover - mavsdk is a dependency
            raise VehicleError(f"the mavsdk package is not installed: {exc}") from exc
        _route_mavsdk_log()
        # MAVSDK's native API, not its asyncio wrappers: those offer no public way to the native System the
        # plugins below take, and their own plugins would send setpoints through the executor and stop the
        # vehicle only from the event loop (the watchdog's thread must do it while the loop is stuck)
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(config)
        try:
            # raises naming MAVSDK's result; the handle goes with the instance (_destroy)
            await self._blocking(self._mavsdk.add_any_connection_with_handle, self.url)
        except Exception as exc:
            self._destroy()
            raise VehicleError(f"cannot open {self.url}: {exc}") from exc
        system = await self._first_autopilot(self.link.connect_timeout_s)
        if system is None:
            self._destroy()
            raise VehicleError(
                f"no autopilot heard at {self.url} within {self.link.connect_timeout_s:.0f} s "
                "(is PX4 / flowdrone sim-vehicle running and sending to this port?)"
            )
        self._system = system
        self._event("connected", f"autopilot at {self.url}")
        self._start_plugins()
        return self

    async def _first_autopilot(self, timeout_s: float) -> Any:
        """The first autopilot heard within ``timeout_s`` (MAVSDK's System), else None; waited for on the
        event loop, so a Ctrl-C cancels it (and the wait in MAVSDK with it)."""
        loop = asyncio.get_running_loop()
        found: asyncio.Future[Any] = loop.create_future()

        def settle(system: Any) -> None:
            if not found.done():
                found.set_result(system)

        def on_result(system: Any) -> None:  # MAVSDK's thread, once
            loop.call_soon_threadsafe(settle, system)

        handle = self._mavsdk.first_autopilot_async(timeout_s, on_result)
        try:
            return await found
        finally:
            self._mavsdk.cancel_first_autopilot(handle)  # releases the handle; no callback after it

    def _start_plugins(self) -> None:
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry

        # one instance of each plugin (offboard's "setpoint set" is per instance); blocking calls go to
        # the executor through _blocking()
        telemetry = Telemetry(self._system)
        self._plugins = {
            "action": Action(self._system),
            "offboard": Offboard(self._system),
            "telemetry": telemetry,
        }
        for name in (
            "position_velocity_ned",
            "attitude_quaternion",
            "attitude_angular_velocity_body",
            "flight_mode",
            "armed",
            "landed_state",
            "health",
        ):
            self._subscribe(telemetry, name)

    async def _blocking(self, call: Callable[..., Any], *args: Any) -> Any:
        """A MAVSDK call that waits for the autopilot's answer, off the event loop."""
        return await asyncio.get_running_loop().run_in_executor(None, call, *args)

    def _subscribe(self, telemetry: Any, name: str) -> None:
        latest = self._latest

        def on_value(value: Any, _user_data: Any = None) -> None:  # MAVSDK's thread
            latest[name] = _Sample(value, time.monotonic())

        handle = getattr(telemetry, f"subscribe_{name}")(on_value)
        self._subscriptions.append((telemetry, getattr(telemetry, f"unsubscribe_{name}"), handle))

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            if exc is not None and self._handed_over is not None:
                self._event(*self._handover_note())
            elif exc is not None and (self._offboard_active or self._in_air):
                stopped = isinstance(exc, (KeyboardInterrupt, asyncio.CancelledError))
                what = "interrupted" if stopped else "failed"
                reason = f"flight {what}: {type(exc).__name__}: {exc}"
                await asyncio.get_running_loop().run_in_executor(None, self.emergency_stop, reason)
                await self._wait_landed(raise_on_timeout=False)
            elif exc is None and self._stopped.is_set() and self._handed_over is None and self._in_air:
                await self._wait_landed(raise_on_timeout=False)  # ended by the flight envelope: landing
        finally:
            for _plugin, unsubscribe, handle in self._subscriptions:
                try:
                    unsubscribe(handle)
                except Exception as err:  # shutting down: report, go on
                    log.warning("unsubscribing telemetry failed: %s", err)
            self._subscriptions.clear()
            self._destroy()

    def _destroy(self) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    # --- telemetry ------------------------------------------------------------------------------
    def _event(self, kind: str, text: str) -> None:
        t = self.clock.now() - self._t0_s
        self.events.append({"t_s": round(t, 3), "kind": kind, "text": text})
        log.info("%s: %s", kind, text)

    def note(self, kind: str, text: str) -> None:
        """An event for the flight log from whoever runs this vehicle (e.g. the PX4 SITL it flies)."""
        self._event(kind, text)

    def _value(self, name: str) -> Any:
        s = self._latest.get(name)
        return None if s is None else s.value

    def autopilot_time(self) -> tuple[float, float] | None:
        """The autopilot's newest time stamp (s since its boot, from the attitude telemetry) and when it
        arrived (``time.monotonic()``): what an :class:`~flowdrone_app.runtime.clock.AutopilotClock`
        follows when PX4 SITL runs faster than real time. None before the first."""
        sample = self._latest.get("attitude_quaternion")
        if sample is None or not sample.value.timestamp_us:
            return None
        return sample.value.timestamp_us * 1e-6, sample.t_mono

    def link_age_s(self) -> float:
        """Age of the state telemetry (s; inf before any): the state is as old as the oldest of its
        position, attitude and angular velocity."""
        ages = [time.monotonic() - s.t_mono for k, s in self._latest.items() if k in _STATE_STREAMS]
        return max(ages) if len(ages) == len(_STATE_STREAMS) else math.inf

    def flight_mode(self) -> str:
        mode = self._value("flight_mode")
        return "UNKNOWN" if mode is None else mode.name

    def _state_now(self) -> VehicleState:
        pv = self._value("position_velocity_ned")
        q = self._value("attitude_quaternion")
        w = self._value("attitude_angular_velocity_body")
        if pv is None or q is None or w is None:
            raise VehicleError("no state telemetry yet (position, attitude, angular velocity)")
        p, v = pv.position, pv.velocity
        quat = quat_ned_frd_to_enu_flu(np.array([q.w, q.x, q.y, q.z]))
        return VehicleState(
            t_s=self.clock.now() - self._t0_s,
            pos_enu_m=np.array([p.east_m, p.north_m, -p.down_m]) - self._anchor_enu_m,
            vel_enu_m_s=np.array([v.east_m_s, v.north_m_s, -v.down_m_s]),
            quat_enu_flu=quat,
            rate_flu_rad_s=np.array([w.roll_rad_s, -w.pitch_rad_s, -w.yaw_rad_s]),
        )

    async def read_state(self) -> VehicleState:
        age = self.link_age_s()
        if age > self.link.link_lost_s:
            self._event("link-lost", f"no telemetry for {age:.2f} s (limit {self.link.link_lost_s} s)")
            raise VehicleError(f"link lost: no telemetry from {self.url} for {age:.2f} s")
        mode = self.flight_mode()
        if mode != self._last_mode:
            self._event("mode", f"flight mode {mode}")
            self._last_mode = mode
        if self._holding and mode not in ("HOLD", "UNKNOWN"):
            self._holding = False
            self._handed_over = mode
            self._event("left-hold", f"the autopilot left Hold for {mode}")
            raise VehicleError(
                f"the autopilot left Hold (now {mode}): whoever switched the mode is in charge"
            )
        if self._offboard_active and not self._offboard_confirmed:
            if mode == "OFFBOARD":
                self._offboard_confirmed = True
            elif mode in (self._mode_before_offboard, "UNKNOWN") and self.clock.now() < self._confirm_by_s:
                return self._state_now()  # acknowledged, the telemetry not there yet
        if self._offboard_active and mode not in ("OFFBOARD", "UNKNOWN"):
            # not ours any more: whoever took over stays in charge (a pilot on the RC, a ground station,
            # or the autopilot's own failsafe: Hold, Return, Land as COM_OBL_RC_ACT says), and the
            # app sends no Hold or Land over it: landing where it is could undo a Return home
            self._offboard_active = False
            self._handed_over = mode
            self._event("left-offboard", f"the autopilot left offboard for {mode}")
            raise VehicleError(
                f"the autopilot left offboard (now {mode}): the app no longer commands it and sends no "
                "Hold or Land; whoever switched the mode (a pilot, a ground station, PX4's failsafe) "
                "is in charge"
            )
        return self._state_now()

    # --- the mission ----------------------------------------------------------------------------
    async def _until(
        self,
        what: str,
        ok: Callable[[], bool],
        timeout_s: float,
        why: Callable[[], str],
        progress_s: float | None = None,
    ) -> None:
        """Until ``ok()``; past ``timeout_s`` a :class:`VehicleError` says what was still missing
        (``why()``), and every ``progress_s`` a progress event says it on the way."""
        start = self.clock.now()
        deadline = start + timeout_s
        next_note = start + (progress_s if progress_s is not None else math.inf)
        while not ok():
            now = self.clock.now()
            if now > deadline:
                raise VehicleError(f"{what}: not reached within {timeout_s:.0f} s ({why()})")
            if now >= next_note:
                assert progress_s is not None
                next_note += progress_s
                self._event("waiting", f"{what}: {now - start:.0f} of {timeout_s:.0f} s ({why()})")
            await asyncio.sleep(0.02)

    async def _action(self, what: str, name: str, *args: Any) -> None:
        from mavsdk.plugins.action import ActionError

        try:
            await self._blocking(getattr(self._plugins["action"], name), *args)
        except ActionError as exc:
            raise VehicleError(f"{what} refused by the autopilot: {exc.result.name}") from exc
        self._event("action", what)

    def _health_problems(self) -> str:
        h = self._value("health")
        if h is None:
            return "no health telemetry"
        missing = [
            label
            for label, ok in (
                ("local position", h.is_local_position_ok),
                ("home position", h.is_home_position_ok),
                ("armable", h.is_armable),
            )
            if not ok
        ]
        return ", ".join(f"not {m}" for m in missing)

    async def start_mission(self) -> None:
        """Health, arm, take off to the hover point, initial setpoint, offboard (or, with
        ``autopilot_holds``, the autopilot's Hold)."""
        from mavsdk.plugins.telemetry import LandedState

        link = self.link
        healthy_since: list[float] = []

        def ready() -> bool:  # healthy, unbroken, for ready_hold_s
            if self._health_problems():
                healthy_since.clear()
                return False
            if not healthy_since:
                healthy_since.append(self.clock.now())
                if link.ready_hold_s > 0:
                    self._event(
                        "healthy", f"autopilot healthy: arming after {link.ready_hold_s:g} s more of it"
                    )
            return self.clock.now() - healthy_since[0] >= link.ready_hold_s

        def not_ready() -> str:
            problems = self._health_problems()
            if problems or not healthy_since:
                return problems or "no health telemetry"
            return f"healthy for {self.clock.now() - healthy_since[0]:.0f} of {link.ready_hold_s:g} s"

        await self._until(
            "autopilot ready",
            ready,
            link.ready_timeout_s,
            not_ready,
            progress_s=READY_PROGRESS_S,
        )
        for setter in ("set_rate_position_velocity_ned", "set_rate_attitude_quaternion"):
            try:  # a faster stream is asked for, not required: the default rate still flies
                await self._blocking(getattr(self._plugins["telemetry"], setter), link.telemetry_rate_hz)
            except Exception as exc:  # reported, not fatal
                self._event("warning", f"{setter}({link.telemetry_rate_hz:.0f} Hz) refused: {exc}")
        altitude_m = float(self.hover_point_enu_m[2])
        await self._action(f"set takeoff altitude {altitude_m:.2f} m", "set_takeoff_altitude", altitude_m)
        await self._action("arm", "arm")
        self._in_air = True  # from here on, leaving means landing
        self._anchor_at_arming()
        await self._action("takeoff", "takeoff")

        settle = SettleTest(
            link.hover_tolerance_m, link.settle_speed_m_s, link.settle_time_s, link.settle_filter_s
        )

        def at_hover() -> bool:  # near the hover point and still (low-passed), for settle_time_s
            st = self._state_now()
            in_air = self._value("landed_state") == LandedState.IN_AIR
            return settle.update(
                self.clock.now(), st.pos_enu_m - self.hover_point_enu_m, st.vel_enu_m_s, in_air
            )

        def where() -> str:
            st = self._state_now()
            return (
                f"at {np.round(st.pos_enu_m, 2).tolist()} m ENU from where it armed, {settle.describe()}, "
                f"{self.flight_mode()}"
            )

        await self._until("hover point", at_hover, link.takeoff_timeout_s, where, progress_s=READY_PROGRESS_S)
        if self.autopilot_holds:  # the reference: PX4's own position controller holds, no offboard
            self._last_mode = self.flight_mode()
            self._holding = True
            self._t0_s = self.clock.now()
            self._event(
                "hold", f"the autopilot's own position controller holds the hover point ({self._last_mode})"
            )
            return
        await self._start_offboard()

    async def _start_offboard(self) -> None:
        from mavsdk.plugins.offboard import AttitudeRate, OffboardError

        hover = AttitudeRate(0.0, 0.0, 0.0, self.cfg.vehicle.hover_thrust)
        try:
            # a setpoint first (else NO_SETPOINT_SET), and a stream of it (MAVSDK repeats it at 20 Hz)
            # before asking: PX4 accepts offboard only while setpoints arrive above 2 Hz
            self._plugins["offboard"].set_attitude_rate(hover)
            await asyncio.sleep(OFFBOARD_PRESTREAM_S)
            await self._blocking(self._plugins["offboard"].start)
        except OffboardError as exc:
            raise VehicleError(f"offboard start refused by the autopilot: {exc.result.name}") from exc
        # The autopilot switched when it acknowledged; its telemetry says so a heartbeat or so later
        # (~0.5 s of PX4 time). The controller takes over now: until then the autopilot would fly the
        # pre-streamed setpoint, whose nominal hover thrust lets a heavier vehicle fall (measured
        # through PX4 SITL at mass x1.2: 1.3-1.5 m/s down by the first tick). read_state tolerates the
        # old mode in telemetry for OFFBOARD_CONFIRM_S, then wants OFFBOARD.
        self._mode_before_offboard = self.flight_mode()
        self._offboard_confirmed = self._mode_before_offboard == "OFFBOARD"
        self._offboard_active = True
        self._t0_s = self.clock.now()
        self._confirm_by_s = self._t0_s + OFFBOARD_CONFIRM_S
        self._event("offboard", "offboard started: the controller under test is in charge")

    def _anchor_at_arming(self) -> None:
        """The mission frame from here on: its origin where the vehicle armed, shifted so that the
        vehicle stands directly below the mission's hover point (PX4 sets home at arming too)."""
        pv = self._value("position_velocity_ned")
        if pv is None:
            raise VehicleError("no position telemetry at arming: the mission cannot be anchored")
        p = pv.position
        here = np.array([p.east_m, p.north_m, -p.down_m])
        hover = self.hover_point_enu_m
        self._anchor_enu_m = here - np.array([hover[0], hover[1], 0.0])
        self._event(
            "anchor",
            f"mission frame anchored where the vehicle armed: local ENU {np.round(here, 2).tolist()} m "
            "(the estimator's origin is not used)",
        )

    async def send(self, command: RateThrustCommand) -> None:
        from mavsdk.plugins.offboard import AttitudeRate, OffboardError

        if self._stopped.is_set() or not self._offboard_active:
            return  # stopped for safety, or someone else is in charge: send nothing
        (r0, r1, r2), thrust = px4_rate_thrust(
            command.rate_flu_rad_s, command.thrust_n, self._thrust_norm_per_n
        )
        thrust = min(max(thrust, 0.0), 1.0)
        setpoint = AttitudeRate(math.degrees(r0), math.degrees(r1), math.degrees(r2), thrust)
        t_call = time.monotonic()
        try:
            self._plugins["offboard"].set_attitude_rate(setpoint)
        except OffboardError as exc:
            raise VehicleError(f"setpoint refused by MAVSDK: {exc.result.name}") from exc
        self.sent.append((t_call, thrust))

    async def finish_mission(self) -> None:
        """Stop offboard (Hold), land, wait for the ground and disarm."""
        from mavsdk.plugins.offboard import OffboardError

        if self._offboard_active:
            self._offboard_active = False
            try:
                await self._blocking(self._plugins["offboard"].stop)
            except OffboardError as exc:
                raise VehicleError(f"offboard stop (Hold) refused: {exc.result.name}") from exc
            self._event("offboard", "offboard stopped: Hold")
        self._holding = False
        await self._action("land", "land")
        await self._wait_landed(raise_on_timeout=True)

    async def _wait_landed(self, raise_on_timeout: bool) -> None:
        armed = lambda: self._value("armed")  # noqa: E731
        if not raise_on_timeout and self.link_age_s() > self.link.link_lost_s:
            self._event("warning", "landing not confirmed: the link is lost (PX4's failsafe is in charge)")
            return
        try:
            await self._until(
                "landed and disarmed",
                lambda: armed() is False,
                self.link.land_timeout_s,
                lambda: f"{self.flight_mode()}, armed {armed()}",
            )
        except VehicleError:
            if raise_on_timeout:
                raise
            self._event("warning", "not confirmed landed and disarmed before leaving")
            return
        self._in_air = False
        self._event("landed", "on the ground, disarmed")

    def _handover_note(self) -> tuple[str, str]:
        mode = self._handed_over
        if mode in PILOT_MODES:
            return "pilot", f"a pilot has the vehicle ({mode}, an RC mode): the app sends no Hold or Land"
        return (
            "handed-over",
            f"the autopilot flies {mode} (a ground station's command or its own failsafe): "
            "the app sends no Hold or Land",
        )

    def emergency_stop(self, reason: str) -> None:
        """Stop offboard (PX4 Hold) and land, now; synchronous and thread-safe (the watchdog's thread).
        Sends nothing more afterwards. Failures are logged with MAVSDK's result, not raised."""
        with self._stop_lock:
            if self._stopped.is_set():
                return
            self._stopped.set()
        self._event("emergency-stop", reason)
        offboard, action = self._plugins.get("offboard"), self._plugins.get("action")
        if offboard is None or action is None:
            return
        if self._handed_over is not None:
            self._event(*self._handover_note())
            return
        if self._offboard_active:
            self._offboard_active = False
            try:
                offboard.stop()
                self._event("offboard", "offboard stopped: Hold")
            except Exception as exc:  # the land below still matters
                self._event("error", f"offboard stop (Hold) failed: {exc}")
        try:
            action.land()
            self._event("action", "land")
        except Exception as exc:  # nothing else left to try from here
            self._event("error", f"land failed: {exc}; the autopilot's failsafe is in charge")

    def true_wind(self) -> WindEstimate | None:
        return None  # a real vehicle does not know the wind; the MAST does

    def hover_thrust_n(self) -> float:
        return self.cfg.vehicle.mass_kg * GRAVITY_M_S2


_mavsdk_log = logging.getLogger("flowdrone.mavsdk")
_log_routed = False


def _route_mavsdk_log() -> None:
    """MAVSDK's own log (it prints to stdout by default) into Python logging, once per process."""
    global _log_routed
    if _log_routed:
        return
    from mavsdk.logging import LogLevel, log_subscribe

    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO}

    def on_log(level: Any, message: str, file: str | None, line: int) -> bool:  # MAVSDK's threads
        _mavsdk_log.log(
            levels.get(level, logging.WARNING if level == LogLevel.WARN else logging.ERROR), message
        )
        return True  # handled: no default printing

    log_subscribe(on_log)
    _log_routed = True


_STATE_STREAMS = ("position_velocity_ned", "attitude_quaternion", "attitude_angular_velocity_body")
