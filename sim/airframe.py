"""The simulated airframe's parameters from the configuration: what the pybullet vehicle
(``sim.quadrotor``) and its numpy twin (``sim.quadrotor_batched``) are built from. No pybullet here, so
that training, which steps the twin, needs none."""

from __future__ import annotations

from dataclasses import dataclass

from flowdrone_app.config.models import VehicleConfig
from sim.aero import DragModel


@dataclass(frozen=True, slots=True)
class QuadrotorParams:
    """Physical parameters the simulator needs (built from ``VehicleConfig``)."""

    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    arm_length_m: float
    thrust_coeff_n_s2: float
    torque_coeff_nm_s2: float
    motor_time_constant_s: float
    max_omega_rad_s: float
    min_omega_rad_s: float

    @property
    def rotor_max_thrust_n(self) -> float:
        return self.thrust_coeff_n_s2 * self.max_omega_rad_s**2


def quadrotor_params(vehicle: VehicleConfig) -> QuadrotorParams:
    return QuadrotorParams(
        mass_kg=vehicle.mass_kg,
        inertia_kg_m2=tuple(vehicle.inertia_kg_m2),  # type: ignore[arg-type]
        arm_length_m=vehicle.arm_length_m,
        thrust_coeff_n_s2=vehicle.thrust_coeff_n_s2,
        torque_coeff_nm_s2=vehicle.torque_coeff_nm_s2,
        motor_time_constant_s=vehicle.motor_time_constant_s,
        max_omega_rad_s=vehicle.max_omega_rad_s,
        min_omega_rad_s=vehicle.min_omega_rad_s,
    )


def drag_model(vehicle: VehicleConfig) -> DragModel:
    return DragModel.from_params(**vehicle.aero.model_dump())
