"""``Px4SitlVehicle``: ``--backend px4-sitl``, a PX4 SITL started for the flight and flown through MAVSDK.

``async with`` starts the physics and PX4 (:class:`sim.px4_sitl.process.Px4Sitl`: the user's build, a
fresh working folder, headless): with ``physics="flowdrone"`` FlowDrone's own vehicle, drag, gust and
MAST as PX4's simulator (:class:`sim.px4_sitl.bridge_process.BridgeProcess`, lockstep over
``simulator_mavlink``; the wind keyed at the mission's start), with ``physics="sih"`` PX4's built-in SIH
quad-X (still air, no MAST). Then it connects :class:`flowdrone_app.backends.mavsdk_vehicle.MavsdkVehicle`
to its onboard link; leaving lands through MAVSDK as every MAVSDK flight does, then stops PX4 and keeps
its console log and ULog beside the flight log. Everything else is the MAVSDK vehicle's: the same
readiness, anchoring, settle test, offboard stream and failsafes as on a real vehicle.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable
from pathlib import Path
from types import TracebackType
from typing import Self, TypeVar

import numpy as np

from flowdrone_app.backends.mavsdk_vehicle import MavsdkVehicle
from flowdrone_app.backends.vehicle import VehicleError
from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.clock import Clock
from flowdrone_app.core.types import RateThrustCommand, VehicleState, WindEstimate
from sim.px4_sitl.bridge import BridgeOptions, px4_airframe_params
from sim.px4_sitl.bridge_process import BridgeProcess, BridgeProcessError
from sim.px4_sitl.locate import Px4BuildError, find_build
from sim.px4_sitl.process import Px4Sitl, Px4SitlError

log = logging.getLogger(__name__)

T = TypeVar("T")
PHYSICS = ("flowdrone", "sih")  # FlowDrone's vehicle through the bridge, or PX4's built-in SIH


class Px4SitlVehicle:
    """PX4 SITL for one flight; see the module."""

    name = "px4-sitl"

    def __init__(
        self,
        cfg: FlowdroneConfig,
        clock: Clock,
        hover_point_enu_m: np.ndarray,
        build_dir: Path | str | None = None,
        speed_factor: float = 1.0,
        instance: int | None = None,
        keep_dir: Path | None = None,
        physics: str = "flowdrone",
        seed: int = 0,
        sensor_noise: float = 1.0,
        gps_wander_m: float | None = None,
        autopilot_holds: bool = False,
    ) -> None:
        if physics not in PHYSICS:
            raise VehicleError(f"--px4-physics {physics!r}: expected one of {', '.join(PHYSICS)}")
        try:
            self.build = find_build(build_dir)
        except Px4BuildError as exc:
            raise VehicleError(str(exc)) from None
        self.physics = physics
        self.px4 = Px4Sitl(
            self.build,
            speed_factor=speed_factor,
            instance=instance,
            keep_dir=keep_dir,
            simulator="sih" if physics == "sih" else "bridge",
            params=px4_airframe_params(cfg) if physics == "flowdrone" else None,
            before_start=self._start_bridge if physics == "flowdrone" else None,
        )
        self.bridge_options = BridgeOptions(
            seed=seed,
            speed_factor=speed_factor,
            sensor_noise=sensor_noise,
            gps_wander_m=gps_wander_m,
            mast_url=cfg.link.mast_url,
        ).validated()
        self.keep_dir = keep_dir
        self.bridge: BridgeProcess | None = None
        self.cfg, self.clock, self.hover_point_enu_m = cfg, clock, hover_point_enu_m
        self.autopilot_holds = autopilot_holds
        self.mavsdk: MavsdkVehicle | None = None

    @property
    def events(self) -> list[dict[str, object]]:
        return self.mavsdk.events if self.mavsdk is not None else []

    def _vehicle(self) -> MavsdkVehicle:
        if self.mavsdk is None:
            raise RuntimeError("Px4SitlVehicle used outside 'async with'")
        return self.mavsdk

    async def __aenter__(self) -> Self:
        try:
            await self.px4.__aenter__()
        except (Px4SitlError, BridgeProcessError) as exc:
            await self._stop_bridge()
            raise VehicleError(str(exc)) from None
        except BaseException:
            await self._stop_bridge()
            raise
        try:
            if self.bridge is not None and self.px4.pid is not None:
                await self.bridge.tell_px4(self.px4.pid)
            self.mavsdk = MavsdkVehicle(
                self.cfg,
                self.clock,
                self.hover_point_enu_m,
                url=self.px4.mavsdk_url,
                autopilot_holds=self.autopilot_holds,
            )
            await self.mavsdk.__aenter__()
        except BaseException:
            self.mavsdk = None
            await self.px4.__aexit__(None, None, None)
            await self._stop_bridge()
            raise
        physics = (
            "FlowDrone's vehicle through the simulator bridge (lockstep)"
            if self.physics == "flowdrone"
            else "SIH"
        )
        self.mavsdk.note(
            "px4-sitl",
            f"PX4 SITL {self.build.version} from {self.build.root}, instance {self.px4.instance}, "
            f"x{self.px4.speed_factor:g} speed, physics: {physics}",
        )
        return self

    @property
    def mast_url(self) -> str | None:
        """Where the bridge sends the MAST's voltages: ``link.mast_url``'s port + 10 x the instance, so
        that flights side by side (each its own PX4 instance) do not cross."""
        return None if self.bridge is None else self.bridge.options.mast_url

    async def _start_bridge(self, instance: int) -> None:
        """Before PX4 starts (PX4 connects to it): the bridge on this instance's simulator port."""
        import dataclasses

        from flowdrone_app.backends.mast_link import parse_mast_url

        host, port = parse_mast_url(self.cfg.link.mast_url)
        options = dataclasses.replace(
            self.bridge_options, instance=instance, mast_url=f"udp://{host}:{port + 10 * instance}"
        )
        self.bridge = BridgeProcess(self.cfg, options, keep_dir=self.keep_dir, say=self._bridge_line)
        await self.bridge.__aenter__()

    def _bridge_line(self, line: str) -> None:
        if self.mavsdk is not None and ("error" in line or "keyed" in line or "lockstep" in line):
            self.mavsdk.note("px4-bridge", line.removeprefix("px4-bridge: "))  # logged and shown
        else:
            log.info("%s", line)

    async def _stop_bridge(self) -> None:
        if self.bridge is not None:
            await self.bridge.__aexit__(None, None, None)

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            if self.mavsdk is not None:
                await self.mavsdk.__aexit__(exc_type, exc, tb)
        finally:
            await self.px4.__aexit__(exc_type, exc, tb)
            await self._stop_bridge()
            if self.mavsdk is not None and self.bridge is not None and self.bridge.kept:
                self.mavsdk.note("px4-bridge-logs", f"kept: {', '.join(str(p) for p in self.bridge.kept)}")
            if self.mavsdk is not None and self.px4.kept:
                self.mavsdk.note("px4-logs", f"PX4's logs kept: {', '.join(str(p) for p in self.px4.kept)}")

    # --- the vehicle backend, as the MAVSDK vehicle flies it ---------------------------------------
    async def start_mission(self) -> None:
        await self._guarded(self._vehicle().start_mission())
        if self.bridge is not None:  # the controller has taken over: the wind starts (mission time 0)
            await self.bridge.key_wind()

    def _check_bridge(self) -> None:
        """PX4's clock stops with its simulator: a bridge that ended is the flight's end, said at once."""
        if self.bridge is not None and not self.bridge.running:
            raise VehicleError(
                f"the PX4 simulator bridge stopped (status {self.bridge.returncode_now()}): PX4 has no "
                f"sensors and no physics{self.bridge.tail()}"
            )

    async def _guarded(self, work: Awaitable[T]) -> T:
        """``work``, unless the bridge ends first (then VehicleError; PX4 cannot fly without it)."""
        if self.bridge is None:
            return await work
        task = asyncio.ensure_future(work)
        ended = asyncio.ensure_future(self.bridge.wait_ended())
        try:
            await asyncio.wait([task, ended], return_when=asyncio.FIRST_COMPLETED)
        finally:
            ended.cancel()
        if not task.done():
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
            self._check_bridge()
        return task.result()

    async def read_state(self) -> VehicleState:
        self._check_bridge()
        return await self._vehicle().read_state()

    async def send(self, command: RateThrustCommand) -> None:
        await self._vehicle().send(command)

    async def finish_mission(self) -> None:
        await self._guarded(self._vehicle().finish_mission())

    truth_source = "PX4 SITL simulator bridge (the simulated vehicle's true state)"

    def truth_record(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """After the flight, FlowDrone's physics under PX4: (time s on PX4's clock, true position ENU m in
        the mission's frame, the mission's time 0 on that clock), or None (SIH, or never keyed)."""
        if self.bridge is None or self.bridge.truth is None:
            return None
        rows, columns, key_s = self.bridge.truth
        if not np.isfinite(key_s):
            return None
        col = {name: i for i, name in enumerate(columns)}
        pos = rows[:, [col["x_enu_m"], col["y_enu_m"], col["z_enu_m"]]]
        return rows[:, col["t_s"]], pos, float(key_s)

    def true_wind(self) -> WindEstimate | None:
        return None  # the bridge's wind is in its process; the MAST link carries it (--wind-source truth)

    def autopilot_time(self) -> tuple[float, float] | None:
        return self.mavsdk.autopilot_time() if self.mavsdk is not None else None

    def link_age_s(self) -> float:
        return self._vehicle().link_age_s() if self.mavsdk is not None else float("inf")

    def hover_thrust_n(self) -> float:
        return self._vehicle().hover_thrust_n()

    def emergency_stop(self, reason: str) -> None:
        self._vehicle().emergency_stop(reason)
