"""Aerodynamic drag on a quadrotor: Craig, Yeo & Paley (2020), bluff-body plus rotor-induced drag.

Pure: the simulator applies it, and the wind-feedforward controller predicts it with the nominal model.

Both act on the air velocity relative to the vehicle in the body frame, ``V = R^T (w - v)`` (wind
minus vehicle velocity), and push the vehicle along it:

* bluff body: ``f = 1/2 rho |V| A C_d V``
* induced, per rotor j: ``f = (N_b/4) rho c C_la a_eff sin(a_ind) omega_j rbar^2 (V . u1) u1``,
  ``u1`` the horizontal (body x-y) direction of ``V``, so ``(V . u1) u1`` is the horizontal part of V;
  ``a_ind = atan(lambda_0 / 0.75)``, ``a_eff = theta_0 + 3/4 theta_tw - a_ind``, omega in rad/s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class DragModel:
    bluff_coeff_kg_m: float  # 1/2 rho A C_d
    induced_coeff_kg_rad: float  # (N_b/4) rho c C_la a_eff sin(a_ind) rbar^2, per rotor, per rad/s

    @classmethod
    def from_params(
        cls,
        *,
        air_density_kg_m3: float,
        frontal_area_m2: float,
        drag_coeff: float,
        induced_drag: bool,
        inflow_ratio: float,
        blade_root_pitch_deg: float,
        blade_twist_deg: float,
        n_blades: int,
        blade_chord_m: float,
        blade_radius_m: float,
        lift_slope_per_rad: float,
    ) -> DragModel:
        bluff = 0.5 * air_density_kg_m3 * frontal_area_m2 * drag_coeff
        induced = 0.0
        if induced_drag:
            a_ind = math.atan(inflow_ratio / 0.75)
            a_eff = math.radians(blade_root_pitch_deg) + 0.75 * math.radians(blade_twist_deg) - a_ind
            induced = (
                (n_blades / 4)
                * air_density_kg_m3
                * blade_chord_m
                * lift_slope_per_rad
                * a_eff
                * math.sin(a_ind)
                * blade_radius_m**2
            )
        return cls(bluff, induced)

    def force_body_n(
        self, air_rel_body_m_s: Sequence[float], rotor_omega_sum_rad_s: float
    ) -> tuple[float, float, float]:
        """Drag force (N, body frame) from the relative air velocity (m/s, body frame)."""
        vx, vy, vz = air_rel_body_m_s
        k_bluff = self.bluff_coeff_kg_m * math.sqrt(vx * vx + vy * vy + vz * vz)
        k_ind = self.induced_coeff_kg_rad * rotor_omega_sum_rad_s
        return ((k_bluff + k_ind) * vx, (k_bluff + k_ind) * vy, k_bluff * vz)

    def scaled(self, factor: float) -> DragModel:
        """This model with both drag terms multiplied by ``factor`` (a vehicle draggier than nominal)."""
        return DragModel(self.bluff_coeff_kg_m * factor, self.induced_coeff_kg_rad * factor)
