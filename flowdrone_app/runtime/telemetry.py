"""Live telemetry: one snapshot per control tick, built cheaply and fanned out to the observers.

The control loop hands what it has each tick to a :class:`SnapshotBuilder`, which returns a
:class:`TelemetrySnapshot` (plain Python values only: floats, ints, bools, strings, tuples; NaN or
None where a value is missing) and publishes it into a :class:`TelemetryHub`. The observers (the
terminal dashboard, the web server) read ``hub.latest`` or iterate over ``hub.subscribe()``.

Nothing here does I/O or may stop the flight: :meth:`TelemetryHub.publish` is synchronous, O(1) per
subscriber, never blocks and never raises; a slow subscriber loses its oldest snapshots (counted in
``Subscription.dropped``), never the loop's time. The hub lives on the event loop's thread: publish
from the control-loop coroutine, not from another thread.

Frames and units are the project's: world ENU (x East, y North, z Up), body FLU; wind directions are
the direction the wind blows *toward*, in degrees from +X (East) counter-clockwise, in [0, 360).
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from types import TracebackType
from typing import Any, Protocol

import numpy as np

from flowdrone_app.backends.daq import SAMPLE_RATE_HZ
from flowdrone_app.core.controllers import ControlOutput
from flowdrone_app.core.types import PositionSetpoint, RateThrustCommand, VehicleState, WindEstimate

SCHEMA_VERSION = 2  # 2: envelope_state
"""Version of :class:`TelemetrySnapshot`'s fields; bump it when a field is renamed or removed."""

NAN = math.nan
NAN3: tuple[float, float, float] = (NAN, NAN, NAN)
CALM_SPEED_M_S = 0.1
"""Below this horizontal speed a wind direction means nothing: it is reported as NaN."""

Vec3 = tuple[float, float, float]


def horizontal_speed_dir(v: Sequence[float]) -> tuple[float, float]:
    """Horizontal speed (m/s) and direction (deg from +X, counter-clockwise, [0, 360)) of an ENU vector.

    NaN components give (NaN, NaN); a speed under :data:`CALM_SPEED_M_S` gives a NaN direction.
    """
    x, y = float(v[0]), float(v[1])
    speed = math.hypot(x, y)
    if not math.isfinite(speed):
        return NAN, NAN
    if speed < CALM_SPEED_M_S:
        return speed, NAN
    return speed, math.degrees(math.atan2(y, x)) % 360.0


def _json_value(v: Any) -> Any:
    """``v`` with every non-finite float replaced by None (strict JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, tuple):
        return [_json_value(x) for x in v]
    return v


@dataclass(frozen=True, slots=True)
class TelemetrySnapshot:
    """What the observers see of one control tick. Plain values; NaN (or None) means "not known"."""

    # --- the flight -------------------------------------------------------------------------------
    seq: int  # tick number, from 0
    mission: str
    phase: str  # "calm" | "gust" | "landing" | ...
    t_s: float  # mission time
    duration_s: float
    remaining_s: float  # the countdown
    controller_requested: str
    controller_in_charge: str
    fallback_reason: str  # "" when the requested controller is in charge
    envelope_state: str  # "" inside (never left); "OUTSIDE: ...", "ENDED: ...", "left at t = ... s: ..."
    backend: str
    # --- the vehicle ------------------------------------------------------------------------------
    pos_enu_m: Vec3
    setpoint_enu_m: Vec3
    pos_err_enu_m: Vec3  # position - setpoint
    pos_err_m: float  # its norm
    pos_err_axis_m: float  # signed, along the gust axis (the axis of the metrics)
    vel_enu_m_s: Vec3
    roll_deg: float
    pitch_deg: float
    yaw_deg: float  # from East, counter-clockwise
    cmd_rate_flu_rad_s: Vec3  # what was sent, after the safety limits
    cmd_thrust_n: float
    # --- the wind ---------------------------------------------------------------------------------
    wind_valid: bool
    wind_source: str  # "truth" | "sensor" | "sensor-physical" | "none"
    wind_reason: str  # why the estimate is invalid ("" when valid)
    wind_enu_m_s: Vec3  # filtered (rolling max); NaN when invalid
    wind_raw_enu_m_s: Vec3  # latest unfiltered sample; NaN when there is none
    wind_speed_m_s: float  # horizontal, filtered
    wind_dir_deg: float  # toward, from +X CCW
    wind_raw_speed_m_s: float
    wind_raw_dir_deg: float
    wind_true_enu_m_s: Vec3 | None  # the simulator's ground truth; None on a real vehicle
    wind_true_speed_m_s: float
    hotwire_v: tuple[float, ...] | None  # the five latest MAST voltages; None without a DAQ
    # --- health -----------------------------------------------------------------------------------
    loop_rate_hz: float  # measured over the recent window
    loop_nominal_hz: float
    loop_jitter_p99_ms: float  # p99 of |tick interval - nominal period| over the recent window
    loop_overruns: int
    loop_compute_us: float  # the last tick's compute time
    link_age_s: float  # age of the latest vehicle telemetry; NaN when not known
    link_state: str  # "ok" | "stale" | "lost" | "n/a"
    daq_present: bool
    daq_samples_per_s: float
    daq_invalid_ticks: int
    daq_errors: int
    daq_last_reason: str  # the latest reason a tick's wind was invalid ("" if none yet)
    daq_last_reason_t_s: float
    daq_state: str  # "ok" | "degraded" | "down" | "n/a"
    # --- the paper's metrics so far, along the gust axis (core.metrics.axis_metrics) ----------------
    metrics_axis: str
    metrics_ticks: int
    metrics_max_error_m: float
    metrics_mse_m2: float
    metrics_range_m: float
    # --- recent history, oldest first, one value per tick (sparklines) ------------------------------
    hist_wind_speed_m_s: tuple[float, ...]
    hist_wind_raw_speed_m_s: tuple[float, ...]
    hist_pos_err_m: tuple[float, ...]
    schema_version: int = SCHEMA_VERSION
    _json: dict[bool, str] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )  # to_json()'s cache

    def as_dict(self, history: bool = True) -> dict[str, Any]:
        """The snapshot as strict-JSON-ready values: tuples become lists, NaN becomes None.

        ``history=False`` leaves out the ``hist_*`` sparkline buffers (a streaming client keeps its own).
        """
        names = _FIELD_NAMES if history else _FIELD_NAMES_NO_HISTORY
        return {name: _json_value(getattr(self, name)) for name in names}

    def to_json(self, history: bool = True) -> str:
        """``json.dumps(as_dict(history))``, encoded once per snapshot and variant (every subscriber
        sends the same text)."""
        text = self._json.get(history)
        if text is None:
            text = json.dumps(self.as_dict(history), allow_nan=False, separators=(",", ":"))
            self._json[history] = text
        return text


_FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(TelemetrySnapshot) if not f.name.startswith("_"))
_FIELD_NAMES_NO_HISTORY = tuple(n for n in _FIELD_NAMES if not n.startswith("hist_"))
SNAPSHOT_FIELDS = _FIELD_NAMES
"""The keys of :meth:`TelemetrySnapshot.as_dict`."""


# --- what the builder reads of the loop's and the DAQ's bookkeeping (duck-typed) ---------------------
class LoopStatsLike(Protocol):
    """``runtime.flight.LoopStats`` fits."""

    overruns: int
    compute_us: Sequence[float]
    envelope_state: str


class DaqStatsLike(Protocol):
    """``runtime.sensing.SensingStats`` fits."""

    samples: int
    invalid_ticks: int
    daq_errors: int


def _vec3(a: np.ndarray | Sequence[float] | None) -> Vec3:
    if a is None:
        return NAN3
    x, y, z = a.tolist() if isinstance(a, np.ndarray) else a
    return (float(x), float(y), float(z))


class _AxisMetricsAccumulator:
    """``core.metrics.axis_metrics`` kept incrementally: O(1) per tick."""

    __slots__ = ("_axis", "_max_abs", "_max_along", "_min_along", "_n", "_sum_sq")

    def __init__(self, axis_enu: Sequence[float]) -> None:
        ax = [float(c) for c in axis_enu]
        n = math.sqrt(sum(c * c for c in ax))
        if not (math.isfinite(n) and n > 0.0):
            raise ValueError(f"gust axis must be a non-zero finite vector, got {axis_enu!r}")
        self._axis = [c / n for c in ax]
        self._n = 0
        self._sum_sq = 0.0
        self._max_abs = 0.0
        self._min_along = math.inf
        self._max_along = -math.inf

    def push(self, pos: Vec3, sp: Vec3) -> float:
        """Add one tick; its signed error along the axis (NaN, and not counted, when not finite)."""
        a = self._axis
        along = pos[0] * a[0] + pos[1] * a[1] + pos[2] * a[2]
        err = along - (sp[0] * a[0] + sp[1] * a[1] + sp[2] * a[2])
        if not math.isfinite(err):
            return NAN  # a non-finite state is not part of the trajectory
        self._n += 1
        self._sum_sq += err * err
        self._max_abs = max(self._max_abs, abs(err))
        self._min_along = min(self._min_along, along)
        self._max_along = max(self._max_along, along)
        return err

    def values(self) -> tuple[int, float, float, float]:
        """(ticks, max error m, MSE m^2, range m); NaN before the first tick."""
        if self._n == 0:
            return 0, NAN, NAN, NAN
        return self._n, self._max_abs, self._sum_sq / self._n, self._max_along - self._min_along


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
        self._metrics = _AxisMetricsAccumulator(self.gust_axis_enu)
        self._hist_speed: deque[float] = deque(maxlen=self.history_n)
        self._hist_raw: deque[float] = deque(maxlen=self.history_n)
        self._hist_err: deque[float] = deque(maxlen=self.history_n)
        self._tick_times: deque[float] = deque(maxlen=self.jitter_window_n + 1)
        self._dev_s: deque[float] = deque(maxlen=self.jitter_window_n)
        self._jitter_p99_ms = NAN
        self._daq_window: deque[tuple[float, int]] = deque()
        self._daq_last_reason = ""
        self._daq_last_reason_t_s = NAN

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

    def _daq_health(
        self, t_s: float, daq: DaqStatsLike | None, wind: WindEstimate | None
    ) -> tuple[float, int, int, str]:
        """(samples/s over the last ``daq_window_s`` of mission time, invalid ticks, DAQ errors, state);
        keeps the latest reason the sensing pipeline gave for an invalid wind estimate."""
        if daq is None:
            return NAN, 0, 0, "n/a"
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
        return rate, int(daq.invalid_ticks), int(daq.daq_errors), state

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
    def _wind(wind: WindEstimate | None) -> tuple[bool, str, str, Vec3, Vec3]:
        if wind is None:
            return False, "none", "no wind estimate", NAN3, NAN3
        filtered = _vec3(wind.wind_enu_m_s) if wind.valid else NAN3
        return wind.valid, wind.source, wind.reason, filtered, _vec3(wind.raw_wind_enu_m_s)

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
        n_metrics, max_err, mse, rng = self._metrics.values()

        valid, source, reason, w_f, w_raw = self._wind(wind_est)
        speed, direction = horizontal_speed_dir(w_f)
        raw_speed, raw_dir = horizontal_speed_dir(w_raw)
        w_true = _vec3(wind_true.wind_enu_m_s) if wind_true is not None else None
        true_speed = horizontal_speed_dir(w_true)[0] if w_true is not None else NAN
        self._hist_speed.append(speed)
        self._hist_raw.append(raw_speed)
        self._hist_err.append(err_norm)

        rate, jitter = self._loop_timing()
        compute = loop_stats.compute_us[-1] if loop_stats is not None and loop_stats.compute_us else NAN
        age, link_state = self._link(link_age_s)
        daq_rate, daq_invalid, daq_errors, daq_state = self._daq_health(t_s, daq_stats, wind_est)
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
            wind_valid=valid,
            wind_source=source,
            wind_reason=reason,
            wind_enu_m_s=w_f,
            wind_raw_enu_m_s=w_raw,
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
            daq_samples_per_s=daq_rate,
            daq_invalid_ticks=daq_invalid,
            daq_errors=daq_errors,
            daq_last_reason=self._daq_last_reason,
            daq_last_reason_t_s=self._daq_last_reason_t_s,
            daq_state=daq_state,
            metrics_axis=self.metrics_axis,
            metrics_ticks=n_metrics,
            metrics_max_error_m=max_err,
            metrics_mse_m2=mse,
            metrics_range_m=rng,
            hist_wind_speed_m_s=tuple(self._hist_speed),
            hist_wind_raw_speed_m_s=tuple(self._hist_raw),
            hist_pos_err_m=tuple(self._hist_err),
        )


# --- the hub --------------------------------------------------------------------------------------
class Subscription:
    """One observer's view of the hub: an async iterator over the snapshots published since it began.

    Its buffer holds ``maxsize`` snapshots; when the observer lags, the oldest are dropped (counted in
    :attr:`dropped`, or in :attr:`skipped` for a ``conflate`` subscription, one that only ever wants
    the newest). Iteration ends when the hub is closed (after the buffered ones) or this
    subscription is closed. Use as ``async with hub.subscribe() as sub: async for snap in sub: ...``;
    leaving the block (also by cancellation) unsubscribes.
    """

    def __init__(self, hub: TelemetryHub, maxsize: int, conflate: bool = False) -> None:
        if maxsize < 1:
            raise ValueError(f"subscription maxsize must be >= 1, got {maxsize}")
        self._hub = hub
        self._buf: deque[TelemetrySnapshot] = deque(maxlen=maxsize)
        self._waiter: asyncio.Future[None] | None = None
        self._closed = False
        self.conflate = conflate
        self.dropped = 0  # lost because this observer lagged
        self.skipped = 0  # passed over on purpose (get_latest(), or overwritten when conflating)
        self.received = 0

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def pending(self) -> int:
        return len(self._buf)

    def _push(self, snap: TelemetrySnapshot) -> None:
        if len(self._buf) == self._buf.maxlen:
            if self.conflate:
                self.skipped += 1
            else:
                self.dropped += 1
        self._buf.append(snap)
        self._wake()

    def _wake(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    async def _wait(self) -> None:
        while not self._buf:
            if self._closed or self._hub.closed:
                raise StopAsyncIteration
            self._waiter = asyncio.get_running_loop().create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None

    async def get(self) -> TelemetrySnapshot:
        """The next snapshot (waits for one); StopAsyncIteration once the hub or this is closed."""
        await self._wait()
        self.received += 1
        return self._buf.popleft()

    async def get_latest(self) -> TelemetrySnapshot:
        """The newest snapshot (waits for one), passing over any older ones still buffered."""
        await self._wait()
        self.skipped += len(self._buf) - 1
        snap = self._buf[-1]
        self._buf.clear()
        self.received += 1
        return snap

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> TelemetrySnapshot:
        return await self.get()

    def close(self) -> None:
        """Unsubscribe (idempotent); a pending ``get()`` ends with StopAsyncIteration."""
        if self._closed:
            return
        self._closed = True
        self._hub._remove(self)
        self._buf.clear()
        self._wake()

    async def __aenter__(self) -> Subscription:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class TelemetryHub:
    """The latest snapshot and a fan-out to subscribers. See the module docstring for the rules."""

    def __init__(self, queue_size: int = 8) -> None:
        self.queue_size = queue_size
        self._latest: TelemetrySnapshot | None = None
        self._latest_wall_s = NAN
        self._subs: list[Subscription] = []
        self._closed = False
        self.published = 0
        self.publish_errors = 0
        self.dropped_closed = 0  # drops of subscribers that have since gone

    @property
    def latest(self) -> TelemetrySnapshot | None:
        return self._latest

    @property
    def latest_age_s(self) -> float:
        """Wall seconds since the latest snapshot was published (NaN before the first)."""
        return time.monotonic() - self._latest_wall_s

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)

    @property
    def dropped(self) -> int:
        """Snapshots lost by lagging subscribers, current and gone."""
        return self.dropped_closed + sum(s.dropped for s in self._subs)

    def publish(self, snapshot: TelemetrySnapshot) -> None:
        """Make ``snapshot`` the latest and hand it to every subscriber. Never blocks, never raises."""
        try:
            self._latest = snapshot
            self._latest_wall_s = time.monotonic()
            self.published += 1
            for sub in self._subs:
                sub._push(snapshot)
        except Exception:  # an observer's problem must never reach the control loop
            self.publish_errors += 1

    def subscribe(
        self, maxsize: int | None = None, *, conflate: bool = False, with_latest: bool = False
    ) -> Subscription:
        """A new subscription (registered at once) with a buffer of ``maxsize`` (default ``queue_size``).

        ``conflate``: the observer only wants the newest snapshot; overwritten ones are not drops.
        ``with_latest``: start with the latest snapshot already published, if any.
        """
        sub = Subscription(self, maxsize or self.queue_size, conflate)
        if self._closed:
            sub._closed = True
            return sub
        self._subs.append(sub)
        if with_latest and self._latest is not None:
            sub._push(self._latest)
        return sub

    def _remove(self, sub: Subscription) -> None:
        try:
            self._subs.remove(sub)
        except ValueError:
            return
        self.dropped_closed += sub.dropped

    def close(self) -> None:
        """The flight is over: subscribers get what is buffered, then their iteration ends."""
        self._closed = True
        for sub in self._subs:
            sub._wake()
