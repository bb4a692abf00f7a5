"""The plain-float finiteness checks of the per-tick values (a finite sum proves all finite; else each is
looked at): the same answers as numpy's, overflowing sums and every position of a NaN or inf included."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flowdrone_app.core.safety import CommandLimits, limit_command
from flowdrone_app.core.types import RateThrustCommand, VehicleState

BIG = 1e308  # finite, but two of them sum to inf


def _state(values: list[float]) -> VehicleState:
    a = np.array(values, dtype=float)
    return VehicleState(0.0, a[0:3], a[3:6], a[6:10], a[10:13])


def _numpy_state_finite(s: VehicleState) -> bool:
    return bool(
        np.isfinite(s.pos_enu_m).all()
        and np.isfinite(s.vel_enu_m_s).all()
        and np.isfinite(s.quat_enu_flu).all()
        and np.isfinite(s.rate_flu_rad_s).all()
    )


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_state_is_finite_sees_every_component(bad: float) -> None:
    base = [0.1, -0.2, 1.0, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03]
    assert _state(base).is_finite() is True
    for i in range(len(base)):
        values = list(base)
        values[i] = bad
        s = _state(values)
        assert s.is_finite() is False
        assert _numpy_state_finite(s) is False


def test_state_is_finite_with_an_overflowing_sum() -> None:
    s = _state([BIG, BIG, BIG, -BIG, BIG, BIG, 1.0, 0.0, 0.0, 0.0, BIG, BIG, BIG])
    assert s.is_finite() is True  # every value finite, though their sum is inf
    s = _state([BIG, BIG, math.inf, 0.0, 0.0, -math.inf, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # inf - inf
    assert s.is_finite() is False


@pytest.mark.parametrize(
    ("rate", "thrust", "finite"),
    [
        ((0.1, 0.2, 0.3), 10.0, True),
        ((BIG, BIG, 0.0), BIG, True),
        ((math.nan, 0.0, 0.0), 10.0, False),
        ((0.0, math.inf, 0.0), 10.0, False),
        ((0.0, 0.0, -math.inf), 10.0, False),
        ((0.0, 0.0, 0.0), math.nan, False),
        ((math.inf, 0.0, 0.0), -math.inf, False),
        ((0.0, 0.0, 0.0), np.float64(math.inf), False),
        ((0.0, 0.0, 0.0), np.float64(3.0), True),
    ],
)
def test_command_is_finite(rate: tuple[float, float, float], thrust: float, finite: bool) -> None:
    cmd = RateThrustCommand(np.array(rate), thrust)
    assert cmd.is_finite() is finite
    expected = bool(np.isfinite(cmd.rate_flu_rad_s).all() and np.isfinite(cmd.thrust_n))
    assert expected is finite


LIMITS = CommandLimits(
    max_rate_flu_rad_s=(1.0, 2.0, 3.0), min_thrust_n=1.0, max_thrust_n=30.0, hover_thrust_n=15.0
)


def test_limit_command_clips_each_axis_to_its_own_limit() -> None:
    cmd = RateThrustCommand(np.array([1.5, -2.5, 3.5]), 40.0)
    out, why = limit_command(cmd, LIMITS)
    assert why == "command clipped to limits"
    assert out.rate_flu_rad_s.tolist() == [1.0, -2.0, 3.0] and out.thrust_n == 30.0
    inside = RateThrustCommand(np.array([0.5, -1.5, 2.5]), 20.0)
    assert limit_command(inside, LIMITS) == (inside, "")
    assert limit_command(inside, LIMITS)[0] is inside
    out, why = limit_command(RateThrustCommand(np.array([0.0, math.nan, 0.0]), 20.0), LIMITS)
    assert why == "non-finite command replaced"
    assert out.rate_flu_rad_s.tolist() == [0.0, 0.0, 0.0] and out.thrust_n == 15.0
