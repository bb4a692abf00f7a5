"""A synthetic wind-tunnel sweep of a MAST unit, as in the paper (Sec. III-B): 1.3-5.0 m/s, 0-360 deg.

The unit (``sim.mast.SyntheticMast``, its constants fixed by its serial) stands on a turntable in a
steady horizontal flow. For each (speed, angle) point the tunnel settles, the first ``settle_samples``
1 kHz samples (the sensor's 570 Hz response to the step) are dropped, and ``samples_per_point``
consecutive samples are recorded, with the unit's noise, drift and ADC. One ``SyntheticMast`` runs through
the whole sweep, so its slow drift carries from point to point as a real unit's would.

Two kinds of sweep:

* :func:`grid_sweep`, the training sweep: a regular grid (default 24 speeds 1.3-5.0 m/s x 120 angles,
  3 deg apart, 20 samples each: 57,600 samples, about a minute of 1 kHz data);
* :func:`random_sweep`, a held-out test sweep: points drawn uniformly at random over the same speed
  range and the full circle, so the test set does not sit on the training grid.

Both return :class:`flowdrone_app.sensing.calibration.CalibrationData`; write it with
``write_calibration_csv`` for the documented tunnel CSV.

:class:`TunnelStand` is the same tunnel station by station, in time, for ``flowdrone sensor record
--daq sim``: the MAST on a turntable in the tunnel's flow, which ``set(speed, angle)`` changes (the
scripted turntable), seen by the flight simulator's DAQ (``sim.daq.SimDaq``) as a vehicle standing
still: the voltages come from the same synthetic unit, noise, drift and ADC as in a simulated flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flowdrone_app.core.clock import Clock
from flowdrone_app.core.types import VehicleState
from flowdrone_app.sensing.calibration import CalibrationData
from sim.mast import MastNoise, SyntheticMast

TUNNEL_SPEED_MIN_M_S = 1.3  # paper Sec. III-B: tunnel validation range
TUNNEL_SPEED_MAX_M_S = 5.0


def _default_speeds() -> tuple[float, ...]:
    return tuple(float(s) for s in np.linspace(TUNNEL_SPEED_MIN_M_S, TUNNEL_SPEED_MAX_M_S, 24))


def _default_angles() -> tuple[float, ...]:
    return tuple(float(a) for a in np.arange(0.0, 360.0, 3.0))


@dataclass(frozen=True)
class TunnelGrid:
    """The training sweep's points and how many samples each gets."""

    speeds_m_s: tuple[float, ...] = field(default_factory=_default_speeds)
    angles_deg: tuple[float, ...] = field(default_factory=_default_angles)
    samples_per_point: int = 20
    settle_samples: int = 10  # dropped after each change of condition (the 570 Hz step response)

    def __post_init__(self) -> None:
        _check_counts(self.samples_per_point, self.settle_samples)
        if not self.speeds_m_s or not self.angles_deg:
            raise ValueError("TunnelGrid: speeds_m_s and angles_deg must not be empty")
        if min(self.speeds_m_s) < 0:
            raise ValueError(f"TunnelGrid.speeds_m_s: must be >= 0, got {min(self.speeds_m_s)}")

    @property
    def n_points(self) -> int:
        return len(self.speeds_m_s) * len(self.angles_deg)


def _check_counts(samples_per_point: int, settle_samples: int) -> None:
    if samples_per_point < 1:
        raise ValueError(f"samples_per_point: must be >= 1, got {samples_per_point}")
    if settle_samples < 0:
        raise ValueError(f"settle_samples: must be >= 0, got {settle_samples}")


def _record(
    mast: SyntheticMast, speeds_m_s: np.ndarray, angles_deg: np.ndarray, samples_per_point: int, settle: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    volts = np.empty((len(speeds_m_s) * samples_per_point, 5))
    for i, (speed, angle) in enumerate(zip(speeds_m_s, angles_deg, strict=True)):
        v = mast.sample_steady(float(speed), float(np.radians(angle)), settle + samples_per_point)
        volts[i * samples_per_point : (i + 1) * samples_per_point] = v[settle:]
    return np.repeat(speeds_m_s, samples_per_point), np.repeat(angles_deg, samples_per_point), volts


def grid_sweep(
    rng: np.random.Generator,
    *,
    serial: int = 1,
    grid: TunnelGrid | None = None,
    noise: MastNoise | None = None,
) -> CalibrationData:
    """The training sweep of MAST unit ``serial`` over ``grid`` (speed-major, the turntable turning)."""
    grid = grid or TunnelGrid()
    mast = SyntheticMast.unit(rng, serial=serial, noise=noise)
    speeds = np.repeat(np.asarray(grid.speeds_m_s, float), len(grid.angles_deg))
    angles = np.tile(np.asarray(grid.angles_deg, float), len(grid.speeds_m_s))
    s, a, v = _record(mast, speeds, angles, grid.samples_per_point, grid.settle_samples)
    source = (
        f"synthetic tunnel grid sweep, MAST unit {serial}, {len(grid.speeds_m_s)} speeds "
        f"{min(grid.speeds_m_s):.2f}-{max(grid.speeds_m_s):.2f} m/s x {len(grid.angles_deg)} angles, "
        f"{grid.samples_per_point} samples per point"
    )
    return CalibrationData(s, a, v, source)


def random_sweep(
    rng: np.random.Generator,
    *,
    serial: int = 1,
    n_points: int = 400,
    samples_per_point: int = 20,
    settle_samples: int = 10,
    speed_range_m_s: tuple[float, float] = (TUNNEL_SPEED_MIN_M_S, TUNNEL_SPEED_MAX_M_S),
    noise: MastNoise | None = None,
) -> CalibrationData:
    """A held-out sweep: ``n_points`` conditions drawn uniformly over the speed range and 0-360 deg."""
    _check_counts(samples_per_point, settle_samples)
    lo, hi = speed_range_m_s
    if not 0 <= lo <= hi:
        raise ValueError(f"speed_range_m_s: need 0 <= low <= high, got {speed_range_m_s}")
    if n_points < 1:
        raise ValueError(f"n_points: must be >= 1, got {n_points}")
    speeds = rng.uniform(lo, hi, n_points)
    angles = rng.uniform(0.0, 360.0, n_points)
    mast = SyntheticMast.unit(rng, serial=serial, noise=noise)
    s, a, v = _record(mast, speeds, angles, samples_per_point, settle_samples)
    source = (
        f"synthetic tunnel random sweep, MAST unit {serial}, {n_points} points uniform over "
        f"{lo:.2f}-{hi:.2f} m/s x 0-360 deg, {samples_per_point} samples per point"
    )
    return CalibrationData(s, a, v, source)


class TunnelFlow:
    """The tunnel's flow, world ENU: along +x at the set speed, reached with a first-order spin-up
    (time constant ``spin_up_s``) from whatever it was when it was set. A wind profile
    (``velocities_enu_m_s``) for ``sim.daq.SimDaq``."""

    def __init__(self, spin_up_s: float = 0.3) -> None:
        if not spin_up_s >= 0:
            raise ValueError(f"spin_up_s: must be >= 0, got {spin_up_s}")
        self.spin_up_s = spin_up_s
        self._t_set = [-math.inf]  # each setting: when, the speed then, the target
        self._from = [0.0]
        self._to = [0.0]

    def speeds_m_s(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, float)
        k = np.searchsorted(np.asarray(self._t_set), t, side="right") - 1
        t_set, v0, v1 = (np.asarray(a)[k] for a in (self._t_set, self._from, self._to))
        if self.spin_up_s == 0:
            return v1
        with np.errstate(invalid="ignore"):
            decay = np.where(np.isfinite(t_set), np.exp(-(t - t_set) / self.spin_up_s), 0.0)
        return v1 + (v0 - v1) * decay

    def set_speed(self, t_s: float, speed_m_s: float) -> None:
        now = float(self.speeds_m_s(np.array([t_s]))[0])
        self._t_set.append(t_s)
        self._from.append(now)
        self._to.append(float(speed_m_s))

    def velocity_enu_m_s(self, t_s: float) -> np.ndarray:
        return self.velocities_enu_m_s(np.array([t_s]))[0]

    def velocity_xyz(self, t_s: float) -> tuple[float, float, float]:
        x, y, z = self.velocity_enu_m_s(t_s).tolist()
        return (x, y, z)

    def velocities_enu_m_s(self, t_s: np.ndarray) -> np.ndarray:
        out = np.zeros((len(t_s), 3))
        out[:, 0] = self.speeds_m_s(t_s)
        return out


class TunnelStand:
    """The MAST on a turntable in the tunnel, as ``sim.daq.SimDaq`` sees a vehicle: still, its yaw the
    turntable's. ``set(speed, angle)`` is the scripted turntable: the flow then moves toward ``angle``
    (deg) in the MAST frame, as the tunnel CSV's ``angle_deg`` says, at ``speed`` once spun up."""

    name = "tunnel"

    def __init__(self, clock: Clock, spin_up_s: float = 0.3) -> None:
        self.clock = clock
        self.wind = TunnelFlow(spin_up_s)
        self._yaw_rad = 0.0

    def set(self, speed_m_s: float, angle_deg: float) -> None:
        if not (math.isfinite(speed_m_s) and speed_m_s >= 0 and math.isfinite(angle_deg)):
            raise ValueError(f"TunnelStand.set: speed >= 0 and a finite angle, got {speed_m_s}, {angle_deg}")
        self.wind.set_speed(self.clock.now(), speed_m_s)
        # flow along world +x seen from a body turned by yaw psi moves toward -psi in the body frame
        self._yaw_rad = -math.radians(angle_deg)

    def sync(self) -> VehicleState:
        h = 0.5 * self._yaw_rad
        return VehicleState(
            t_s=self.clock.now(),
            pos_enu_m=np.zeros(3),
            vel_enu_m_s=np.zeros(3),
            quat_enu_flu=np.array([math.cos(h), 0.0, 0.0, math.sin(h)]),
            rate_flu_rad_s=np.zeros(3),
        )
