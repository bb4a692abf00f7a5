"""``flowdrone check``: is this installation ready for what it is about to do?

Before a flight on a new machine (a Pi wired to a Pixhawk, a laptop for the simulator, a box for
training), each piece the job needs is loaded for real, as the job would load it, and the answer says
what is missing and how to fix it: the configuration, the sensor model and the kernel that runs it,
every controller with its shipped policy, pybullet, MAVSDK and its C library, MCC's ``daqhats``,
torch. Nothing here touches a vehicle, a socket or a file outside the installation; ``daqhats`` is
only imported (listing boards would open the SPI bus).

A check's status is "ok", "warn" (works, with a caveat: e.g. the numpy path instead of the C kernel)
or "fail". Each check serves some roles (``sim``: simulated flights, the README's main job;
``vehicle``: flying a PX4 through MAVSDK; ``training``: the trainers); a failure matters only to the
roles it serves.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

ROLES = ("sim", "vehicle", "training")
ALL = frozenset(ROLES)


@dataclass(frozen=True)
class Check:
    name: str
    status: str  # "ok" | "warn" | "fail"
    detail: str
    roles: frozenset[str]

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["roles"] = sorted(self.roles)
        return d


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def _python() -> tuple[str, str]:
    v = sys.version_info
    ok = v >= (3, 11)
    return ("ok" if ok else "fail"), f"{sys.version.split()[0]}" + (
        "" if ok else ": FlowDrone needs 3.11 or newer"
    )


def _config() -> tuple[str, str]:
    from flowdrone_app.config import load_config

    cfg = load_config()
    return "ok", f"packaged defaults load (vehicle {cfg.vehicle.mass_kg:g} kg, mission {cfg.mission.name})"


def _sensor_model(model_dir: Path | None) -> Callable[[], tuple[str, str]]:
    def check() -> tuple[str, str]:
        from flowdrone_app.sensing.sensor_card import DEFAULT_MODEL_DIR
        from flowdrone_app.sensing.sensor_model import SensorModel

        model = SensorModel.load(model_dir or DEFAULT_MODEL_DIR)
        data = model.card["training_data"]
        net = model.card.get("test_metrics", {}).get("network", {})
        errors = ""
        if "angle_mean_deg" in net and "speed_mean_m_s" in net:
            errors = f", test errors {net['angle_mean_deg']:.2f} deg, {net['speed_mean_m_s']:.3f} m/s mean"
        return "ok", f"{model_dir or DEFAULT_MODEL_DIR} ({data['rows']} tunnel rows{errors})"

    return check


def _sensor_kernel() -> tuple[str, str]:
    from flowdrone_app.sensing.sensor_model import SensorModel

    kernel = SensorModel.load().kernel
    if kernel == "numpy":
        return "warn", (
            "the C kernel is not built (no C compiler at install time?): the estimator runs numpy, "
            "~2.5x slower per tick; install gcc and reinstall (pip install -e .) to build it"
        )
    return "ok", f"{kernel} (flowdrone_app/sensing/_mast_net.c)"


def _controllers() -> tuple[str, str]:
    from flowdrone_app.flight_setup import CONTROLLERS, build_controller
    from flowdrone_app.config import load_config

    cfg = load_config()
    for name in CONTROLLERS:
        build_controller(name, cfg)
    return "ok", f"{', '.join(CONTROLLERS)} (shipped policies load)"


def _pybullet() -> tuple[str, str]:
    from sim.quadrotor import p  # the simulator's own (quiet) import of pybullet

    return "ok", f"pybullet {_version('pybullet')} (API {p.getAPIVersion()}), the simulator imports"


def _mavsdk() -> tuple[str, str]:
    importlib.import_module("mavsdk")  # the package loads MAVSDK's C library as it is imported, or raises
    return "ok", f"mavsdk {_version('mavsdk')}, its C library loads"


def _daqhats() -> tuple[str, str]:
    try:
        importlib.import_module("daqhats")
    except ImportError:
        return "warn", (
            "not installed: needed only with the MAST on the Pi (--daq mcc118): install MCC's daqhats "
            "library there (github.com/mccdaq/daqhats)"
        )
    return "ok", f"daqhats {_version('daqhats')} imports (--daq mcc118 available)"


def _torch() -> tuple[str, str]:
    import torch

    return (
        "ok",
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, CUDA {torch.cuda.is_available()}",
    )


def run_checks(sensor_model: Path | None = None, with_torch: bool = True) -> list[Check]:
    """Every check, in order; a check that raises fails with the exception's message."""
    plan: list[tuple[str, Callable[[], tuple[str, str]], frozenset[str]]] = [
        ("python", _python, ALL),
        ("configuration", _config, frozenset({"sim", "vehicle"})),
        ("sensor model", _sensor_model(sensor_model), frozenset({"sim", "vehicle"})),
        ("sensor kernel", _sensor_kernel, frozenset({"sim", "vehicle"})),
        ("controllers", _controllers, frozenset({"sim", "vehicle"})),
        ("pybullet", _pybullet, frozenset({"sim", "training"})),
        ("mavsdk", _mavsdk, frozenset({"vehicle"})),
        ("daqhats", _daqhats, frozenset({"vehicle"})),
    ]
    if with_torch:
        plan.append(("torch", _torch, frozenset({"training"})))
    checks = []
    for name, fn, roles in plan:
        try:
            status, detail = fn()
        except Exception as exc:  # the point of the command: say what is broken, keep checking
            status, detail = "fail", f"{type(exc).__name__}: {exc}"
        checks.append(Check(name, status, detail, roles))
    return checks


def failures(checks: list[Check], role: str) -> list[Check]:
    """The failed checks that ``role`` needs (``"all"``: every failed check)."""
    return [c for c in checks if c.status == "fail" and (role == "all" or role in c.roles)]
