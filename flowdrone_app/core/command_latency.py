"""How late the vehicle flies the rates it is sent: the command link's latency, measured in the loop.

A late uplink (setpoints reaching the rate loop 0.3 s after they were sent: a congested radio, a busy
companion computer) turns a controller that leans on fast feedback, the learned residuals and the
feedforward, into an oscillator. Nothing in MAVLink reports the uplink's delay (telemetry's age is the
downlink's), but its effect is in every tick the app already has: the body rates the vehicle measures
follow the body rates it was commanded, ``latency`` later. This estimator lines the two up: over the
last ``window_s`` of ticks, for every lag up to ``max_lag_s``, the mean squared difference between the
measured roll and pitch rates and the commanded ones that many ticks earlier; the best lag is the
latency. PX4's rate loop (and the simulator's) follows a rate command within a tick or two, so a normal
link reads 0-2 ticks (0-50 ms) whatever the backend: the lockstep simulator, the MAVLink sim vehicle,
PX4 SITL or a real vehicle.

Two answers besides the lag: ``None`` while the commands carry too little to line up (a quiet hover: a
late link then does no harm either), and ``not_followed`` when no lag explains the measured rates at all
(less than half of the commands' variance: the setpoints are not arriving, or something else flies).
Pure: values in, values out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


SMOOTH_TICKS = 4  # the moving average both records go through (0.1 s at 40 Hz)


def _smooth(x: np.ndarray) -> np.ndarray:
    """The moving average of SMOOTH_TICKS rows, for each column ("valid": SMOOTH_TICKS - 1 rows fewer)."""
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    return (c[SMOOTH_TICKS:] - c[:-SMOOTH_TICKS]) / SMOOTH_TICKS


@dataclass(frozen=True, slots=True)
class LatencyEstimate:
    latency_s: float  # the lag that best lines the measured rates up with the commanded ones
    explained: float  # the share of the commands' variance that lag explains (1: all of it)

    @property
    def not_followed(self) -> bool:
        return self.explained < 0.5


class CommandLatencyEstimator:
    """Feed it each tick's commanded and measured body rates (FLU, rad/s); read :meth:`estimate`."""

    def __init__(
        self,
        dt_s: float,
        *,
        window_s: float = 1.0,
        max_lag_s: float = 0.5,
        min_command_rms_rad_s: float = 0.05,
    ) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s = {dt_s!r}: must be finite and > 0")
        self.dt_s = dt_s
        self.window = max(4, round(window_s / dt_s))
        self.max_lag = max(1, round(max_lag_s / dt_s))
        self.min_var = min_command_rms_rad_s**2
        self._size = self.window + self.max_lag + SMOOTH_TICKS - 1
        # the record, cmd x, y and measured x, y per tick, written twice (at i and i + size) so that the
        # last ``size`` ticks are always one slice, oldest first: no copy per tick
        self._ring = np.zeros((2 * self._size, 4))
        self._i = 0
        self._n = 0

    def reset(self) -> None:
        self._n = 0

    def update(self, cmd_rate_flu: np.ndarray, meas_rate_flu: np.ndarray) -> None:
        cx, cy = float(cmd_rate_flu[0]), float(cmd_rate_flu[1])
        mx, my = float(meas_rate_flu[0]), float(meas_rate_flu[1])
        if not math.isfinite(cx + cy + mx + my):
            self.reset()  # a tick that cannot be judged breaks the record: start again
            return
        row = (cx, cy, mx, my)
        self._ring[self._i] = row
        self._ring[self._i + self._size] = row
        self._i = (self._i + 1) % self._size
        self._n += 1

    def estimate(self) -> LatencyEstimate | None:
        """The latency now, or None until a full record of commands that carry enough to line up."""
        w, lmax = self.window, self.max_lag
        if self._n < w + lmax + SMOOTH_TICKS:
            return None
        # both records through the same moving average (no lag between them): what a rate loop cannot
        # follow tick by tick (commands that jump as fallbacks take turns) is not taken for a delay
        smooth = _smooth(self._ring[self._i : self._i + self._size])
        cmd, meas_all = smooth[:, :2], smooth[:, 2:]
        meas = meas_all[-w:]
        cmd_var = float(np.mean((cmd - cmd.mean(axis=0)) ** 2)) * 2.0  # both axes summed
        if cmd_var < self.min_var:
            return None
        # every lag at once: windows[j] is the command record starting at j, i.e. lag lmax - j
        windows = sliding_window_view(cmd, w, axis=0)  # (lmax + 1, 2, w)
        errors = ((windows - meas.T[None]) ** 2).sum(axis=(1, 2))[::-1] / w  # by lag 0 .. lmax
        best = int(np.argmin(errors))
        return LatencyEstimate(best * self.dt_s, max(0.0, 1.0 - float(errors[best]) / cmd_var))


# a command flown this much later than sent: the link is late. In the in-process simulator a normal link
# reads 0-0.1 s; over MAVLink the measured rates come back by telemetry, and a normal link read up to
# 0.15 s (PX4 SITL at 4x speed), so the limit there is twice that
LATE_LINK_S = 0.15
LATE_LINK_MAVLINK_S = 0.3
LATE_TICKS = 4  # ticks in a row judged late before the verdict


class LateLinkJudge:
    """The command link's latency, tick by tick, and the rule on it: :meth:`observe` answers why offboard
    must end ("" while the link is on time): the commands flown ``late_s`` or more after they were
    sent, by a fit that explains at least half of them, for ``LATE_TICKS`` ticks in a row. Then Hold,
    which PX4 flies onboard, rides the late link out where no offboard controller does: measured
    (docs/RELIABILITY.md) under setpoints 0.3 s late, every controller, the PX4 baseline included, was
    ended by the envelope within 3-5 s at tilts of 60-100 deg. A fit that explains less (commands that
    jump as fallbacks take turns) judges nothing: no lag explains it, late or not."""

    def __init__(self, dt_s: float, late_s: float = LATE_LINK_S) -> None:
        self.estimator = CommandLatencyEstimator(dt_s)
        self.late_s = late_s
        self.reset()

    def reset(self) -> None:
        self.estimator.reset()
        self._late = 0
        self.max_latency_s = 0.0
        self.late_ticks = 0

    def observe(self, cmd_rate_flu: np.ndarray, meas_rate_flu: np.ndarray) -> str:
        self.estimator.update(cmd_rate_flu, meas_rate_flu)
        est = self.estimator.estimate()
        if est is None or est.not_followed:
            self._late = 0
            return ""
        self.max_latency_s = max(self.max_latency_s, est.latency_s)
        late = est.latency_s >= self.late_s
        self._late = self._late + 1 if late else 0
        self.late_ticks += late
        if self._late < LATE_TICKS:
            return ""
        return (
            f"commands flown {est.latency_s:.2f} s after they were sent (limit {self.late_s:g} s; "
            f"the lag explains {100 * est.explained:.0f} % of them)"
        )
