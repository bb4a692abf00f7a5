"""A leased simulated vehicle (``sim.build.lease_quadrotor``) flies exactly as a new one.

The process keeps pybullet worlds its flights are done with; the next flight of the same airframe gets
one back, reset. Whatever the last flight left (a crash on the ground, a body at rest long enough for
Bullet to put it to sleep, a saturated rate loop, another drag or wind), the next flight must be bit for
bit what a fresh world gives.
"""

import numpy as np
import pytest

from flowdrone_app.config import load_config
from sim import build
from sim.build import build_quadrotor, lease_quadrotor, release_quadrotor
from sim.px4_onboard import OnboardCommand
from sim.wind import NoWind, StepGust


@pytest.fixture(autouse=True)
def empty_pool():
    build._idle.clear()
    yield
    for sims in build._idle.values():
        for sim in sims:
            sim.close()
    build._idle.clear()


def _script(sim) -> list:
    """A scripted flight: climb, a violent roll that saturates the mixer, hover; every state."""
    out = []
    for k in range(240):
        rate = (6.0, 0.0, 1.0) if 60 <= k < 70 else (0.0, 0.1, 0.0)
        sim.set_command(OnboardCommand(rate, 0.9 if k < 30 else sim.hover_thrust_norm))
        sim.step(6)
        st = sim.state()
        out.append((st.pos_enu_m.tolist(), st.quat_enu_flu.tolist(), st.vel_enu_m_s.tolist(), sim.t_s))
    return out


def _wreck(sim) -> None:
    """Motors off: the vehicle falls, hits the ground and lies there for 10 s (Bullet sleeps it)."""
    sim.set_command(OnboardCommand((0.0, 0.0, 0.0), 0.0))
    sim.step(2400)
    assert sim.state().pos_enu_m[2] < 0.2


def test_a_leased_vehicle_after_a_crash_flies_as_a_new_one():
    cfg = load_config()
    gust = StepGust(start_s=0.2, base_m_s=1.0, top_m_s=6.0, slope_m_s2=8.0, direction_deg=30.0)
    with build_quadrotor(cfg, gust) as fresh:
        expected = _script(fresh)
    first = lease_quadrotor(cfg, NoWind())
    _wreck(first)
    release_quadrotor(first)
    again = lease_quadrotor(cfg, gust)
    assert again is first, "the idle vehicle is handed out again"
    assert again.t_s == 0.0 and again.wind is gust
    assert _script(again) == expected
    release_quadrotor(again)


def test_a_leased_vehicle_flies_its_own_flights_wind():
    """The physics kernel holds the gust it evaluates: a new flight's gust replaces the last one's."""
    cfg = load_config()
    first = StepGust(start_s=0.2, base_m_s=0.0, top_m_s=8.0, slope_m_s2=8.0, direction_deg=90.0)
    second = StepGust(start_s=0.1, base_m_s=2.0, top_m_s=5.0, slope_m_s2=6.0, direction_deg=200.0)
    with build_quadrotor(cfg, second) as fresh:
        expected = _script(fresh)
    a = lease_quadrotor(cfg, first)
    _script(a)
    release_quadrotor(a)
    del first
    b = lease_quadrotor(cfg, second)
    assert b is a
    assert _script(b) == expected
    release_quadrotor(b)


def test_the_pool_keeps_airframes_apart_and_takes_no_grounded_world():
    cfg = load_config()
    heavy = load_config(overrides=["sim.mass_scale=1.2"])
    a = lease_quadrotor(cfg)
    release_quadrotor(a)
    b = lease_quadrotor(heavy)
    assert b is not a, "another airframe gets its own world"
    assert b.params.mass_kg == pytest.approx(a.params.mass_kg * 1.2)
    release_quadrotor(b)
    c = lease_quadrotor(cfg)
    assert c is a
    c.disable_collisions()  # sim-vehicle's kinematic ground: not a world another flight may inherit
    release_quadrotor(c)
    assert c.closed
    d = lease_quadrotor(cfg)
    assert d is not c and not d.closed
    release_quadrotor(d)


def test_the_pool_keeps_a_few_and_closes_the_rest():
    cfg = load_config()
    sims = [lease_quadrotor(cfg) for _ in range(4)]
    assert len({id(s) for s in sims}) == 4, "vehicles in use are never shared"
    for s in sims:
        release_quadrotor(s)
    assert sum(s.closed for s in sims) == 4 - build._IDLE_MAX
    again = [lease_quadrotor(cfg) for _ in range(build._IDLE_MAX)]
    assert all(not s.closed for s in again)
    for s in again:
        release_quadrotor(s)


def test_released_twice_or_closed_is_harmless():
    cfg = load_config()
    twice = lease_quadrotor(cfg)
    release_quadrotor(twice)
    release_quadrotor(twice)
    x, y = lease_quadrotor(cfg), lease_quadrotor(cfg)
    assert x is not y, "a vehicle released twice is still handed to one flight only"
    x.close(), y.close()
    build._idle.clear()
    a = lease_quadrotor(cfg)
    a.close()
    release_quadrotor(a)  # a closed world is never kept
    assert not any(build._idle.values())
    b = build_quadrotor(cfg)  # built, not leased: closed on release
    release_quadrotor(b)
    assert b.closed
    np.testing.assert_equal(len(build._idle), 0)


def test_a_campaign_over_many_airframes_keeps_only_a_few_worlds():
    sims = []
    for k in range(8):
        sim = lease_quadrotor(load_config(overrides=[f"sim.mass_scale={0.8 + 0.05 * k}"]))
        release_quadrotor(sim)
        sims.append(sim)
    assert sum(len(v) for v in build._idle.values()) == build._IDLE_TOTAL
    assert all(s.closed for s in sims[:4]) and not any(s.closed for s in sims[4:]), "the oldest go first"
