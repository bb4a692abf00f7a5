"""The asyncio runtime: lockstep virtual time, wall-clock time, and failure handling."""

import asyncio
import math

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


def test_virtual_clock_lets_other_tasks_run_every_yield_period():
    """Between its yields the clock returns at once; another task still runs at least every
    ``yield_period_s`` of wall time (and at every call with a period of 0)."""
    import time

    async def go(period_s: float, calls: int) -> int:
        c = VirtualClock(yield_period_s=period_s)
        runs = 0

        async def other() -> None:
            nonlocal runs
            while True:
                runs += 1
                await asyncio.sleep(0)

        task = asyncio.create_task(other())
        for k in range(calls):
            await c.sleep_until(k * 0.025)
            t = time.perf_counter()
            while time.perf_counter() - t < 20e-6:  # a tick's work
                pass
        task.cancel()
        return runs

    assert asyncio.run(go(0.0, 200)) >= 199  # every call
    # 5000 ticks of 20 us (0.1 s) with a 2 ms period: ~50 turns, far fewer than one a tick, but not starved
    assert 10 <= asyncio.run(go(0.002, 5000)) < 2500
    assert VirtualClock().yield_period_s == 0.001
    for bad in (-0.1, math.nan, math.inf, 5.0):
        with pytest.raises(ValueError, match="yield_period_s"):
            VirtualClock(yield_period_s=bad)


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
