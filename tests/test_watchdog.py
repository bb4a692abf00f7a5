"""The control loop's dead-man switch and the fault drill that proves it."""

import threading
import time

import pytest

from flowdrone_app.runtime.flight import LoopFault
from flowdrone_app.runtime.watchdog import LoopWatchdog


def test_a_loop_that_keeps_ticking_never_trips():
    trips = []
    wd = LoopWatchdog(0.025, 0.05, trips.append)
    wd.start()
    for _ in range(20):
        time.sleep(0.025)
        wd.kick()
    wd.stop()
    assert not trips and wd.tripped is None
    assert 0.02 < wd.worst_gap_s < 0.075


def test_a_stalled_loop_trips_once_from_the_watchdog_thread():
    calls: list[tuple[str, str]] = []
    tripped = threading.Event()

    def on_trip(reason):
        calls.append((reason, threading.current_thread().name))
        tripped.set()

    wd = LoopWatchdog(0.025, 0.05, on_trip)
    wd.start()
    wd.kick()
    t0 = time.monotonic()
    time.sleep(0.3)  # the loop's thread hangs; the watchdog does not
    assert tripped.wait(1.0)
    took = time.monotonic() - t0
    wd.stop()
    assert len(calls) == 1 and calls[0][1] == "flowdrone-loop-watchdog"
    assert "control loop stalled" in calls[0][0] and wd.tripped == calls[0][0]
    assert took < 0.5


def test_watchdog_rejects_nonsense():
    with pytest.raises(ValueError, match="period and margin"):
        LoopWatchdog(0.0, 0.1, print)


@pytest.mark.parametrize(
    ("text", "ok"),
    [
        ("stall@10:1.5", (10.0, 1.5)),
        ("stall@0:0.2", (0.0, 0.2)),
        ("hang@1:1", None),
        ("stall@x:1", None),
        ("stall@1:0", None),
        ("stall10", None),
    ],
)
def test_fault_spec(text, ok):
    if ok is None:
        with pytest.raises(ValueError, match="stall@T:S"):
            LoopFault.parse(text)
    else:
        f = LoopFault.parse(text)
        assert (f.at_s, f.for_s) == ok


def test_a_stalled_real_time_flight_is_stopped_and_reported(tmp_path, cfg):
    """The drill end to end on the real-time simulator: the watchdog stops the vehicle, the flight
    ends with the reason, and the log written so far is kept."""
    import json

    from flowdrone_app.app import FlightError, FlightRequest, fly_sync

    short = cfg.model_copy(
        update={"mission": cfg.mission.model_copy(update={"calm_time_s": 1.0, "gust_time_s": 0.0})}
    )
    req = FlightRequest(realtime=True, log_dir=tmp_path, daq="none", fault=LoopFault(0.4, 0.4))
    with pytest.raises(FlightError, match="control loop stalled") as err:
        fly_sync(req, short)
    side = json.loads(err.value.log_path.with_suffix(".json").read_text())
    assert side["result"]["aborted"] and "Hold" in side["result"]["error"]
    assert [e["kind"] for e in side["result"]["vehicle_events"]] == ["emergency-stop"]
    rows = err.value.log_path.read_text().splitlines()
    assert len(rows) > 10  # the ticks before the stall are kept
