"""How good a sensor model is: its errors against tunnel data, and the physical inversion's on the same.

Angle errors in deg, wrapped across 0/360; speed errors in m/s; mean and 95th percentile of each
(:data:`METRIC_KEYS`). What ``flowdrone sensor train`` writes into the card's ``test_metrics`` and
``flowdrone sensor evaluate`` prints.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np

from flowdrone_app.sensing.calibration import CalibrationData
from flowdrone_app.sensing.mast_model import MastParams, angle_error_deg
from flowdrone_app.sensing.physical import PhysicalInversion

METRIC_KEYS = ("angle_mean_deg", "angle_p95_deg", "speed_mean_m_s", "speed_p95_m_s")


STILL_AIR_M_S = 0.05  # below this true speed the flow has no direction to find: no angle error counted


def accuracy_metrics(
    speed_m_s: np.ndarray, angle_rad: np.ndarray, true_speed_m_s: np.ndarray, true_angle_rad: np.ndarray
) -> dict[str, float]:
    """Mean and 95th-percentile absolute errors: angle in deg (wrapped across 0/360), speed in m/s.

    The angle errors leave out still air (true speed below :data:`STILL_AIR_M_S`: a tunnel sweep's
    fans-off rows), where the flow has no direction; NaN when every row is still air. The speed errors
    count every row."""
    true_speed = np.asarray(true_speed_m_s)
    moving = true_speed >= STILL_AIR_M_S
    ang = angle_error_deg(np.asarray(angle_rad)[moving], np.asarray(true_angle_rad)[moving])
    spd = np.abs(np.asarray(speed_m_s) - true_speed)
    return {
        "angle_mean_deg": float(np.mean(ang)) if len(ang) else math.nan,
        "angle_p95_deg": float(np.percentile(ang, 95)) if len(ang) else math.nan,
        "speed_mean_m_s": float(np.mean(spd)),
        "speed_p95_m_s": float(np.percentile(spd, 95)),
    }


class EvaluatedModel(Protocol):
    """What :func:`evaluate` needs of a model (:class:`~flowdrone_app.sensing.sensor_model.SensorModel`)."""

    @property
    def physical_params(self) -> MastParams: ...

    def predict(self, volts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def evaluate(
    model: EvaluatedModel, data: CalibrationData, physical: MastParams | None = None
) -> dict[str, Any]:
    """The network's and the physical inversion's errors on ``data``, and their ratio (network/physical).

    ``physical`` defaults to the parameters in the model's card. Every row counts, in range or not;
    still-air rows count for the speed errors only (``still_air_rows`` says how many there were).
    """
    speed, angle, in_range = model.predict(data.volts)
    p_speed, p_angle, _ = PhysicalInversion(physical or model.physical_params).predict(data.volts)
    net = accuracy_metrics(speed, angle, data.speed_m_s, data.angle_rad)
    phys = accuracy_metrics(p_speed, p_angle, data.speed_m_s, data.angle_rad)
    return {
        "n_samples": len(data),
        "still_air_rows": int(np.sum(np.asarray(data.speed_m_s) < STILL_AIR_M_S)),
        "in_range_fraction": float(np.mean(in_range)),
        "network": net,
        "physical": phys,
        "ratio": {k: net[k] / phys[k] if phys[k] > 0 else None for k in METRIC_KEYS},
        "source": data.source,
    }
