"""The flight envelope: nothing a controller does flies the vehicle away.

Pure checks of ``core.envelope`` on hand-made states, then closed loops in the simulator: a hostile
policy (finite weights, its roll residual held at 0.8 of its limit, under the policy monitor) is handed
back to the baseline on the tick it leaves the envelope and never reaches the geofence; a mis-set
baseline that cannot recover ends the flight; a flight that left the envelope exits 1 and says why in
its JSON.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import write_hostile_policy

from flowdrone_app.config.builders import build_envelope
from flowdrone_app.cli import main
from flowdrone_app.config import load_config
from flowdrone_app.core.envelope import EnvelopeLimits, FlightEnvelope
from flowdrone_app.core.frames import quat_from_euler
from flowdrone_app.core.types import PositionSetpoint, VehicleState
from flowdrone_app.runtime.flight_log import read_log

SP = PositionSetpoint(np.array([0.0, 0.0, 1.0]))
LEVEL = np.array([1.0, 0.0, 0.0, 0.0])


def state(pos=(0.0, 0.0, 1.0), vel=(0.0, 0.0, 0.0), quat=LEVEL, rate=(0.0, 0.0, 0.0), t=0.0) -> VehicleState:
    return VehicleState(
        t, np.array(pos, float), np.array(vel, float), np.array(quat, float), np.array(rate, float)
    )


@pytest.fixture
def env() -> FlightEnvelope:
    return build_envelope(load_config())


def test_defaults_are_px4_names_and_values():
    lim = EnvelopeLimits.from_params(load_config().envelope.model_dump())
    assert lim.max_hor_dist_m == 5.0 and lim.max_ver_dist_m == 5.0
    assert math.degrees(lim.fail_roll_rad) == pytest.approx(60.0)  # PX4's FD_FAIL_R default
    assert lim.fail_roll_ttri_s == 0.3  # PX4's FD_FAIL_R_TTRI default


def test_hover_is_inside(env):
    assert env.check(0.0, state(), SP).outside == "" and not env.left


def test_position_error_and_its_growth(env):
    # 2.6 m off: outside
    v = env.check(0.0, state(pos=(2.6, 0.0, 1.0)), SP)
    assert v.outside.startswith("FDE_POS_ERR") and not v.terminate
    env.reset()
    # 1.5 m off, flying away at 3 m/s: 1.5 + 3 * 0.5 = 3.0 m predicted: outside before it gets there
    assert env.check(0.0, state(pos=(1.5, 0.0, 1.0), vel=(3.0, 0.0, 0.0)), SP).outside.startswith(
        "FDE_POS_ERR"
    )
    env.reset()
    # the same error coming back: inside
    assert env.check(0.0, state(pos=(1.5, 0.0, 1.0), vel=(-3.0, 0.0, 0.0)), SP).outside == ""


def test_tilt_rate_and_floor(env):
    tilted = quat_from_euler(math.radians(55.0), 0.0, 0.3)
    assert env.check(0.0, state(quat=tilted), SP).outside.startswith("FDE_TILT")
    env.reset()
    assert env.check(0.0, state(rate=(0.0, 0.0, math.radians(200))), SP).outside.startswith("FDE_RATE")
    env.reset()
    assert env.check(0.0, state(pos=(0.0, 0.0, 0.2)), SP).outside.startswith("FDE_MIN_ALT")


@pytest.mark.parametrize(
    ("st", "expect"),
    [
        (state(pos=(5.5, 0.0, 1.0)), "GF_MAX_HOR_DIST"),
        (state(pos=(0.0, 0.0, 5.5)), "GF_MAX_VER_DIST"),
        (state(pos=(np.nan, 0.0, 1.0)), "not finite"),
        (state(vel=(0.0, np.inf, 0.0)), "not finite"),
        (state(quat=(0.0, 0.0, 0.0, 0.0)), "not a unit quaternion"),
    ],
)
def test_hard_limits_end_the_flight(env, st, expect):
    v = env.check(0.0, st, SP)
    assert expect in v.terminate and env.summary()["terminated"] == v.terminate


def test_failure_detector_waits_for_its_trigger_time(env):
    rolled = quat_from_euler(math.radians(65.0), 0.0, 0.0)
    assert not env.check(0.0, state(quat=rolled), SP).terminate
    assert not env.check(0.25, state(quat=rolled), SP).terminate  # 0.25 s < FD_FAIL_R_TTRI 0.3 s
    assert not env.check(0.275, state(), SP).terminate  # back level: the timer restarts
    assert not env.check(0.3, state(quat=rolled), SP).terminate
    assert env.check(0.6, state(quat=rolled), SP).terminate.startswith("FD_FAIL_R")


def test_whoever_is_in_charge_must_recover_in_time(env):
    out = state(pos=(3.0, 0.0, 1.0))
    assert env.check(0.0, out, SP).outside and not env.check(4.9, out, SP).terminate
    assert env.check(5.0, out, SP).terminate.startswith("FDE_RECOVER_T")
    env.reset()
    env.check(0.0, out, SP)
    assert env.check(1.0, state(), SP).outside == ""  # back inside: the timer is cleared
    assert not env.check(5.5, out, SP).terminate
    s = env.summary()
    assert s["left"] and s["first_left_at_s"] == 0.0 and s["first_reason"].startswith("FDE_POS_ERR")
    assert [e["kind"] for e in s["events"]] == ["envelope-left", "envelope-inside", "envelope-left"]


# --- closed loop ---------------------------------------------------------------------------------------

SHORT = ["--set", "mission.calm_time_s=10", "--set", "mission.gust_time_s=1"]


def _fly(tmp_path: Path, capsys, *args: str) -> tuple[int, dict]:
    rc = main(["fly", "--no-dashboard", "--json", "--log-dir", str(tmp_path / "logs"), *SHORT, *args])
    return rc, json.loads(capsys.readouterr().out)


@pytest.fixture
def hostile_policy(tmp_path) -> Path:
    """The wind-unaware policy driven to a saturated roll: PX4 under its 0.1 rad/s clip cannot counter it."""
    return write_hostile_policy(tmp_path / "hostile", "wind-unaware")


def test_a_hostile_policy_is_handed_back_on_the_tick_it_leaves(tmp_path, capsys, hostile_policy):
    rc, res = _fly(tmp_path, capsys, "--controller", "wind-unaware", "--policy", str(hostile_policy))
    assert rc == 1 and res["success"] is False and "left the flight envelope" in res["outcome"]
    env = res["envelope"]
    assert env["left"] and not env["terminated"] and env["first_reason"].startswith("FDE_POS_ERR")
    log = read_log(Path(res["log_path"]))
    t, in_charge = np.array(log["t_s"]), np.array(log["in_charge"])
    pos = np.stack([log["pos_enu_x_m"], log["pos_enu_y_m"]], axis=1)
    k = int(np.searchsorted(t, env["first_left_at_s"] - 1e-6))  # the log's times have 7 digits
    assert np.all(in_charge[:k] == 1) and np.all(in_charge[k:] == 0)  # the policy, then baseline: same tick
    assert np.all(np.array(log["fallback"])[k:] == 1)
    assert np.hypot(pos[:, 0], pos[:, 1]).max() < 3.5  # the baseline won: far inside GF_MAX_HOR_DIST 5 m
    before_gust = int(np.searchsorted(t, 9.9))
    assert np.hypot(*pos[before_gust]) < 0.2  # and brought it back before the gust
    assert t[-1] == pytest.approx(11.0 - 1 / 40)  # the mission went on to its end under the baseline


def test_a_mis_set_baseline_that_cannot_recover_ends_the_flight(tmp_path, capsys):
    # PX4's own range allows MPC_XY_VEL_I_ACC up to 60: here it makes the loop oscillate (321 deg/s)
    rc, res = _fly(
        tmp_path, capsys, "--set", "controller.MPC_XY_VEL_I_ACC=60", "--set", "mission.calm_time_s=12"
    )
    assert rc == 1 and res["success"] is False and res["outcome"].startswith("ended by the flight envelope")
    assert res["envelope"]["terminated"].startswith("FDE_RECOVER_T")
    stops = [e for e in res["vehicle_events"] if e["kind"] == "emergency-stop"]
    assert len(stops) == 1 and "flight envelope" in stops[0]["text"]
    assert res["sim_time_s"] < 12.0  # ended, not flown to the end
    sidecar = json.loads(Path(res["log_path"]).with_suffix(".json").read_text())
    assert sidecar["result"]["success"] is False and sidecar["result"]["envelope"]["terminated"]


@pytest.mark.parametrize("controller", ["baseline", "wind-unaware", "wind-aware", "wind-feedforward"])
def test_normal_flights_stay_inside_and_succeed(tmp_path, capsys, controller):
    rc = main(["fly", "--no-dashboard", "--json", "--log-dir", str(tmp_path), "--controller", controller])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["success"] and res["outcome"] == "ok" and not res["envelope"]["left"]


def test_the_table_says_when_a_flight_is_not_a_success(tmp_path, capsys, hostile_policy):
    rc = main(
        [
            "fly",
            "--no-dashboard",
            "--log-dir",
            str(tmp_path),
            *SHORT,
            "--controller",
            "wind-unaware",
            "--policy",
            str(hostile_policy),
        ]
    )
    assert rc == 1 and "FLIGHT NOT A SUCCESS: left the flight envelope" in capsys.readouterr().out


def test_over_its_prior_a_saturated_residual_cannot_fly_the_vehicle_away(tmp_path, capsys):
    """The same saturated roll (0.3 rad/s) on the wind-aware policy: PX4's rates, clipped at 0.5 rad/s
    under it, and the observer, which reads the push as a disturbance, outfly it: the flight stays inside
    the envelope, a few centimetres off."""
    hostile = write_hostile_policy(tmp_path / "hostile", "wind-aware")
    rc, res = _fly(tmp_path, capsys, "--controller", "wind-aware", "--policy", str(hostile))
    assert rc == 0 and res["success"] and not res["envelope"]["left"]
    assert res["metrics"]["max_error_m"] < 0.5


def test_a_flight_in_and_out_many_times_still_says_when_it_ended(env):
    out = state(pos=(3.0, 0.0, 1.0))
    t = 0.0
    for _ in range(40):  # 80 events: more than the sidecar keeps
        env.check(t, out, SP)
        env.check(t + 0.025, state(), SP)
        t += 0.05
    env.check(t, out, SP)
    assert env.check(t + 5.0, out, SP).terminate
    s = env.summary()
    assert len(s["events"]) == FlightEnvelope.MAX_EVENTS
    assert s["terminated_at_s"] == pytest.approx(t + 5.0) and s["terminated"].startswith("FDE_RECOVER_T")
