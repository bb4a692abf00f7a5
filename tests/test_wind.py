import math

import numpy as np
import pytest

from sim.build import mission_gust
from sim.wind import ConstantWind, NoWind, StepGust, Turbulence


def test_trivial_profiles():
    assert np.allclose(NoWind().velocity_enu_m_s(3.0), 0.0)
    assert np.allclose(ConstantWind((1.0, 2.0, 0.0)).velocity_enu_m_s(9.0), [1.0, 2.0, 0.0])


def test_step_gust_stages():
    g = StepGust(
        start_s=12.0,
        base_m_s=0.5,
        top_m_s=5.0,
        slope_m_s2=5.0,
        dip_start_after_high_s=3.0,
        dip_depth_m_s=1.0,
        dip_duration_s=1.0,
    )
    assert g.speed_m_s(11.9) == 0.5  # Low
    assert g.speed_m_s(12.5) == pytest.approx(0.5 + 2.5)  # Slope at 5 m/s^2
    assert g.high_start_s == pytest.approx(12.9)
    assert g.speed_m_s(14.0) == 5.0  # High
    assert g.speed_m_s(12.9 + 3.5) == pytest.approx(4.0)  # bottom of the dip
    assert g.speed_m_s(12.9 + 4.1) == 5.0  # dip over


@pytest.mark.parametrize("direction_deg", [0.0, 90.0, 225.0])
def test_gust_direction(direction_deg):
    g = StepGust(start_s=0.0, base_m_s=0.0, top_m_s=4.0, slope_m_s2=100.0, direction_deg=direction_deg)
    v = g.velocity_enu_m_s(1.0)
    a = math.radians(direction_deg)
    assert np.allclose(v, [4 * math.cos(a), 4 * math.sin(a), 0.0])


def test_randomized_gust_is_reproducible_from_the_seed(cfg):
    a = mission_gust(cfg.mission, np.random.default_rng(5))
    b = mission_gust(cfg.mission, np.random.default_rng(5))
    c = mission_gust(cfg.mission, np.random.default_rng(6))
    ts = np.linspace(0, 30, 301)
    va = [a.velocity_enu_m_s(t)[0] for t in ts]
    assert va == [b.velocity_enu_m_s(t)[0] for t in ts]
    assert va != [c.velocity_enu_m_s(t)[0] for t in ts]
    lo, hi = cfg.mission.gust.slope_m_s2
    assert lo <= a.slope_m_s2 <= hi
    # still air before the gust: turbulence scales with the mean speed
    assert all(abs(a.velocity_enu_m_s(t)[0]) < 1e-12 for t in ts if t < cfg.mission.calm_time_s)
    # about the peak speed during the gust
    during = [a.velocity_enu_m_s(t)[0] for t in ts if t > 15]
    assert abs(np.mean(during) - cfg.mission.peak_speed_m_s) < 0.5


def test_turbulence_statistics():
    turb = Turbulence.sample(np.random.default_rng(0), std_m_s=0.3, time_const_s=0.5, duration_s=2000.0)
    assert np.std(turb.samples_m_s) == pytest.approx(0.3, rel=0.1)
    assert turb.at(-1.0) == turb.samples_m_s[0] and turb.at(1e9) == turb.samples_m_s[-1]


def test_vectorized_speeds_equal_the_scalar_ones_bit_for_bit_in_every_phase():
    """The per-block shortcuts (Low, High away from the dip) give exactly the full formula's values."""
    gust = StepGust(
        start_s=2.0,
        base_m_s=0.4,
        top_m_s=5.0,
        slope_m_s2=4.0,
        dip_start_after_high_s=1.0,
        dip_depth_m_s=1.2,
        dip_duration_s=0.5,
        end_s=9.0,
    )
    rng = np.random.default_rng(7)
    starts = np.concatenate([np.arange(0.0, 10.0, 0.025), rng.uniform(0.0, 10.0, 200)])
    for t0 in starts:
        t = t0 + np.arange(1, 26) / 1000.0  # one DAQ block
        fast = gust.speeds_m_s(t)
        assert np.array_equal(fast, gust._speeds_any(t)), t0
        assert np.array_equal(fast, [gust.speed_m_s(x) for x in t]), t0
        shuffled = rng.permutation(t)  # any order of the times
        assert np.array_equal(gust.speeds_m_s(shuffled), gust._speeds_any(shuffled)), t0
