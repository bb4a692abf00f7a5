import numpy as np
import pytest

from flowdrone_app.core.wind_filter import RollingWindFilter, WindHistory


def test_rolling_max_over_the_window():
    f = RollingWindFilter(window_samples=100)
    f.push(np.tile([1.0, 0.0, 0.0], (50, 1)))
    f.push(np.array([[3.0, 0.0, 0.0]]))
    assert np.allclose(f.value(), [3.0, 0.0, 0.0])
    f.push(np.tile([2.0, 0.0, 0.0], (99, 1)))  # the 3.0 is still inside the 100-sample window
    assert f.value()[0] == pytest.approx(3.0)
    f.push(np.array([[2.0, 0.0, 0.0]]))  # now it has left
    assert f.value()[0] == pytest.approx(2.0)


def test_rolling_max_keeps_the_mean_direction():
    f = RollingWindFilter(window_samples=10)
    rng = np.random.default_rng(0)
    a = np.radians(225.0)
    speeds = 4.0 + 0.2 * rng.standard_normal(10)
    f.push(np.stack([speeds * np.cos(a), speeds * np.sin(a), np.zeros(10)], -1))
    v = f.value()
    assert np.hypot(v[0], v[1]) == pytest.approx(speeds.max())
    assert np.degrees(np.arctan2(v[1], v[0])) % 360 == pytest.approx(225.0, abs=1.0)


def test_filter_wraps_around_its_ring_buffer():
    f = RollingWindFilter(window_samples=7)
    seq = np.arange(1, 31, dtype=float)
    for chunk in np.array_split(seq, 9):
        f.push(np.stack([chunk, np.zeros_like(chunk), np.zeros_like(chunk)], -1))
    assert f.value()[0] == pytest.approx(30.0)
    assert np.isnan(RollingWindFilter(5).value()).all()


def test_history_is_five_values_five_ticks_apart():
    h = WindHistory(n=5, spacing_ticks=5)
    for k in range(30):
        h.push(np.array([float(k), 0.0, 0.0]))
    assert h.values()[:, 0].tolist() == [29.0, 24.0, 19.0, 14.0, 9.0]
    h2 = WindHistory()
    h2.push(np.array([1.0, 0, 0]))
    h2.push(np.array([2.0, 0, 0]))
    assert h2.values()[:, 0].tolist() == [2.0, 1.0, 1.0, 1.0, 1.0]


def test_uneven_blocks_keep_at_least_the_window():
    # the window is made of whole blocks, newest first, until they cover 100 samples
    f = RollingWindFilter(window_samples=100)
    f.push(np.tile([5.0, 0.0, 0.0], (30, 1)))  # oldest
    for _ in range(3):
        f.push(np.tile([1.0, 0.0, 0.0], (24, 1)))  # 72 samples: the 5.0 block is still needed
    assert f.value()[0] == pytest.approx(5.0)
    f.push(np.tile([1.0, 0.0, 0.0], (26, 1)))  # 98 + ... the 30-sample block no longer is
    assert f.value()[0] == pytest.approx(5.0)  # 24 * 3 + 26 = 98 < 100: still needed
    f.push(np.tile([1.0, 0.0, 0.0], (2, 1)))
    assert f.value()[0] == pytest.approx(1.0)


def test_a_block_longer_than_the_window_counts_by_its_newest_samples():
    f = RollingWindFilter(window_samples=10)
    f.push(np.vstack([np.tile([9.0, 0.0, 0.0], (5, 1)), np.tile([2.0, 0.0, 0.0], (10, 1))]))
    assert f.value()[0] == pytest.approx(2.0)


def test_planar_columns_and_nan():
    f = RollingWindFilter(window_samples=4)
    f.push_columns(np.array([[3.0, 4.0], [4.0, 3.0]]))  # (2, n): x, y rows, no vertical wind
    v = f.value()
    assert np.hypot(v[0], v[1]) == pytest.approx(5.0) and v[2] == 0.0
    f.push_columns(np.array([[np.nan], [0.0]]))
    assert np.isnan(f.value()).all()  # never a silent number
