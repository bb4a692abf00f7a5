"""Contract tests that every vehicle backend must pass, in lockstep (the MAVSDK backend passes the same
checks in real time against the MAVLink vehicle: tests/test_mavsdk_vehicle.py)."""

import asyncio

import numpy as np
import pytest

from flowdrone_app.flight_setup import build_mission
from flowdrone_app.backends.factory import BACKENDS, make_vehicle
from flowdrone_app.core.types import RateThrustCommand
from flowdrone_app.runtime.clock import VirtualClock


# mavsdk: test_mavsdk_vehicle.py (the sim vehicle) and test_px4_sitl.py; px4-sitl: test_px4_sitl.py
@pytest.mark.parametrize("backend", [b for b in BACKENDS if b not in ("mavsdk", "px4-sitl")])
def test_backend_contract(cfg, backend):
    async def scenario():
        clock = VirtualClock()
        mission = build_mission("hover-gust", cfg)
        async with make_vehicle(backend, cfg, mission, clock, np.random.default_rng(0)) as vehicle:
            await vehicle.start_mission()
            s0 = await vehicle.read_state()
            assert s0.is_finite() and np.linalg.norm(s0.pos_enu_m - mission.setpoint_enu_m) < 0.1
            hover = vehicle.hover_thrust_n()
            assert hover == pytest.approx(cfg.vehicle.mass_kg * 9.80665)
            await vehicle.send(RateThrustCommand(np.zeros(3), hover * 1.2))  # climb
            await clock.sleep_until(clock.now() + 0.5)
            s1 = await vehicle.read_state()
            assert s1.t_s == pytest.approx(s0.t_s + 0.5, abs=1e-6)
            assert s1.vel_enu_m_s[2] > 0.3
            wind = vehicle.true_wind()
            assert wind is None or wind.valid
            await vehicle.finish_mission()
        return True

    assert asyncio.run(scenario())
