"""``Px4SitlVehicle``: ``--backend px4-sitl``, a PX4 SITL started for the flight and flown through MAVSDK.

``async with`` starts PX4 (:class:`sim.px4_sitl.process.Px4Sitl`: the user's build, a fresh working
folder, SIH quad-X, headless), then connects :class:`flowdrone_app.backends.mavsdk_vehicle.MavsdkVehicle`
to its onboard link; leaving lands through MAVSDK as every MAVSDK flight does, then stops PX4 and keeps
its console log and ULog beside the flight log. Everything else is the MAVSDK vehicle's: the same
readiness, anchoring, settle test, offboard stream and failsafes as on a real vehicle.
"""

from __future__ import annotations

import logging
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np

from flowdrone_app.backends.mavsdk_vehicle import MavsdkVehicle
from flowdrone_app.backends.vehicle import VehicleError
from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.clock import Clock
from flowdrone_app.core.types import RateThrustCommand, VehicleState, WindEstimate
from sim.px4_sitl.build import Px4BuildError, find_build
from sim.px4_sitl.process import Px4Sitl, Px4SitlError

log = logging.getLogger(__name__)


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
    ) -> None:
        try:
            self.build = find_build(build_dir)
        except Px4BuildError as exc:
            raise VehicleError(str(exc)) from None
        self.px4 = Px4Sitl(self.build, speed_factor=speed_factor, instance=instance, keep_dir=keep_dir)
        self.cfg, self.clock, self.hover_point_enu_m = cfg, clock, hover_point_enu_m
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
        except Px4SitlError as exc:
            raise VehicleError(str(exc)) from None
        try:
            self.mavsdk = MavsdkVehicle(self.cfg, self.clock, self.hover_point_enu_m, url=self.px4.mavsdk_url)
            await self.mavsdk.__aenter__()
        except BaseException:
            self.mavsdk = None
            await self.px4.__aexit__(None, None, None)
            raise
        self.mavsdk.note(
            "px4-sitl",
            f"PX4 SITL {self.build.version} from {self.build.root}, instance {self.px4.instance}, "
            f"x{self.px4.speed_factor:g} speed",
        )
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            if self.mavsdk is not None:
                await self.mavsdk.__aexit__(exc_type, exc, tb)
        finally:
            await self.px4.__aexit__(exc_type, exc, tb)
            if self.mavsdk is not None and self.px4.kept:
                self.mavsdk.note("px4-logs", f"PX4's logs kept: {', '.join(str(p) for p in self.px4.kept)}")

    # --- the vehicle backend, as the MAVSDK vehicle flies it ---------------------------------------
    async def start_mission(self) -> None:
        await self._vehicle().start_mission()

    async def read_state(self) -> VehicleState:
        return await self._vehicle().read_state()

    async def send(self, command: RateThrustCommand) -> None:
        await self._vehicle().send(command)

    async def finish_mission(self) -> None:
        await self._vehicle().finish_mission()

    def true_wind(self) -> WindEstimate | None:
        return None  # SIH has no wind

    def autopilot_time(self) -> tuple[float, float] | None:
        return self.mavsdk.autopilot_time() if self.mavsdk is not None else None

    def link_age_s(self) -> float:
        return self._vehicle().link_age_s() if self.mavsdk is not None else float("inf")

    def hover_thrust_n(self) -> float:
        return self._vehicle().hover_thrust_n()

    def emergency_stop(self, reason: str) -> None:
        self._vehicle().emergency_stop(reason)
