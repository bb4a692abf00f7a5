"""What PX4's sensors would read on FlowDrone's simulated vehicle: IMU, magnetometer, barometer, GPS.

The PX4 simulator bridge (:mod:`sim.px4_sitl.bridge`) feeds these to PX4 SITL's ``simulator_mavlink``
as HIL_SENSOR and HIL_GPS. Each reading is the true state plus documented errors; the sizes are Gazebo
Classic's PX4 plugin defaults (``PX4-SITL_gazebo-classic``: ``gazebo_imu_plugin.h``, the ADIS16448
figures doubled; ``gazebo_magnetometer_plugin``; ``gazebo_barometer_plugin``; ``gazebo_gps_plugin``), the
simulator PX4's SITL documentation names as its reference:

* IMU (every physics step, 250 Hz: PX4's ``IMU_INTEG_RATE`` for simulators): gyroscope white noise
  3.39e-4 rad/s/sqrt(Hz) (0.0054 rad/s per 4 ms sample), bias random walk 3.88e-5 rad/s^2/sqrt(Hz) with a
  1000 s correlation time, turn-on bias sigma 0.0087 rad/s (0.5 deg/s); accelerometer white noise
  4.0e-3 m/s^2/sqrt(Hz) (0.063 m/s^2 per sample), bias random walk 6.0e-3, 300 s, turn-on bias sigma
  0.196 m/s^2. The accelerometer reads the specific force, ``R^T (a - g)``, with ``a`` the step's mean
  acceleration (the change of velocity over the step), in body FRD, within a flight controller IMU's
  full scale (16 g, 2000 deg/s: a touchdown on the kinematic ground saturates it for a step);
* magnetometer (100 Hz): the Earth's field at the home position from PX4's own world magnetic model
  tables (v1.15.2, WMM-2020 at 2024.07: declination 3.350 deg, inclination 63.150 deg, 0.48224 gauss at
  47.397742 N, 8.545594 E, PX4 SITL's home), so that EKF2's strength and inclination checks pass and its
  heading agrees with the model it uses for the declination; white noise 4e-4 gauss/sqrt(Hz)
  (0.004 gauss per sample), bias random walk 6.4e-6 gauss/s/sqrt(Hz), 600 s;
* barometer (50 Hz): the ISA standard atmosphere at the true altitude (home 488 m AMSL), 1 Pa white
  noise (0.08 m), the temperature of the standard atmosphere;
* GPS (10 Hz, 3D fix, 10 satellites): the true position on a flat Earth around home and the true NED
  velocity, with a slowly wandering position error (a first-order Gauss-Markov process, 60 s correlation)
  and white velocity noise; it reports eph 1.0 m, epv 1.0 m. By default the wander is Gazebo Classic's:
  millimetres (``gps_pos_sigma_h_m`` 0.005 m, vertical 0.01 m; velocity noise 0.01 m/s), the position
  quality of the paper's indoor setting, where a motion-capture system gives the position; with
  :meth:`SensorErrors.with_gps_wander` a receiver outdoors (a u-blox M8/M9 in the open wanders by
  ~0.3 m horizontally and ~0.5 m vertically over a minute: ``with_gps_wander(0.3)``).

Pure: values in, values out; the random generator is passed in, no clock, no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from flowdrone_app.core.frames import quat_to_rotmat
from flowdrone_app.core.types import VehicleState

GRAVITY_M_S2 = 9.80665
EARTH_RADIUS_M = 6_371_000.0  # the flat-Earth radius of PX4's map projection (MapProjection)
HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's home: lat deg, lon deg, alt m AMSL

ACCEL_RANGE_M_S2 = 16.0 * GRAVITY_M_S2  # the full scale of a flight controller's IMU (ICM-42688: 16 g)
GYRO_RANGE_RAD_S = math.radians(2000.0)  # and 2000 deg/s

# PX4 v1.15.2's world magnetic model (src/lib/world_magnetic_model, bilinear in its 10 deg tables) at HOME
MAG_DECLINATION_DEG = 3.350
MAG_INCLINATION_DEG = 63.150
MAG_STRENGTH_GAUSS = 0.48224


def earth_field_ned_gauss(
    declination_deg: float = MAG_DECLINATION_DEG,
    inclination_deg: float = MAG_INCLINATION_DEG,
    strength_gauss: float = MAG_STRENGTH_GAUSS,
) -> np.ndarray:
    """The Earth's magnetic field in NED (gauss) from its declination, inclination and strength."""
    d, i = math.radians(declination_deg), math.radians(inclination_deg)
    horizontal = strength_gauss * math.cos(i)
    return np.array([horizontal * math.cos(d), horizontal * math.sin(d), strength_gauss * math.sin(i)])


def isa_pressure_pa(alt_amsl_m: float) -> float:
    """The ISA standard atmosphere's static pressure (troposphere) at an altitude above mean sea level."""
    return 101_325.0 * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def isa_temperature_c(alt_amsl_m: float) -> float:
    return 15.0 - 0.0065 * alt_amsl_m


def rotmat_ned_frd(q_enu_flu: np.ndarray) -> np.ndarray:
    """The body FRD -> NED rotation of a vehicle whose attitude is ``q_enu_flu`` (w, x, y, z)."""
    return np.asarray(_ENU_NED @ quat_to_rotmat(np.asarray(q_enu_flu, dtype=float)) @ _FLU_FRD)


_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # ENU <-> NED (its own inverse)
_FLU_FRD = np.diag([1.0, -1.0, -1.0])  # FLU <-> FRD


@dataclass(frozen=True)
class ImuErrors:
    """White noise densities, bias random walks and correlation times, turn-on bias sigmas."""

    gyro_noise_density: float = 2.0 * 35.0 / 3600.0 / 180.0 * math.pi  # rad/s/sqrt(Hz)
    gyro_random_walk: float = 2.0 * 4.0 / 3600.0 / 180.0 * math.pi  # rad/s^2/sqrt(Hz)
    gyro_bias_tau_s: float = 1000.0
    gyro_turn_on_sigma: float = 0.5 / 180.0 * math.pi  # rad/s
    accel_noise_density: float = 2.0 * 2.0e-3  # m/s^2/sqrt(Hz)
    accel_random_walk: float = 2.0 * 3.0e-3  # m/s^3/sqrt(Hz)
    accel_bias_tau_s: float = 300.0
    accel_turn_on_sigma: float = 20.0e-3 * 9.8  # m/s^2


@dataclass(frozen=True)
class SensorErrors:
    """Every error the sensors add (defaults: see the module); ``scaled(0)`` gives perfect sensors."""

    imu: ImuErrors = ImuErrors()
    mag_noise_density_gauss: float = 4e-4
    mag_random_walk_gauss: float = 6.4e-6
    mag_bias_tau_s: float = 600.0
    baro_noise_pa: float = 1.0
    gps_pos_sigma_h_m: float = 0.005
    gps_pos_sigma_v_m: float = 0.01
    gps_pos_tau_s: float = 60.0
    gps_vel_noise_m_s: float = 0.01
    gps_eph_m: float = 1.0
    gps_epv_m: float = 1.0

    def with_gps_wander(self, sigma_h_m: float) -> SensorErrors:
        """A GPS whose position wanders by ``sigma_h_m`` horizontally (5/3 of it vertically, velocity
        noise a sixth of it, at least 0.01 m/s), as receivers outdoors do (0.3 m: a u-blox M8/M9)."""
        if not (math.isfinite(sigma_h_m) and 0.0 <= sigma_h_m <= 5.0):
            raise ValueError(f"GPS wander {sigma_h_m} m: must be within 0 .. 5 m")
        return dataclasses.replace(
            self,
            gps_pos_sigma_h_m=sigma_h_m,
            gps_pos_sigma_v_m=sigma_h_m * 5.0 / 3.0,
            gps_vel_noise_m_s=max(0.01, sigma_h_m / 6.0),
            gps_eph_m=max(1.0, 3.0 * sigma_h_m),
            gps_epv_m=max(1.0, 5.0 * sigma_h_m),
        )

    def scaled(self, k: float) -> SensorErrors:
        """Every noise and bias times ``k`` (the reported accuracies stay)."""
        if not (math.isfinite(k) and 0.0 <= k <= 10.0):
            raise ValueError(f"sensor noise scale {k}: must be within 0 .. 10")
        i = self.imu
        return SensorErrors(
            imu=ImuErrors(
                i.gyro_noise_density * k,
                i.gyro_random_walk * k,
                i.gyro_bias_tau_s,
                i.gyro_turn_on_sigma * k,
                i.accel_noise_density * k,
                i.accel_random_walk * k,
                i.accel_bias_tau_s,
                i.accel_turn_on_sigma * k,
            ),
            mag_noise_density_gauss=self.mag_noise_density_gauss * k,
            mag_random_walk_gauss=self.mag_random_walk_gauss * k,
            mag_bias_tau_s=self.mag_bias_tau_s,
            baro_noise_pa=self.baro_noise_pa * k,
            gps_pos_sigma_h_m=self.gps_pos_sigma_h_m * k,
            gps_pos_sigma_v_m=self.gps_pos_sigma_v_m * k,
            gps_pos_tau_s=self.gps_pos_tau_s,
            gps_vel_noise_m_s=self.gps_vel_noise_m_s * k,
            gps_eph_m=self.gps_eph_m,
            gps_epv_m=self.gps_epv_m,
        )


@dataclass(frozen=True)
class ImuReading:
    accel_frd_m_s2: np.ndarray
    gyro_frd_rad_s: np.ndarray


@dataclass(frozen=True)
class GpsReading:
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    vel_ned_m_s: np.ndarray
    eph_m: float
    epv_m: float


class _Bias:
    """A first-order Gauss-Markov bias (per axis) driven by a random walk, plus a turn-on offset."""

    def __init__(self, rng: np.random.Generator, random_walk: float, tau_s: float, turn_on: float) -> None:
        self.rng = rng
        self.random_walk = random_walk
        self.tau_s = tau_s
        self.value = rng.normal(0.0, 1.0, 3) * turn_on

    def step(self, dt_s: float) -> np.ndarray:
        if self.random_walk > 0.0:
            self.value = self.value * (1.0 - dt_s / self.tau_s) + self.rng.normal(0.0, 1.0, 3) * (
                self.random_walk * math.sqrt(dt_s)
            )
        return self.value


class SensorModel:
    """The sensors of one simulated flight (one random stream, biases drawn at power-on)."""

    def __init__(
        self,
        rng: np.random.Generator,
        errors: SensorErrors | None = None,
        home: tuple[float, float, float] = HOME,
        field_ned_gauss: np.ndarray | None = None,
    ) -> None:
        self.rng = rng
        self.errors = e = errors if errors is not None else SensorErrors()
        self.lat0_deg, self.lon0_deg, self.alt0_m = home
        self.field_ned_gauss = earth_field_ned_gauss() if field_ned_gauss is None else field_ned_gauss
        i = e.imu
        self._gyro_bias = _Bias(rng, i.gyro_random_walk, i.gyro_bias_tau_s, i.gyro_turn_on_sigma)
        self._accel_bias = _Bias(rng, i.accel_random_walk, i.accel_bias_tau_s, i.accel_turn_on_sigma)
        self._mag_bias = _Bias(rng, e.mag_random_walk_gauss, e.mag_bias_tau_s, 0.0)
        sigma = np.array([e.gps_pos_sigma_h_m, e.gps_pos_sigma_h_m, e.gps_pos_sigma_v_m])
        self._gps_sigma = sigma
        self.gps_error_enu_m = rng.normal(0.0, 1.0, 3) * sigma  # stationary from the start

    def imu(self, state: VehicleState, accel_enu_m_s2: np.ndarray, dt_s: float) -> ImuReading:
        """The IMU sample of a step of ``dt_s`` whose mean acceleration was ``accel_enu_m_s2``."""
        i = self.errors.imu
        r = rotmat_ned_frd(state.quat_enu_flu)
        a = np.asarray(accel_enu_m_s2, dtype=float)
        specific_ned = np.array([a[1], a[0], -a[2]]) - np.array([0.0, 0.0, GRAVITY_M_S2])
        accel = r.T @ specific_ned
        w = state.rate_flu_rad_s
        gyro = np.array([w[0], -w[1], -w[2]], dtype=float)
        root = 1.0 / math.sqrt(dt_s)
        accel = (
            accel + self._accel_bias.step(dt_s) + self.rng.normal(0.0, 1.0, 3) * i.accel_noise_density * root
        )
        accel = np.clip(accel, -ACCEL_RANGE_M_S2, ACCEL_RANGE_M_S2)  # a touchdown's spike saturates it
        gyro = gyro + self._gyro_bias.step(dt_s) + self.rng.normal(0.0, 1.0, 3) * i.gyro_noise_density * root
        gyro = np.clip(gyro, -GYRO_RANGE_RAD_S, GYRO_RANGE_RAD_S)
        return ImuReading(accel, gyro)

    def mag_gauss(self, state: VehicleState, dt_s: float) -> np.ndarray:
        """The magnetometer's body-FRD reading (gauss); ``dt_s`` since its last sample."""
        e = self.errors
        r = rotmat_ned_frd(state.quat_enu_flu)
        noise = self.rng.normal(0.0, 1.0, 3) * e.mag_noise_density_gauss / math.sqrt(dt_s)
        return np.asarray(r.T @ self.field_ned_gauss + self._mag_bias.step(dt_s) + noise)

    def baro(self, state: VehicleState) -> tuple[float, float, float]:
        """(absolute pressure hPa, pressure altitude m, temperature deg C)."""
        alt = self.alt0_m + float(state.pos_enu_m[2])
        pa = isa_pressure_pa(alt) + self.rng.normal() * self.errors.baro_noise_pa
        pressure_alt = (1.0 - (pa / 101_325.0) ** (1.0 / 5.25588)) / 2.25577e-5
        return pa / 100.0, pressure_alt, isa_temperature_c(alt)

    def gps(self, state: VehicleState, dt_s: float) -> GpsReading:
        """The GPS fix; ``dt_s`` since the last one (the position error wanders over it)."""
        e = self.errors
        phi = math.exp(-dt_s / e.gps_pos_tau_s)
        self.gps_error_enu_m = self.gps_error_enu_m * phi + self.rng.normal(0.0, 1.0, 3) * self._gps_sigma * (
            math.sqrt(1.0 - phi * phi)
        )
        pos = np.asarray(state.pos_enu_m, dtype=float) + self.gps_error_enu_m
        lat, lon = self.geodetic(float(pos[0]), float(pos[1]))
        v = state.vel_enu_m_s
        vel_ned = (
            np.array([v[1], v[0], -v[2]], dtype=float) + self.rng.normal(0.0, 1.0, 3) * e.gps_vel_noise_m_s
        )
        return GpsReading(lat, lon, self.alt0_m + float(pos[2]), vel_ned, e.gps_eph_m, e.gps_epv_m)

    def geodetic(self, east_m: float, north_m: float) -> tuple[float, float]:
        """Latitude and longitude (deg) of a point ``east_m``, ``north_m`` from home, on a flat Earth."""
        lat = self.lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon = self.lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0_deg))))
        return lat, lon
