"""The policy monitor: a learned residual that behaves as no flying policy does is handed back.

The flight envelope (``core.envelope``) judges where the vehicle is; this judges what the policy asks for,
so that a broken, corrupted or hostile policy is caught before the vehicle has gone far, whatever the
envelope's limits are set to. Each tick the policy is in charge it is fed the squashed action (the
residual over its scale, each output in [-1, 1]: roll, pitch and yaw rate, thrust) and the tick's length;
it answers why the policy must be handed back ("" while it may fly). Two rules, on sliding windows of
time, with what the shipped policies did in 160 normal flights each (learning_pays: 16 conditions, up to
9 m/s gusts, 1 m/s turbulence, 30 % model mismatch; docs/RELIABILITY.md):

* **pinned** (``FDE_SAT``): every output held one way, its mean over the last 0.75 s at or above 0.85 of
  its limit in size. The wind-unaware policy (the paper's, over PX4 clipped to 0.1 rad/s) came to 0.79 at
  most, the wind-aware to 0.2: they hold one or two outputs hard at a time, never all four. (A single
  output held is no sign: the wind-unaware holds its pitch at 0.99 of its limit for a whole second in a
  third of its gusts; a policy that holds one output and flies away is the flight envelope's.)
* **chattering** (``FDE_CHATTER``): the rate outputs' mean tick-to-tick change over the last 0.5 s at or
  above 0.4 of the limit per tick (mean of the three). The shipped policies' largest: 0.10; a policy
  flipping +-0.28 rad/s every tick (20 Hz) gives 1.9.

(The residual controller adds one rule of its own: every output beyond 0.95 of its limit for two ticks.)
A window judges only once it is full of ticks the policy flew (a tick flown by a fallback starts it
again), so each rule trips within its window (0.75 s, 0.5 s) of the misbehaviour's start. Pure: values
in, a verdict out.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

SAT_WINDOW_S = 0.75
CHATTER_WINDOW_S = 0.5


@dataclass(frozen=True, slots=True)
class MonitorLimits:
    sat: float = 0.85  # FDE_SAT
    chatter: float = 0.4  # FDE_CHATTER


class PolicyMonitor:
    def __init__(self, limits: MonitorLimits | None = None) -> None:
        self.limits = limits or MonitorLimits()
        self.reset()

    def reset(self) -> None:
        # (dt, a, mean |delta a| of the rates since the previous tick: NaN on the window's first tick)
        self._ticks: deque[tuple[float, np.ndarray, float]] = deque()
        self._span_s = 0.0
        self._last: np.ndarray | None = None

    def interrupted(self) -> None:
        """A tick the policy did not fly: its windows start again."""
        self.reset()

    def observe(self, squashed: np.ndarray, dt_s: float) -> str:
        a = np.asarray(squashed, dtype=float).reshape(4)
        if not (math.isfinite(dt_s) and dt_s > 0.0) or not np.all(np.isfinite(a)):
            return ""  # non-finite actions are the controller's own check; a bad dt judges nothing
        change = 0.0 if self._last is None else float(np.abs(a[:3] - self._last[:3]).mean())
        first = self._last is None
        self._last = a
        self._ticks.append((dt_s, a, change if not first else math.nan))
        self._span_s += dt_s
        longest = max(SAT_WINDOW_S, CHATTER_WINDOW_S)
        while self._ticks and self._span_s - self._ticks[0][0] >= longest - 1e-9:
            self._span_s -= self._ticks.popleft()[0]
        return self._verdict()

    def _window(self, seconds: float) -> list[tuple[float, np.ndarray, float]] | None:
        """The newest ticks covering ``seconds`` (None until that much has been flown)."""
        out, span = [], 0.0
        for tick in reversed(self._ticks):
            out.append(tick)
            span += tick[0]
            if span >= seconds - 1e-9:
                return out
        return None

    def _verdict(self) -> str:
        lim = self.limits
        sat = self._window(SAT_WINDOW_S)
        if sat is not None:
            held = np.abs(np.mean([t[1] for t in sat], axis=0))
            if float(held.min()) >= lim.sat:
                return (
                    f"FDE_SAT: every output held near its limit for {SAT_WINDOW_S:g} s (mean "
                    f"{', '.join(f'{x:.2f}' for x in held)} of the limits; rule {lim.sat:g})"
                )
        chat = self._window(CHATTER_WINDOW_S)
        if chat is not None:
            changes = [t[2] for t in chat if not math.isnan(t[2])]
            if len(changes) == len(chat):
                mean_change = float(np.mean(changes))
                if mean_change >= lim.chatter:
                    return (
                        f"FDE_CHATTER: rate outputs changing {mean_change:.2f} of their limit per tick for "
                        f"{CHATTER_WINDOW_S:g} s (rule {lim.chatter:g})"
                    )
        return ""
