"""The worker side of a campaign: one flight, flown with ``flowdrone fly``'s own ``fly_sync``, its record
returned (to a local process pool or, with the log files' bytes, to a Ray driver). The executors hand
these functions to their workers; the runner (the driver side) reads the records.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

from flowdrone_app.campaign.spec import FlightSpec


def fly_flight(flight: dict[str, Any], flight_dir: str) -> dict[str, Any]:
    """Fly one campaign flight with ``fly_sync``, its log into ``flight_dir``; never raises.

    Returns the flight's record: ``status`` "done" with the log's file name and the metrics, or "failed"
    with the error (and the log written so far, when there is one).
    """
    from flowdrone_app.app import FlightRequest, fly_sync
    from flowdrone_app.backends.factory import Px4SitlChoice

    t0 = time.perf_counter()
    spec = FlightSpec.from_dict(flight)
    out = Path(flight_dir)
    out.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {"id": spec.id, "worker_pid": os.getpid()}
    try:
        cfg = spec.load_config()
        px4 = None
        if spec.backend == "px4-sitl":
            o = spec.px4 or {}
            px4 = Px4SitlChoice(
                build_dir=Path(o["build"]) if o.get("build") else None,
                speed_factor=float(o.get("speed_factor", 4.0)),
                sensor_noise=float(o.get("sensor_noise", 1.0)),
                gps_wander_m=o.get("gps_wander_m"),
            )
        req = FlightRequest(
            backend=spec.backend,
            px4=px4,
            controller=spec.controller,
            mission=spec.mission,
            seed=spec.seed,
            log_dir=out,
            wind_source=spec.wind_source,
            policy=Path(spec.policy) if spec.policy else None,
            faults=spec.parsed_faults(),
        )
        result = fly_sync(req, cfg)
    except Exception as exc:
        log_path = getattr(exc, "log_path", None)
        record.update(
            status="failed",
            error=f"{type(exc).__name__}: {exc}",
            log=Path(log_path).name if log_path else None,
        )
    else:
        record.update(
            status="done",
            log=result.log_path.name,
            # judged on the truth where the vehicle has one to give (PX4 SITL on FlowDrone's simulator:
            # the paper's motion-capture metric); what the controller saw beside it
            metrics=result.truth["metrics"] if result.truth else result.metrics.as_dict(),
            sim_time_s=result.sim_time_s,
            success=result.success,  # False: it left the flight envelope (the log and sidecar say how)
            outcome=result.outcome,
        )
        if result.truth:
            record["metrics_estimate"] = result.metrics.as_dict()
            record["estimate_error_rms_enu_m"] = result.truth["estimate_error_rms_enu_m"]
    record["wall_time_s"] = time.perf_counter() - t0
    return record


def fly_flight_shipped(flight: dict[str, Any]) -> dict[str, Any]:
    """For remote workers: fly into a temporary folder and return the log files' bytes in ``files``."""
    with tempfile.TemporaryDirectory(prefix="flowdrone-flight-") as tmp:
        record = fly_flight(flight, tmp)
        record["files"] = {p.name: p.read_bytes() for p in sorted(Path(tmp).iterdir()) if p.is_file()}
    return record
