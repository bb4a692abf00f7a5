import numpy as np
import pytest

from flowdrone_app.core.metrics import axis_metrics


def test_metrics_on_x():
    pos = np.array([[0.0, 0, 1], [0.2, 5, 1], [-0.1, 0, 1], [0.4, 0, 1]])
    m = axis_metrics(pos, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert m.max_error_m == pytest.approx(0.4)
    assert m.mse_m2 == pytest.approx((0 + 0.04 + 0.01 + 0.16) / 4)
    assert m.range_m == pytest.approx(0.5)


def test_metrics_along_another_axis_and_bad_input():
    pos = np.array([[0.0, 0.0, 1.0], [0.0, -0.3, 1.0]])
    m = axis_metrics(pos, np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0]))
    assert m.max_error_m == pytest.approx(0.3)
    with pytest.raises(ValueError, match="N x 3"):
        axis_metrics(np.zeros((0, 3)), np.zeros(3), np.array([1.0, 0, 0]))


def test_the_max_error_splits_at_the_gusts_onset():
    """Start-up (before the onset) and gust phase (from it): the whole flight's max error is the larger;
    without a known onset, or with a phase missing, the part is NaN (None in the sidecar)."""
    import math

    from flowdrone_app.core.metrics import gust_onset_index

    t = np.arange(0.0, 30.0, 0.025)
    x = np.where(t < 12.0, 0.05 * np.exp(-t), 0.0) + np.where(t >= 12.0, 0.2 * np.sin(t - 12.0) ** 2, 0.0)
    pos = np.column_stack([x, np.zeros_like(t), np.ones_like(t)])
    k = gust_onset_index(t, 12.0)
    assert t[k] == pytest.approx(12.0) and t[k - 1] < 12.0
    m = axis_metrics(pos, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), k)
    assert m.startup_max_error_m == pytest.approx(0.05)
    assert m.gust_max_error_m == pytest.approx(0.2, rel=1e-3)
    assert m.max_error_m == max(m.startup_max_error_m, m.gust_max_error_m)
    whole = axis_metrics(pos, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]))
    assert math.isnan(whole.gust_max_error_m) and whole.max_error_m == m.max_error_m
    no_calm = axis_metrics(pos, np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), 0)
    assert math.isnan(no_calm.startup_max_error_m) and no_calm.as_dict()["startup_max_error_m"] is None
