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
