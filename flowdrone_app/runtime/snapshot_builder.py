"""The live telemetry's builder: :class:`SnapshotBuilder` turns what the control loop has each tick
into a :class:`~flowdrone_app.core.telemetry_snapshot.TelemetrySnapshot`.

Computation only, no I/O, never blocks: the loop calls it once a tick and publishes the snapshot into
``runtime.telemetry_hub``. It is in the runtime, not the core, because it reads a clock (the wall's by
default) for the loop's rate and jitter, and reads the runtime's bookkeeping (``runtime.flight.LoopStats``,
``runtime.sensing.SensingStats``, duck-typed). Imports numpy, the standard library and ``core`` only.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

import numpy as np

from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.running_metrics import RunningAxisMetrics
from flowdrone_app.core.telemetry_snapshot import LinkCounters, TelemetrySnapshot, Vec3, horizontal_speed_dir
from flowdrone_app.core.types import (
    SAMPLE_RATE_HZ,
    PositionSetpoint,
    RateThrustCommand,
    VehicleState,
    WindEstimate,
)

NAN = math.nan
NAN3: Vec3 = (NAN, NAN, NAN)


# --- what the builder reads of the loop's and the DAQ's bookkeeping (duck-typed) ---------------------
class LoopStatsLike(Protocol):
    """``runtime.flight.LoopStats`` fits."""

    overruns: int
    compute_us: Sequence[float]
    envelope_state: str


class DaqStatsLike(Protocol):
    """``runtime.sensing.SensingStats`` fits (and its ``link``, the link's counters, when it has one)."""

    samples: int
    invalid_ticks: int
    daq_errors: int


def _vec3(a: np.ndarray | Sequence[float] | None) -> Vec3:
    if a is None:
        return NAN3
    x, y, z = a.tolist() if isinstance(a, np.ndarray) else a
    return (float(x), float(y), float(z))


class _WindFields(NamedTuple):
    """The snapshot's view of one wind estimate."""

    valid: bool
    source: str
    reason: str
    filtered_enu_m_s: Vec3  # NaN when invalid
    raw_enu_m_s: Vec3  # NaN when there is none


class _DaqHealth(NamedTuple):
    """The DAQ's health at one tick."""

    samples_per_s: float  # over the last ``daq_window_s`` of mission time; NaN at the first tick
    invalid_ticks: int
    errors: int
    state: str  # "ok" | "degraded" | "down" | "n/a"


class SnapshotBuilder:
    """Turns what the control loop has each tick into a :class:`TelemetrySnapshot`.

    Stateful and cheap (tens of microseconds a tick): it keeps the gust-axis metrics incrementally,
    the sparkline buffers, the window of tick intervals (loop rate and jitter, measured with
    ``clock``, wall time by default) and the DAQ's sample count over the last second of mission time.
    One builder per flight (or call :meth:`reset`).
    """

    def __init__(
        self,
        *,
        mission: str,
        controller: str,
        backend: str,
        duration_s: float,
        rate_hz: float,
        gust_axis_enu: Sequence[float] = (1.0, 0.0, 0.0),
        metrics_axis: str = "x",
        history_n: int = 40,
        jitter_window_n: int = 200,
        jitter_every_n: int = 10,
        daq_window_s: float = 1.0,
        daq_rate_hz: float = SAMPLE_RATE_HZ,
        link_stale_after_s: float = 0.2,
        link_lost_after_s: float = 1.0,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if rate_hz <= 0.0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if history_n < 1 or jitter_window_n < 2 or jitter_every_n < 1:
            raise ValueError("history_n >= 1, jitter_window_n >= 2 and jitter_every_n >= 1 are required")
        self.mission = mission
        self.controller = controller
        self.backend = backend
        self.duration_s = float(duration_s)
        self.rate_hz = float(rate_hz)
        self.gust_axis_enu = tuple(float(c) for c in gust_axis_enu)
        self.metrics_axis = metrics_axis
        self.history_n = history_n
        self.jitter_window_n = jitter_window_n
        self.jitter_every_n = jitter_every_n
        self.daq_window_s = daq_window_s
        self.daq_rate_hz = daq_rate_hz
        self.link_stale_after_s = link_stale_after_s
        self.link_lost_after_s = link_lost_after_s
        self.clock = clock
        self.reset()

    def reset(self) -> None:
        self._seq = 0
        self._metrics = RunningAxisMetrics(self.gust_axis_enu)
        self._hist_speed: deque[float] = deque(maxlen=self.history_n)
        self._hist_raw: deque[float] = deque(maxlen=self.history_n)
        self._hist_err: deque[float] = deque(maxlen=self.history_n)
        self._tick_times: deque[float] = deque(maxlen=self.jitter_window_n + 1)
        self._dev_s: deque[float] = deque(maxlen=self.jitter_window_n)
        self._jitter_p99_ms = NAN
        self._daq_window: deque[tuple[float, int]] = deque()
        self._daq_last_reason = ""
        self._daq_last_reason_t_s = NAN
        self._daq_link_seen: dict[str, int] | None = None
        self._daq_link_value: LinkCounters | None = None

    # --- the per-tick parts -------------------------------------------------------------------------
    def _loop_timing(self) -> tuple[float, float]:
        """(rate Hz, jitter p99 ms) from this tick's time stamp; the percentile every few ticks."""
        now = self.clock()
        times = self._tick_times
        if times:
            self._dev_s.append(abs(now - times[-1] - 1.0 / self.rate_hz))
        times.append(now)
        rate = (len(times) - 1) / (now - times[0]) if len(times) > 1 and now > times[0] else NAN
        if self._dev_s and (self._seq % self.jitter_every_n == 0 or math.isnan(self._jitter_p99_ms)):
            devs = sorted(self._dev_s)
            self._jitter_p99_ms = devs[max(0, math.ceil(0.99 * len(devs)) - 1)] * 1e3
        return rate, self._jitter_p99_ms

    def _daq_health(self, t_s: float, daq: DaqStatsLike | None, wind: WindEstimate | None) -> _DaqHealth:
        """The DAQ's health; keeps the latest reason the sensing pipeline gave for an invalid wind
        estimate."""
        if daq is None:
            return _DaqHealth(NAN, 0, 0, "n/a")
        invalid_now = wind is None or not wind.valid
        if wind is not None and invalid_now and wind.reason:
            self._daq_last_reason, self._daq_last_reason_t_s = wind.reason, t_s
        win = self._daq_window
        win.append((t_s, daq.samples))
        while len(win) > 2 and t_s - win[1][0] >= self.daq_window_s:
            win.popleft()
        span = t_s - win[0][0]
        rate = (daq.samples - win[0][1]) / span if span > 0.0 else NAN
        if math.isfinite(rate) and rate < 0.1 * self.daq_rate_hz:
            state = "down"
        elif invalid_now or (math.isfinite(rate) and rate < 0.9 * self.daq_rate_hz):
            state = "degraded"
        else:
            state = "ok"
        return _DaqHealth(rate, int(daq.invalid_ticks), int(daq.daq_errors), state)

    def _daq_link(self, daq: DaqStatsLike | None) -> LinkCounters | None:
        """The DAQ's link counters (``SensingStats.link``), rebuilt only when they changed."""
        counters = getattr(daq, "link", None)
        if counters is None:
            return None
        if counters != self._daq_link_seen:
            self._daq_link_seen = dict(counters)
            self._daq_link_value = LinkCounters.from_mapping(counters)
        return self._daq_link_value

    def _link(self, age_s: float | None) -> tuple[float, str]:
        """The link's state from the telemetry's age: None/NaN not known, inf none ever received."""
        if age_s is None or math.isnan(age_s):
            return NAN, "n/a"
        age_s = float(age_s)
        if age_s > self.link_lost_after_s:
            return age_s, "lost"
        if age_s > self.link_stale_after_s:
            return age_s, "stale"
        return age_s, "ok"

    @staticmethod
    def _wind(wind: WindEstimate | None) -> _WindFields:
        if wind is None:
            return _WindFields(False, "none", "no wind estimate", NAN3, NAN3)
        filtered = _vec3(wind.wind_enu_m_s) if wind.valid else NAN3
        return _WindFields(wind.valid, wind.source, wind.reason, filtered, _vec3(wind.raw_wind_enu_m_s))

    @staticmethod
    def _volts(volts: np.ndarray | Sequence[float] | None) -> tuple[float, ...] | None:
        """The latest five voltages: a (5,) vector, or the last row of an (n, 5) block."""
        if volts is None:
            return None
        v = np.asarray(volts, dtype=float)
        if v.ndim == 2:
            if len(v) == 0:
                return None
            v = v[-1]
        return tuple(v.tolist())

    def update(
        self,
        t_s: float,
        phase: str,
        state: VehicleState,
        setpoint: PositionSetpoint,
        out: ControlOutput,
        command: RateThrustCommand,
        wind_est: WindEstimate | None,
        wind_true: WindEstimate | None = None,
        volts: np.ndarray | Sequence[float] | None = None,
        loop_stats: LoopStatsLike | None = None,
        link_age_s: float | None = None,
        daq_stats: DaqStatsLike | None = None,
    ) -> TelemetrySnapshot:
        """This tick's snapshot. Call once per tick, after the command was sent.

        ``volts``: the tick's DAQ block voltages ((n, 5), the last row is taken) or the latest five;
        None without a DAQ. ``daq_stats``: the sensing pipeline's counters; None without a DAQ.
        ``link_age_s``: seconds since the vehicle's latest telemetry (None: not known).
        """
        pos = _vec3(state.pos_enu_m)
        sp = _vec3(setpoint.pos_enu_m)
        err = (pos[0] - sp[0], pos[1] - sp[1], pos[2] - sp[2])
        err_norm = math.sqrt(err[0] * err[0] + err[1] * err[1] + err[2] * err[2])
        roll, pitch, yaw = state.kinematics.euler_rad
        err_axis = self._metrics.push(pos, sp)
        metrics = self._metrics.metrics()

        wind = self._wind(wind_est)
        speed, direction = horizontal_speed_dir(wind.filtered_enu_m_s)
        raw_speed, raw_dir = horizontal_speed_dir(wind.raw_enu_m_s)
        w_true = _vec3(wind_true.wind_enu_m_s) if wind_true is not None else None
        true_speed = horizontal_speed_dir(w_true)[0] if w_true is not None else NAN
        self._hist_speed.append(speed)
        self._hist_raw.append(raw_speed)
        self._hist_err.append(err_norm)

        rate, jitter = self._loop_timing()
        compute = loop_stats.compute_us[-1] if loop_stats is not None and loop_stats.compute_us else NAN
        age, link_state = self._link(link_age_s)
        daq = self._daq_health(t_s, daq_stats, wind_est)
        seq = self._seq
        self._seq += 1
        return TelemetrySnapshot(
            seq=seq,
            mission=self.mission,
            phase=phase,
            t_s=float(t_s),
            duration_s=self.duration_s,
            remaining_s=max(0.0, self.duration_s - float(t_s)),
            controller_requested=self.controller,
            controller_in_charge=out.in_charge,
            fallback_reason=out.fallback_reason,
            envelope_state=str(getattr(loop_stats, "envelope_state", "")),
            backend=self.backend,
            pos_enu_m=pos,
            setpoint_enu_m=sp,
            pos_err_enu_m=err,
            pos_err_m=err_norm,
            pos_err_axis_m=err_axis,
            vel_enu_m_s=_vec3(state.vel_enu_m_s),
            roll_deg=math.degrees(roll),
            pitch_deg=math.degrees(pitch),
            yaw_deg=math.degrees(yaw),
            cmd_rate_flu_rad_s=_vec3(command.rate_flu_rad_s),
            cmd_thrust_n=float(command.thrust_n),
            wind_valid=wind.valid,
            wind_source=wind.source,
            wind_reason=wind.reason,
            wind_enu_m_s=wind.filtered_enu_m_s,
            wind_raw_enu_m_s=wind.raw_enu_m_s,
            wind_speed_m_s=speed,
            wind_dir_deg=direction,
            wind_raw_speed_m_s=raw_speed,
            wind_raw_dir_deg=raw_dir,
            wind_true_enu_m_s=w_true,
            wind_true_speed_m_s=true_speed,
            hotwire_v=self._volts(volts),
            loop_rate_hz=rate,
            loop_nominal_hz=self.rate_hz,
            loop_jitter_p99_ms=jitter,
            loop_overruns=int(loop_stats.overruns) if loop_stats is not None else 0,
            loop_compute_us=float(compute),
            link_age_s=age,
            link_state=link_state,
            daq_present=daq_stats is not None,
            daq_samples_per_s=daq.samples_per_s,
            daq_invalid_ticks=daq.invalid_ticks,
            daq_errors=daq.errors,
            daq_last_reason=self._daq_last_reason,
            daq_last_reason_t_s=self._daq_last_reason_t_s,
            daq_state=daq.state,
            metrics_axis=self.metrics_axis,
            metrics_ticks=self._metrics.ticks,
            metrics_max_error_m=metrics.max_error_m,
            metrics_mse_m2=metrics.mse_m2,
            metrics_range_m=metrics.range_m,
            hist_wind_speed_m_s=tuple(self._hist_speed),
            hist_wind_raw_speed_m_s=tuple(self._hist_raw),
            hist_pos_err_m=tuple(self._hist_err),
            daq_link=self._daq_link(daq_stats),
        )
