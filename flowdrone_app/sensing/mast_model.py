"""The static physical model of the MAST's five hot-wire elements (pure numpy).

Geometry: five elements on the vertical PCBs of a pentagonal tower, the outward window normal of
element ``i`` at azimuth ``phi_i = 72 deg * i`` in the MAST frame (= body FLU: x forward, y left). A
flow "at angle theta" moves TOWARD ``theta`` (from +x, counter-clockwise), with horizontal speed U.

Each element, after King's law ``E^2 = A + B * U_eff^n``, responds to an effective cooling speed
``U_eff``. Its directional response is Jorgensen's, with the angle ``alpha`` between the flow's
arrival direction and the window normal (``alpha = theta + pi - phi``: 0 when the flow comes straight
at the window from outside):

    U_eff^2 = U^2 * (w(alpha) * cos^2(alpha) + k^2 * sin^2(alpha)) + h^2 * U_z^2

``k`` is the yaw (tangential) sensitivity, ``h`` the pitch (vertical) sensitivity. The lee factor
``w(alpha)`` is 1 for flow arriving from the element's outside and falls to ``lee_factor`` for flow
arriving from behind (through the tower and the PCB's own shadow). Without it a cos^2 law cannot tell
theta from theta + 180 deg; with it the pentagon resolves the full circle.

Used by the synthetic MAST in ``sim/mast.py`` (which adds dynamics, noise, drift and the ADC) and by
the physical-inversion estimator, which fits these parameters to tunnel data.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

N_ELEMENTS = 5
NOMINAL_AZIMUTHS_RAD = np.arange(N_ELEMENTS) * (2 * math.pi / N_ELEMENTS)
LEE_SHARPNESS = 0.15  # width (in cos alpha) of the smooth switch between windward and lee response


@dataclass(frozen=True)
class MastParams:
    """Per-element parameters, each an array of shape (5,)."""

    azimuth_rad: np.ndarray
    king_a_v2: np.ndarray  # A: E^2 at zero flow (natural convection), V^2
    king_b: np.ndarray  # B, V^2 / (m/s)^n
    king_n: np.ndarray  # n, about 0.4-0.5
    yaw_k: np.ndarray  # k, tangential sensitivity
    pitch_h: np.ndarray  # h, vertical sensitivity
    lee_factor: np.ndarray  # w for flow from behind the window, < 1

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            arr = np.asarray(value, dtype=float)
            if arr.shape != (N_ELEMENTS,):
                raise ValueError(f"MastParams.{name}: expected shape ({N_ELEMENTS},), got {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"MastParams.{name}: non-finite values {arr}")
            object.__setattr__(self, name, arr)

    @classmethod
    def nominal(cls) -> MastParams:
        """A typical MAST: identical elements (a real unit's differ: see ``sim.mast``)."""
        ones = np.ones(N_ELEMENTS)
        return cls(
            azimuth_rad=NOMINAL_AZIMUTHS_RAD.copy(),
            king_a_v2=2.0 * ones,
            king_b=1.5 * ones,
            king_n=0.45 * ones,
            yaw_k=0.25 * ones,
            pitch_h=0.3 * ones,
            lee_factor=0.55 * ones,
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(v).tolist() for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> MastParams:
        return cls(**{k: np.asarray(v, dtype=float) for k, v in d.items()})


def lee_weight(cos_alpha: np.ndarray, lee_factor: np.ndarray) -> np.ndarray:
    """1 for flow arriving at the window from outside, ``lee_factor`` from behind, smooth between."""
    s = 0.5 * (1.0 + np.tanh(cos_alpha / LEE_SHARPNESS))
    return lee_factor + (1.0 - lee_factor) * s


def effective_speed(params: MastParams, speed_m_s: np.ndarray, angle_rad: np.ndarray, vertical_m_s=0.0):
    """U_eff of each element, shape (n, 5), for horizontal speed/angle (n,) and vertical speed."""
    u = np.asarray(speed_m_s, dtype=float)[:, None]
    alpha = np.asarray(angle_rad, dtype=float)[:, None] + math.pi - params.azimuth_rad[None, :]
    c = np.cos(alpha)
    s2 = 1.0 - c * c
    uz2 = np.asarray(vertical_m_s, dtype=float).reshape(-1, 1) ** 2
    ueff2 = (
        u * u * (lee_weight(c, params.lee_factor) * c * c + params.yaw_k**2 * s2) + params.pitch_h**2 * uz2
    )
    return np.sqrt(np.maximum(ueff2, 0.0))


def element_volts(params: MastParams, speed_m_s, angle_rad, vertical_m_s=0.0) -> np.ndarray:
    """Static bridge voltages (n, 5) by King's law from the effective speeds."""
    ueff = effective_speed(params, np.atleast_1d(speed_m_s), np.atleast_1d(angle_rad), vertical_m_s)
    return np.sqrt(params.king_a_v2 + params.king_b * ueff**params.king_n)


def air_to_speed_angle(air_rel_flu_m_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relative air velocity (n, 3) body FLU -> horizontal speed, angle (toward, rad), vertical."""
    a = np.atleast_2d(air_rel_flu_m_s)
    return np.hypot(a[:, 0], a[:, 1]), np.arctan2(a[:, 1], a[:, 0]), a[:, 2]


def speed_angle_to_air(speed_m_s: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Horizontal speed and angle -> air velocity (n, 3) in the MAST/body frame (vertical 0)."""
    s = np.asarray(speed_m_s, dtype=float)
    a = np.asarray(angle_rad, dtype=float)
    return np.stack([s * np.cos(a), s * np.sin(a), np.zeros_like(s)], axis=-1)


def angle_error_deg(pred_rad: np.ndarray, true_rad: np.ndarray) -> np.ndarray:
    """Absolute angle error in degrees, wrapped correctly across 0/360."""
    d = (np.asarray(pred_rad) - np.asarray(true_rad) + math.pi) % (2 * math.pi) - math.pi
    return np.abs(np.degrees(d))
