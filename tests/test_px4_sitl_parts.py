"""The PX4 SITL parts that need no PX4: finding a build and saying why there is none, the settle test
before offboard, the clock that follows the autopilot's time, the ``--px4-*`` options.

The flights against a real PX4 SITL build are in ``test_px4_sitl.py`` (skipped where no build is found).
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from flowdrone_app.cli import main
from flowdrone_app.core.settle import SettleTest
from flowdrone_app.runtime.clock import AutopilotClock
from px4_sitl_support import fake_build
from sim.px4_sitl.locate import DEFAULT_BUILD, ENV_VAR, Px4BuildError, candidate, find_build
from sim.px4_sitl.process import Px4Sitl, check_speed_factor


# --- finding the build ---------------------------------------------------------------------------
def test_the_build_is_looked_for_in_the_option_then_the_environment_then_the_default_folder(tmp_path):
    assert candidate(tmp_path / "a", {ENV_VAR: str(tmp_path / "b")}) == (tmp_path / "a", "--px4-build")
    assert candidate(None, {ENV_VAR: str(tmp_path / "b")}) == (tmp_path / "b", ENV_VAR)
    assert candidate(None, {}) == (DEFAULT_BUILD.expanduser(), "default folder")
    assert not str(DEFAULT_BUILD.expanduser()).startswith(str(Path(__file__).resolve().parents[1]))


def test_a_complete_build_is_found_with_its_version(tmp_path):
    build = find_build(fake_build(tmp_path / "b"))
    assert build.version == "v1.15.2" and build.is_v1_15 and build.source == "--px4-build"
    assert build.px4 == tmp_path / "b" / "bin" / "px4" and build.etc == tmp_path / "b" / "etc"


@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ({"elf": False}, "not a program for this machine"),
        ({"executable": False}, "not executable"),
        ({"airframe": False}, "no SIH quad-X airframe"),
    ],
)
def test_an_unusable_build_says_what_is_wrong(tmp_path, shape, message):
    root = fake_build(tmp_path / "b", **shape)
    with pytest.raises(Px4BuildError, match=message):
        find_build(root)


def test_no_build_says_where_it_looked_and_how_to_make_one(tmp_path):
    with pytest.raises(Px4BuildError) as err:
        find_build(tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in str(err.value) and "px4_sitl_default" in str(err.value)
    with pytest.raises(Px4BuildError, match="has no bin/px4"):
        find_build(tmp_path)


def test_check_for_px4_sitl_fails_by_name_without_a_build(tmp_path, capsys):
    assert main(["check", "--for", "px4-sitl", "--px4-build", str(tmp_path / "none"), "--json"]) == 1
    out = capsys.readouterr().out
    assert '"px4 sitl build"' in out and "no PX4 SITL build at" in out
    # the simulator's job does not need PX4: its verdict is unchanged
    assert main(["check", "--for", "sim", "--px4-build", str(tmp_path / "none"), "--json"]) == 0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--backend", "sim", "--px4-speed-factor", "4"], "only --backend px4-sitl"),
        (["--backend", "px4-sitl", "--px4-speed-factor", "nan"], "--px4-speed-factor"),
        (["--backend", "px4-sitl", "--px4-speed-factor", "50"], "--px4-speed-factor"),
        (["--backend", "px4-sitl", "--px4-instance", "10"], "--px4-instance 10"),
        (
            ["--backend", "px4-sitl", "--px4-build", "/nonexistent/px4"],
            "no PX4 SITL build at /nonexistent/px4",
        ),
    ],
)
def test_bad_px4_options_exit_2_naming_the_option_before_anything_is_written(tmp_path, capsys, argv, message):
    assert main(["fly", *argv, "--log-dir", str(tmp_path / "logs"), "--no-dashboard"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()


def test_the_speed_factor_and_the_supervisor_settings_are_bounded(tmp_path):
    for bad in (0.0, -1.0, float("inf"), float("nan"), 11.0):
        with pytest.raises(ValueError, match="speed factor"):
            check_speed_factor(bad)
    build = find_build(fake_build(tmp_path / "b"))
    with pytest.raises(ValueError, match="instance"):
        Px4Sitl(build, instance=12)
    with pytest.raises(ValueError, match="startup_timeout_s"):
        Px4Sitl(build, startup_timeout_s=float("inf"))


# --- the settle test -----------------------------------------------------------------------------
def _settle_run(test: SettleTest, pos, vel, dt=0.02) -> float | None:
    """Feed samples; the time the test first passes (None: never)."""
    for k, (p, v) in enumerate(zip(pos, vel, strict=True)):
        if test.update(k * dt, p, v):
            return k * dt
    return None


def test_an_estimators_velocity_noise_settles_where_the_raw_speed_never_would():
    """EKF2-like white noise of 0.12 m/s per axis on a vehicle at rest: the raw speed is above 0.15 m/s
    most of the time (|v| ~ 0.19 m/s typical), the low-passed one settles within a second or two."""
    rng = np.random.default_rng(3)
    vel = rng.normal(0.0, 0.12, (500, 3))
    pos = rng.normal(0.0, 0.03, (500, 3))
    assert np.mean(np.linalg.norm(vel, axis=1) < 0.15) < 0.5
    t = _settle_run(SettleTest(0.15, 0.15, 1.0, 0.5), pos, vel)
    assert t is not None and t < 2.5


def test_a_vehicle_still_moving_or_away_from_the_point_never_settles():
    n = 500
    moving = np.tile([0.3, 0.0, 0.0], (n, 1))  # a steady drift is not noise: it does not average out
    assert _settle_run(SettleTest(1.0, 0.15, 1.0, 0.5), np.zeros((n, 3)), moving) is None
    away = np.tile([0.4, 0.0, 0.0], (n, 1))
    assert _settle_run(SettleTest(0.15, 0.15, 1.0, 0.5), away, np.zeros((n, 3))) is None


def test_a_vehicle_dropping_out_of_a_still_hover_does_not_settle_while_the_slow_filter_lags():
    """Through PX4 SITL a 20 % heavier vehicle's Hold sank at 1.2 m/s: the 2 s low-pass still read
    0.3 m/s and the test passed, offboard started 0.5 m low and falling. The quick filter sees it."""
    dt, n = 0.02, 300
    vel = np.zeros((n, 3))
    pos = np.zeros((n, 3))
    vel[200:, 2] = -1.2  # still for 4 s, then dropping
    pos[200:, 2] = -1.2 * dt * np.arange(1, n - 199)
    test = SettleTest(0.5, 0.4, 1.0, 2.0)
    verdicts = [test.update(k * dt, pos[k], vel[k]) for k in range(n)]
    assert any(verdicts[:200])  # settled while still
    assert not any(verdicts[215:])  # not once the drop has lasted 0.3 s
    assert "now" in test.describe()


def test_the_settle_test_starts_over_after_a_gap_or_a_landing():
    test = SettleTest(0.15, 0.15, 1.0, 0.5)
    for k in range(40):
        assert not test.update(k * 0.02, np.zeros(3), np.zeros(3))  # 0.78 s still
    assert not test.update(0.8, np.full(3, np.nan), np.zeros(3))  # a NaN sample: start over
    assert not test.update(0.82, np.zeros(3), np.zeros(3), in_air=True)
    assert not test.update(1.5, np.zeros(3), np.zeros(3))  # 0.68 s since the restart
    assert test.update(1.9, np.zeros(3), np.zeros(3))
    assert not test.update(1.92, np.zeros(3), np.zeros(3), in_air=False)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_settle_settings_must_be_finite_and_positive(bad):
    with pytest.raises(ValueError):
        SettleTest(bad, 0.1, 1.0, 0.5)
    with pytest.raises(ValueError):
        SettleTest(0.1, 0.1, 1.0, bad)


@pytest.mark.parametrize(
    "override",
    [
        "link.settle_speed_m_s=0",
        "link.settle_speed_m_s=5",
        "link.settle_time_s=0",
        "link.settle_filter_s=nan",
        "link.hover_tolerance_m=3",
        "link.ready_timeout_s=inf",
    ],
)
def test_the_settle_and_readiness_settings_are_bounded(tmp_path, capsys, override):
    assert main(["fly", "--set", override, "--log-dir", str(tmp_path), "--no-dashboard"]) == 2
    assert override.split("=")[0].split(".")[1] in capsys.readouterr().err


# --- the clock that follows the autopilot ---------------------------------------------------------
class _Autopilot:
    """An autopilot clock running ``rate`` times the wall, seen through time-stamped samples."""

    def __init__(self, rate: float, boot_s: float = 100.0) -> None:
        self.rate, self.boot_s, self.mono0 = rate, boot_s, time.monotonic()
        self.silent = False

    def sample(self) -> tuple[float, float] | None:
        if self.silent:
            return None
        mono = time.monotonic()
        return self.boot_s + (mono - self.mono0) * self.rate, mono


def test_the_autopilot_clock_runs_at_the_autopilots_rate_without_a_jump_at_the_switch():
    ap = _Autopilot(rate=4.0)
    clock = AutopilotClock(rate_hint=1.0, window_s=0.5)
    time.sleep(0.05)
    before = clock.now()
    clock.follow(ap.sample)
    at_switch = clock.now()
    assert 0.0 <= at_switch - before < 0.02  # continuous: no jump to the autopilot's 100 s
    time.sleep(0.6)
    clock.now()
    w0, c0 = time.monotonic(), clock.now()
    time.sleep(0.3)
    w1, c1 = time.monotonic(), clock.now()
    assert clock.rate() == pytest.approx(4.0, rel=0.05)
    assert (c1 - c0) / (w1 - w0) == pytest.approx(4.0, rel=0.1)


def test_the_autopilot_clock_sleeps_autopilot_seconds_and_never_runs_backwards():
    ap = _Autopilot(rate=4.0)
    clock = AutopilotClock(rate_hint=4.0)
    clock.follow(ap.sample)

    async def tick() -> float:
        t0, w0 = clock.now(), time.monotonic()
        await clock.sleep_until(t0 + 0.4)  # 0.4 s of the autopilot's time: 0.1 s of the wall's
        assert clock.now() >= t0 + 0.4
        return time.monotonic() - w0

    assert asyncio.run(tick()) == pytest.approx(0.1, abs=0.03)
    ap.silent = True  # the telemetry stops: time goes on at the last rate seen, never backwards
    a = clock.now()
    time.sleep(0.05)
    assert clock.now() > a
    ap.silent, ap.boot_s = False, 0.0  # the autopilot rebooted: its time starts over, this clock goes on
    b = clock.now()
    time.sleep(0.05)
    assert clock.now() >= b


def test_the_autopilot_clock_checks_its_settings():
    for bad in (0.0, float("nan"), 1000.0):
        with pytest.raises(ValueError, match="rate_hint"):
            AutopilotClock(rate_hint=bad)
    with pytest.raises(ValueError, match="window_s"):
        AutopilotClock(window_s=0.0)
