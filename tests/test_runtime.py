"""The asyncio runtime: lockstep virtual time, wall-clock time, and failure handling."""

import asyncio
import numpy as np
import pytest

from flowdrone_app.app import FlightError, FlightRequest, fly
from flowdrone_app.config import load_config
from flowdrone_app.core.controllers import BaselineController
from flowdrone_app.runtime.clock import VirtualClock, WallClock
from flowdrone_app.runtime.flight_log import read_log


def test_virtual_clock_jumps_and_never_goes_back():
    async def go():
        c = VirtualClock()
        await c.sleep_until(5.0)
        assert c.now() == 5.0
        await c.sleep_until(1.0)
        assert c.now() == 5.0

    asyncio.run(go())


def test_realtime_flight_runs_in_wall_clock_at_40hz(tmp_path):
    cfg = load_config(overrides=["mission.calm_time_s=0.5", "mission.gust_time_s=0.5"])
    res = asyncio.run(fly(FlightRequest(log_dir=tmp_path, realtime=True), cfg))
    assert 1.0 <= res.wall_time_s < 2.0  # 1 s of mission in about 1 s of wall time
    # a tick more than 5 ms late counts as an overrun; a loaded 2-core CI machine may see one or two
    assert res.loop["ticks"] == 40 and res.loop["overruns"] <= 2
    t = np.array(read_log(res.log_path)["t_s"])
    assert np.allclose(np.diff(t), 0.025)


def test_wall_clock():
    async def go():
        c = WallClock()
        await c.sleep_until(0.05)
        return c.now()

    assert asyncio.run(go()) >= 0.05


def test_failing_controller_stops_the_flight_and_keeps_the_log(tmp_path, monkeypatch):
    calls = {"n": 0}
    original = BaselineController.step

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 100:
            raise RuntimeError("controller blew up")
        return original(self, *a, **k)

    monkeypatch.setattr(BaselineController, "step", flaky)
    with pytest.raises(FlightError, match="controller blew up") as info:
        asyncio.run(fly(FlightRequest(log_dir=tmp_path), load_config()))
    csv = info.value.log_path
    assert len(read_log(csv)["t_s"]) == 100  # every tick before the failure is on disk
    assert '"aborted": true' in csv.with_suffix(".json").read_text()
