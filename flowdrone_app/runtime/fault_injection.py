"""Injects the faults of ``core.faults`` into a flight: wrappers around the DAQ, the policy and the wind
estimate, driven by mission time. Nothing here decides what to do about a fault: detection and fallback
are the flight code's own (the estimator's checks, the controllers' fallbacks, the flight envelope); a
drill shows whether they are enough.

The control loop sets :attr:`FaultInjector.t_s` at each tick; the DAQ wrapper uses each sample's own
time for channel faults. Every injected effect is counted (:meth:`FaultInjector.summary`), so a flight's
result says what the drill did.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from types import TracebackType
from typing import Any, Self

import numpy as np

from flowdrone_app.backends.daq import N_CHANNELS, SAMPLE_RATE_HZ, DaqBlock, DaqSource
from flowdrone_app.core.faults import Fault, faults_for
from flowdrone_app.core.types import WindEstimate

WRONG_OFFSET_V = 0.3
SLOW_TIME_CONSTANT_S = 0.2
SLOW_ALPHA = 1.0 - math.exp(-1.0 / (SAMPLE_RATE_HZ * SLOW_TIME_CONSTANT_S))  # per-sample low-pass step
DELAY_S = 0.1
INTERMITTENT_BURST_S = 0.05
GARBAGE_RANGE_V = (0.0, 5.0)
POLICY_SLOW_S = 0.030
ESTIMATOR_GARBAGE_M_S = 1e3
ESTIMATOR_WRONG_M_S = 3.0


class FaultInjector:
    """The faults of one flight and the mission time they are measured against."""

    def __init__(
        self, faults: tuple[Fault, ...], rng: np.random.Generator, gust_axis_enu: np.ndarray
    ) -> None:
        self.faults = faults
        self.rng = rng
        self.gust_axis_enu = np.asarray(gust_axis_enu, dtype=float)
        self.t_s = 0.0
        self.counts: dict[str, int] = {f.text: 0 for f in faults}
        self.first_active_t_s: dict[str, float] = {}
        self._last_wind: WindEstimate | None = None  # the estimate before an estimator fault (stuck)

    def active(self, *targets: str) -> list[Fault]:
        out = [f for f in faults_for(self.faults, *targets) if f.active(self.t_s)]
        for f in out:
            self.first_active_t_s.setdefault(f.text, round(self.t_s, 3))
        return out

    def note(self, fault: Fault, n: int = 1) -> None:
        self.counts[fault.text] += n

    def acted_elsewhere(self, fault: Fault, first_t_s: float | None, n: int) -> None:
        """What a fault did outside the injector's wrappers (the loop's stall, the simulated vehicle's
        link): its first time and its effects, for the summary."""
        if first_t_s is not None:
            self.first_active_t_s.setdefault(fault.text, round(first_t_s, 3))
        self.counts[fault.text] += n

    def summary(self) -> list[dict[str, Any]]:
        return [
            {
                "fault": f.text,
                "target": f.target,
                "type": f.kind,
                "at_s": f.at_s,
                "for_s": f.for_s,
                "first_active_t_s": self.first_active_t_s.get(f.text),
                "effects": self.counts[f.text],
            }
            for f in self.faults
        ]

    # --- the wind estimate ------------------------------------------------------------------------
    def wind(self, est: WindEstimate) -> WindEstimate:
        """The estimator's output as the faults make it (``estimator:*``)."""
        faults = self.active("estimator")
        if not faults:
            self._last_wind = est
            return est
        f = faults[0]
        self.note(f)
        if f.kind == "off":
            return dataclasses.replace(est, valid=False, reason="estimator off (injected fault)")
        if f.kind == "stuck":
            held = self._last_wind or est
            return dataclasses.replace(held, t_s=est.t_s)
        offset = (
            np.full(3, ESTIMATOR_GARBAGE_M_S)
            if f.kind == "garbage"
            else -ESTIMATOR_WRONG_M_S * self.gust_axis_enu
        )
        hist = est.history_enu_m_s
        return dataclasses.replace(
            est,
            wind_enu_m_s=est.wind_enu_m_s + offset,
            history_enu_m_s=None if hist is None else hist + offset,
        )


class FaultyDaq:
    """A DAQ source whose blocks pass through the ``mast*`` and ``daq:*`` faults."""

    def __init__(self, inner: DaqSource, injector: FaultInjector) -> None:
        self.inner = inner
        self.name = inner.name
        self.injector = injector
        self._channel_faults = faults_for(injector.faults, "mast")
        self._block_faults = faults_for(injector.faults, "daq")
        self._held = np.full(N_CHANNELS, np.nan)  # each channel's last sample before a fault (stuck)
        self._slow = np.full(N_CHANNELS, np.nan)  # the low-pass state (slow)
        self._history: deque[np.ndarray] = deque(maxlen=round(DELAY_S * SAMPLE_RATE_HZ) + 1)
        self._late: deque[DaqBlock] = deque()
        self._ticks = 0

    async def __aenter__(self) -> Self:
        await self.inner.__aenter__()
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.inner.__aexit__(exc_type, exc, tb)

    def start(self) -> None:
        self.inner.start()

    def __getattr__(self, name: str) -> Any:  # the inner source's own counters (a UDP link's, say)
        return getattr(self.inner, name)

    async def read_new(self) -> DaqBlock:
        block = await self.inner.read_new()
        if self._channel_faults and block.n:
            block = dataclasses.replace(block, volts=self._channels(block))
        return self._blocks(block)

    def _channels(self, block: DaqBlock) -> np.ndarray:
        raw = np.array(block.volts, dtype=float)
        out = raw.copy()
        for i in range(block.n):
            t = float(block.t_s[i])
            self._history.append(raw[i])
            faulted = [f for f in self._channel_faults if f.active(t)]
            for f in faulted:
                self.injector.first_active_t_s.setdefault(f.text, round(t, 3))
                self.injector.note(f)
                for c in range(N_CHANNELS) if f.channel is None else (f.channel,):
                    out[i, c] = self._sample(f, t, c, float(raw[i, c]))
            for c in range(N_CHANNELS):  # what stuck and slow hold on to
                if not any(f.channel in (None, c) for f in faulted):
                    self._held[c] = self._slow[c] = raw[i, c]
                elif any(f.kind == "slow" and f.channel in (None, c) for f in faulted):
                    self._slow[c] = out[i, c]
        return out

    def _sample(self, f: Fault, t: float, c: int, raw: float) -> float:
        """Channel ``c``'s sample at ``t`` under fault ``f`` (``raw``: what the sensor gave)."""
        if f.kind == "off":
            return 0.0
        if f.kind == "stuck":
            return float(self._held[c]) if np.isfinite(self._held[c]) else raw
        if f.kind == "garbage":
            return float(self.injector.rng.uniform(*GARBAGE_RANGE_V))
        if f.kind == "wrong":
            return raw + WRONG_OFFSET_V
        if f.kind == "slow":
            prev = float(self._slow[c]) if np.isfinite(self._slow[c]) else raw
            return prev + SLOW_ALPHA * (raw - prev)
        if f.kind == "delayed":
            return float(self._history[0][c])
        # intermittent: NaN in alternate bursts
        return math.nan if int((t - f.at_s) / INTERMITTENT_BURST_S) % 2 == 0 else raw

    def _blocks(self, block: DaqBlock) -> DaqBlock:
        self._ticks += 1
        active = self.injector.active("daq")
        kinds = {f.kind: f for f in active}
        if "overrun" in kinds:
            self.injector.note(kinds["overrun"])
            block = dataclasses.replace(block, overrun=True)
        if "off" in kinds or ("intermittent" in kinds and self._ticks % 2 == 0):
            f = kinds.get("off") or kinds["intermittent"]
            self.injector.note(f)
            return _empty_like(block)
        if "delayed" in kinds or self._late:
            if block.n:
                self._late.append(block)
            if "delayed" in kinds:
                self.injector.note(kinds["delayed"])
            due = self.injector.t_s - (DELAY_S if "delayed" in kinds else 0.0)
            ready = []
            while self._late and (self._late[0].n == 0 or float(self._late[0].t_s[-1]) <= due + 1e-9):
                ready.append(self._late.popleft())
            return _concat(ready, block)
        return block


def _empty_like(block: DaqBlock) -> DaqBlock:
    return DaqBlock(seq=block.seq, t_s=np.empty(0), volts=np.empty((0, N_CHANNELS)), overrun=block.overrun)


def _concat(blocks: list[DaqBlock], newest: DaqBlock) -> DaqBlock:
    if not blocks:
        return _empty_like(newest)
    if len(blocks) == 1:
        return blocks[0]
    return DaqBlock(
        seq=blocks[-1].seq,
        t_s=np.concatenate([b.t_s for b in blocks]),
        volts=np.concatenate([b.volts for b in blocks]),
        overrun=any(b.overrun for b in blocks),
        truth_air_rel_flu_m_s=_cat_opt([b.truth_air_rel_flu_m_s for b in blocks]),
        truth_wind_enu_m_s=_cat_opt([b.truth_wind_enu_m_s for b in blocks]),
    )


def _cat_opt(arrays: list[np.ndarray | None]) -> np.ndarray | None:
    return None if any(a is None for a in arrays) else np.concatenate(arrays)  # type: ignore[arg-type]


class FaultyPolicy:
    """A residual policy under the ``policy:*`` faults: off (it raises, as a crashed process would),
    garbage (NaN and infinite actions), wrong (its largest action on every axis), slow (30 ms a call)."""

    def __init__(self, inner: Any, injector: FaultInjector) -> None:
        self.inner = inner
        self.injector = injector
        self.layout = inner.layout
        self.residual = inner.residual

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def act(self, obs: np.ndarray) -> np.ndarray:
        faults = self.injector.active("policy")
        if not faults:
            return self.inner.act(obs)
        f = faults[0]
        self.injector.note(f)
        if f.kind == "off":
            raise RuntimeError("policy off (injected fault)")
        if f.kind == "garbage":
            return np.array([np.nan, np.inf, -np.inf, np.nan])
        if f.kind == "wrong":
            return np.full(4, 10.0)  # tanh(10) = 1: the residual's full authority, every axis
        # slow: the answer comes, late. A busy wait, as a starved computation is: it takes CPU time too,
        # which is what the residual controller's budget measures in virtual time
        t_end = time.perf_counter() + POLICY_SLOW_S
        while time.perf_counter() < t_end:
            pass
        return self.inner.act(obs)
