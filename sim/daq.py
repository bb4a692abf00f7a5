"""``SimDaq``: the MAST's voltages in simulation, sampled at 1 kHz in lockstep with the vehicle.

Each ``read_new()`` catches the simulator up to the clock and produces the samples in (last, now]:
the vehicle's velocity and body rates are interpolated between the states at the two ends (they are
smooth over 25 ms), the attitude is the end state's, the wind is evaluated at each sample instant from
the simulator's wind profile, and the synthetic MAST (``sim.mast``) turns the air velocity relative to
the sensor into voltages. The sensor stands ``mast_height_m`` above the centre of mass, so body rotation adds
``-omega x r`` to the air it feels. The block also carries the true per-sample wind and relative air,
for ``--wind-source truth`` and for judging the estimate. The relative air and the voltages run in the
simulator's C kernel where it is built (``sim.sim_kernel``; numpy is the reference).
"""

from __future__ import annotations

from types import TracebackType
from typing import Self

import numpy as np

from flowdrone_app.backends.daq import N_CHANNELS, DaqBlock, samples_between
from flowdrone_app.core.types import VehicleState
from sim import sim_kernel
from sim.backend import SimVehicle
from sim.mast import SyntheticMast


class SimDaq:
    name = "sim"

    def __init__(
        self,
        vehicle: SimVehicle,
        rng: np.random.Generator,
        serial: int = 1,
        mast_height_m: float = 0.15,
        kernel: bool = True,
    ) -> None:
        """``kernel`` False: numpy even where the C kernel is built (the reference)."""
        self.vehicle = vehicle
        self._kernel = sim_kernel.module() if kernel else None
        self.mast = SyntheticMast.unit(rng, serial=serial, kernel=kernel)
        self.mast_offset_flu_m = np.array([0.0, 0.0, mast_height_m])
        self._prev: VehicleState | None = None
        self._seq = 0

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        return None

    def start(self) -> None:
        self._prev = None

    async def read_new(self) -> DaqBlock:
        return self.read_new_now()

    def read_new_now(self) -> DaqBlock:
        """:meth:`read_new` for a synchronous caller (the PX4 simulator bridge's lockstep loop)."""
        now = self.vehicle.sync()
        prev = self._prev if self._prev is not None else now
        t = samples_between(prev.t_s, now.t_s) if self._prev is not None else np.array([now.t_s])
        self._prev = now
        seq = self._seq
        self._seq += 1
        if len(t) == 0:
            return DaqBlock(seq=seq, t_s=t, volts=np.zeros((0, N_CHANNELS)))
        wind = self.vehicle.wind.velocities_enu_m_s(t)
        air_body = self._relative_air(prev, now, t, wind)
        volts = self.mast.sample(air_body)
        return DaqBlock(seq=seq, t_s=t, volts=volts, truth_air_rel_flu_m_s=air_body, truth_wind_enu_m_s=wind)

    def _relative_air(
        self, prev: VehicleState, now: VehicleState, t: np.ndarray, wind: np.ndarray
    ) -> np.ndarray:
        """The air relative to the MAST (n, 3), body FLU, at the sample instants ``t``.

        The vehicle's velocity and body rate are interpolated between the two states; the attitude is
        held at the tick's end: it turns by well under a degree in 25 ms of hover or gust, while the
        velocity and the wind, which set the flow, are taken at every sample. The sensor's height adds
        ``- omega x (0, 0, h) = (-wy h, wx h, 0)``."""
        span = now.t_s - prev.t_s
        h = float(self.mast_offset_flu_m[2])
        if self._kernel is not None:
            air_body = np.empty((len(t), 3))
            self._kernel.relative_air(
                air_body,
                t,
                prev.t_s,
                span,
                prev.vel_enu_m_s.tolist(),
                now.vel_enu_m_s.tolist(),
                prev.rate_flu_rad_s.tolist(),
                now.rate_flu_rad_s.tolist(),
                now.kinematics.rot_rows,
                np.ascontiguousarray(wind, dtype=float),
                h,
            )
            return air_body
        f = ((t - prev.t_s) / span)[:, None] if span > 0 else np.ones((len(t), 1))
        vel = prev.vel_enu_m_s + f * (now.vel_enu_m_s - prev.vel_enu_m_s)
        rate = prev.rate_flu_rad_s + f * (now.rate_flu_rad_s - prev.rate_flu_rad_s)
        air_body = (wind - vel) @ now.kinematics.rotmat  # R^T (w - v), row by row
        air_body[:, 0] -= rate[:, 1] * h
        air_body[:, 1] += rate[:, 0] * h
        return air_body
