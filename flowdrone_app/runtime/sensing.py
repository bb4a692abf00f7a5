"""The sensing pipeline as the control loop runs it: DAQ block -> recording -> wind estimate.

Nothing here may stop the control loop: a DAQ that raises or an estimator that fails yields an
invalid wind estimate with the reason, and the controllers fall back (``core.controllers``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from flowdrone_app.backends.daq import DaqRecorder, DaqSource
from flowdrone_app.core.types import VehicleState, WindEstimate
from flowdrone_app.sensing.estimator import WindEstimator


@dataclass
class SensingStats:
    blocks: int = 0
    samples: int = 0
    invalid_ticks: int = 0
    daq_errors: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    link: dict[str, int] | None = None  # a networked DAQ's link counters (UdpMastDaq), after each read

    def note_invalid(self, reason: str) -> None:
        self.invalid_ticks += 1
        key = reason.split(":")[0].split(";")[0]
        self.reasons[key] = self.reasons.get(key, 0) + 1


class SensingPipeline:
    def __init__(self, daq: DaqSource, estimator: WindEstimator, recorder: DaqRecorder | None = None) -> None:
        self.daq = daq
        self.estimator = estimator
        self.recorder = recorder
        self.stats = SensingStats()
        self.last_volts: np.ndarray | None = None  # the newest sample's five voltages (telemetry)
        # a DAQ behind a network link counts what the link did (a fault wrapper hands the inner one's)
        self._link_counters: Callable[[], dict[str, int]] | None = getattr(daq, "link_counters", None)
        if self._link_counters is not None:
            self.stats.link = self._link_counters()

    def start(self) -> None:
        self.daq.start()
        self.estimator.reset()

    async def tick(self, state: VehicleState) -> WindEstimate:
        try:
            block = await self.daq.read_new()
        except Exception as exc:  # a DAQ failure must not stop the flight
            self.stats.daq_errors += 1
            est = self.estimator.invalid(state, f"DAQ read failed: {type(exc).__name__}: {exc}")
        else:
            self.stats.blocks += 1
            self.stats.samples += block.n
            if block.n:
                self.last_volts = block.volts[-1]
            if self.recorder is not None:
                self.recorder.append(block)
            try:
                est = self.estimator.update(block, state)
            except Exception as exc:
                est = self.estimator.invalid(state, f"estimator failed: {type(exc).__name__}: {exc}")
        if not est.valid:
            self.stats.note_invalid(est.reason)
        if self._link_counters is not None:
            self.stats.link = self._link_counters()
        return est

    def flush(self) -> None:
        if self.recorder is not None:
            self.recorder.flush()

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()

    def summary(self) -> dict[str, object]:
        """The flight result's (and the sidecar's) ``sensing`` section; ``link`` (the MAST link's
        counters, docs/MAST_LINK.md) only when the DAQ is behind one."""
        s = self.stats
        out: dict[str, object] = {
            "blocks": s.blocks,
            "samples": s.samples,
            "invalid_ticks": s.invalid_ticks,
            "daq_errors": s.daq_errors,
            "invalid_reasons": s.reasons,
            "physical_fallback_samples": self.estimator.physical_samples,
            "sensor_kernel": self.estimator.kernel,
            "daq_recording": str(self.recorder.path) if self.recorder is not None else None,
        }
        if self._link_counters is not None:
            s.link = self._link_counters()  # as the flight ended, not as the last tick read
            out["link"] = dict(s.link)
        return out
