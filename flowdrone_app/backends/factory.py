"""Choose the vehicle backend from the command line. ``sim`` is imported lazily: the flight
computer needs no pybullet."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from flowdrone_app.config.models import FlowdroneConfig
from flowdrone_app.core.clock import Clock

if TYPE_CHECKING:
    from flowdrone_app.backends.daq import DaqSource
    from flowdrone_app.core.faults import Fault
    from flowdrone_app.backends.vehicle import VehicleBackend
    from missions.hover_gust import HoverGustMission


@dataclass(frozen=True)
class Px4SitlChoice:
    """``--backend px4-sitl``: the build (None: ``FLOWDRONE_PX4_BUILD`` or PX4's default folder), its speed
    factor (``PX4_SIM_SPEED_FACTOR``), the instance (None: a free one) and where PX4's logs are kept."""

    build_dir: Path | None = None
    speed_factor: float = 1.0
    instance: int | None = None
    keep_dir: Path | None = None
    physics: str = "flowdrone"  # "flowdrone": FlowDrone's vehicle as PX4's simulator; "sih": PX4's own
    seed: int = 0  # the flight's seed (the bridge's gust, MAST and sensors)
    sensor_noise: float = 1.0  # the bridge's sensor errors times this
    gps_wander_m: float | None = None  # the bridge's GPS wander (None: Gazebo Classic's millimetres)


BACKENDS = ("sim", "mavsdk", "px4-sitl")
DAQS = ("sim", "udp[:HOST:PORT]", "mcc118[:ADDRESS]", "replay:FILE", "none")


def make_vehicle(
    backend: str,
    cfg: FlowdroneConfig,
    mission: HoverGustMission,
    clock: Clock,
    rng: np.random.Generator,
    url: str | None = None,
    faults: tuple[Fault, ...] = (),
    px4: Px4SitlChoice | None = None,
    autopilot_holds: bool = False,
) -> VehicleBackend:
    """``sim``: the pybullet quadrotor in lockstep with ``clock``; ``mavsdk``: a PX4 autopilot at ``url``
    (default ``link.url``), real, SITL or ``flowdrone sim-vehicle``; ``px4-sitl``: a PX4 SITL build
    started for this flight (``px4``: which build, how fast, where its logs go) and flown through MAVSDK.
    ``faults``: ``link:*`` faults the simulated vehicle injects on the setpoints it receives (``sim``
    only). ``autopilot_holds``: the autopilot's own position controller holds the hover point, no
    offboard (``--controller px4-hold``; MAVLink backends only)."""
    if autopilot_holds and backend == "sim":
        raise ValueError("the autopilot's own Hold flies only over MAVLink (px4-sitl, mavsdk)")
    if backend == "px4-sitl":
        from sim.px4_sitl.vehicle import Px4SitlVehicle

        choice = px4 or Px4SitlChoice()
        return Px4SitlVehicle(
            cfg,
            clock,
            mission.setpoint_enu_m,
            autopilot_holds=autopilot_holds,
            build_dir=choice.build_dir,
            speed_factor=choice.speed_factor,
            instance=choice.instance,
            keep_dir=choice.keep_dir,
            physics=choice.physics,
            seed=choice.seed,
            sensor_noise=choice.sensor_noise,
            gps_wander_m=choice.gps_wander_m,
        )
    if backend == "mavsdk":
        from flowdrone_app.backends.mavsdk_vehicle import MavsdkVehicle

        return MavsdkVehicle(cfg, clock, mission.setpoint_enu_m, url=url, autopilot_holds=autopilot_holds)
    if backend == "sim":
        from sim.backend import SimVehicle
        from sim.build import mission_gust

        from flowdrone_app.core.estimate_errors import estimate_model

        # a third child for the estimate: the first two are what they were before it
        gust_rng, start_rng, estimate_rng = rng.spawn(3)
        return SimVehicle(
            cfg,
            clock,
            wind=mission_gust(cfg.mission, gust_rng),
            start_pos_enu_m=mission.initial_position(start_rng),
            faults=faults,
            estimate=estimate_model(cfg.sim.estimate_errors, cfg.sim.estimate_errors_scale),
            estimate_rng=estimate_rng,
        )
    raise ValueError(f"unknown backend {backend!r}; known: {', '.join(BACKENDS)}")


def check_daq_spec(spec: str, backend: str, mast_url: str = "udp://127.0.0.1:14600") -> tuple[str, str]:
    """(kind, argument) of a ``--daq`` spec, or ValueError saying what is wrong with it: what
    :func:`make_daq` builds from, checked before anything is flown or written (a replay file is read and
    checked by ``backends.daq.load_recording`` then)."""
    kind, _, arg = spec.partition(":")
    if kind == "sim":
        if backend != "sim":
            raise ValueError("--daq sim needs --backend sim (the synthetic MAST reads the simulator)")
    elif kind == "udp":
        from flowdrone_app.backends.mast_link import parse_mast_url

        parse_mast_url(f"udp://{arg}" if arg else mast_url)
    elif kind == "mcc118":
        try:
            int(arg) if arg else 0
        except ValueError:
            raise ValueError(f"--daq {spec!r}: the MCC118 address must be an integer") from None
    elif kind == "replay":
        if not arg:
            raise ValueError("--daq replay needs a file: --daq replay:FLIGHT.daq.npy")
    elif kind != "none" or arg:
        raise ValueError(f"unknown DAQ {spec!r}; known: {', '.join(DAQS)}")
    return kind, arg


def make_daq(
    spec: str,
    vehicle: VehicleBackend,
    clock: Clock,
    rng: np.random.Generator,
    mast_url: str = "udp://127.0.0.1:14600",
) -> DaqSource:
    """``sim`` (the simulator's synthetic MAST), ``udp[:HOST:PORT]`` (the MAST side channel of
    ``flowdrone sim-vehicle``, default ``mast_url``), ``mcc118[:ADDRESS]`` (the HAT), ``replay:FILE``."""
    from pathlib import Path

    from flowdrone_app.backends.daq import ReplayDaq

    kind, arg = check_daq_spec(spec, vehicle.name, mast_url)
    if kind == "sim":
        from sim.daq import SimDaq

        return SimDaq(vehicle, rng)  # type: ignore[arg-type]
    if kind == "udp":
        from flowdrone_app.backends.mast_link import UdpMastDaq

        return UdpMastDaq.from_url(f"udp://{arg}" if arg else mast_url, clock)
    if kind == "mcc118":
        from flowdrone_app.backends.daq_mcc118 import Mcc118Daq

        return Mcc118Daq(clock, address=int(arg) if arg else 0)
    if kind == "replay":
        return ReplayDaq(Path(arg), clock)
    raise ValueError(f"unknown DAQ {spec!r}; known: {', '.join(DAQS)}")
