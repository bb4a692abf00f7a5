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

The install is split the same way (pyproject.toml): ``pip install flowdrone`` is the flight install (MAVSDK,
numpy, pydantic, rich, aiohttp: what ``flowdrone fly --backend mavsdk`` needs), and the other jobs are
extras, ``[sim]`` (pybullet, pymavlink, gymnasium, matplotlib), ``[train]`` (torch, pybullet, matplotlib),
``[plot]`` (matplotlib). :func:`main`, the ``flowdrone`` command, checks before a command runs that the
extras it needs are installed, and otherwise exits 2 naming the extra to install.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

ROLES = ("sim", "vehicle", "training", "px4-sitl")
ALL = frozenset(ROLES)

# pyproject.toml's extras: the modules (import names) each brings that the flight install lacks
EXTRAS: dict[str, tuple[str, ...]] = {
    "sim": ("pybullet", "pymavlink", "gymnasium", "matplotlib"),
    "train": ("torch", "pybullet", "matplotlib"),
    "plot": ("matplotlib",),
}
# the extra to name for a missing module: the smallest one that brings it
EXTRA_OF = {"pybullet": "sim", "pymavlink": "sim", "gymnasium": "sim", "torch": "train", "matplotlib": "plot"}


def install_hint(extra: str) -> str:
    """How to add ``extra``, named in words too: a terminal table (rich markup) shows no ``[sim]``."""
    return f"install the {extra} extra, pip install 'flowdrone[{extra}]'"


def missing_modules(modules: Sequence[str]) -> list[str]:
    """Those of ``modules`` that this installation cannot import (found, not imported: cheap)."""
    return [m for m in modules if importlib.util.find_spec(m) is None]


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


def _c_extension(import_error: str | None, what: str, without: str, source: str) -> tuple[str, str]:
    """An optional C extension's row: "ok" naming its source, or a warning that says why it does not
    load (``import_error``) and what runs instead (``without``)."""
    if import_error is not None:
        return "warn", (
            f"{what} does not load ({import_error}; no C compiler at install time?): {without}; install "
            "gcc and reinstall (pip install -e .)"
        )
    return "ok", f"c ({source})"


def _sim_kernel() -> tuple[str, str]:
    from sim import sim_kernel

    return _c_extension(
        None if sim_kernel.available() else sim_kernel.import_error,
        "the simulator's C kernel",
        "simulated flights run its Python/numpy paths, ~1.8x slower",
        "sim/_sim_kernel.c: the physics step and the synthetic MAST",
    )


def _log_formatter() -> tuple[str, str]:
    from flowdrone_app.runtime import log_format

    return _c_extension(
        None if log_format.available() else log_format.import_error,
        "the flight log's C formatter",
        "logs are formatted in Python, the same bytes at ~4x the cost",
        "flowdrone_app/runtime/_log_format.c",
    )


def _controllers() -> tuple[str, str]:
    from flowdrone_app.flight_setup import CONTROLLERS, build_controller
    from flowdrone_app.config import load_config

    cfg = load_config()
    for name in CONTROLLERS:
        build_controller(name, cfg)
    return "ok", f"{', '.join(CONTROLLERS)} (shipped policies load)"


def _pybullet() -> tuple[str, str]:
    if missing_modules(["pybullet"]):
        return "fail", (
            "not installed (a flight through MAVSDK needs none): the simulator (fly --backend sim, "
            f"sim-vehicle, campaigns) and the trainers need it: {install_hint('sim')} (for training: "
            f"{install_hint('train')})"
        )
    from sim.quadrotor import p  # the simulator's own (quiet) import of pybullet

    detail = f"pybullet {_version('pybullet')} (API {p.getAPIVersion()}), the simulator imports"
    missing = missing_modules([m for m in EXTRAS["sim"] if m != "pybullet"])
    if missing:
        return "warn", (
            f"{detail}; not installed: {', '.join(missing)} (sim-vehicle needs pymavlink, the Gymnasium env "
            f"gymnasium, plots and reports matplotlib): {install_hint('sim')}"
        )
    return "ok", detail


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
    if missing_modules(["torch"]):
        return "fail", f"not installed: the trainers need it: {install_hint('train')} (torch==2.13.0)"
    import torch

    return (
        "ok",
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, CUDA {torch.cuda.is_available()}",
    )


def _px4_build(build_dir: Path | None) -> Callable[[], tuple[str, str]]:
    def check() -> tuple[str, str]:
        from sim.px4_sitl.locate import Px4BuildError, find_build

        try:
            build = find_build(build_dir)
        except Px4BuildError as exc:
            return "fail", str(exc)
        detail = f"{build.root} ({build.source}), PX4 {build.version}: bin/px4, etc/, the SIH quad-X airframe"
        if not build.is_v1_15:
            return "warn", f"{detail}; FlowDrone is checked against PX4 v1.15 (this build: {build.version})"
        return "ok", detail

    return check


def _px4_tools() -> tuple[str, str]:
    import os
    import shutil

    missing = []
    if shutil.which("bc") is None:  # PX4's rcS scales its failsafe timeouts with bc at a speed factor
        missing.append("bc (PX4's startup script computes its timeouts with it: apt-get install bc)")
    if os.geteuid() == 0 and shutil.which("setpriv") is None:
        missing.append("setpriv (util-linux): as root, PX4's threads would run at real-time priority")
    if missing:
        return "warn", "; ".join(missing)
    return "ok", "bc" + (", setpriv (PX4 runs without real-time priority)" if os.geteuid() == 0 else "")


def run_checks(
    sensor_model: Path | None = None,
    with_torch: bool = True,
    px4_build: Path | None = None,
    with_px4: bool = False,
) -> list[Check]:
    """Every check, in order; a check that raises fails with the exception's message. ``with_px4``: also
    the PX4 SITL build (``px4_build``, else ``FLOWDRONE_PX4_BUILD`` or PX4's default folder)."""
    plan: list[tuple[str, Callable[[], tuple[str, str]], frozenset[str]]] = [
        ("python", _python, ALL),
        ("configuration", _config, frozenset({"sim", "vehicle", "px4-sitl"})),
        ("sensor model", _sensor_model(sensor_model), frozenset({"sim", "vehicle"})),
        ("sensor kernel", _sensor_kernel, frozenset({"sim", "vehicle"})),
        ("log formatter", _log_formatter, frozenset({"sim", "vehicle"})),
        ("controllers", _controllers, frozenset({"sim", "vehicle", "px4-sitl"})),
        ("pybullet", _pybullet, frozenset({"sim", "training"})),
        ("simulator kernel", _sim_kernel, frozenset({"sim"})),
        ("mavsdk", _mavsdk, frozenset({"vehicle", "px4-sitl"})),
        ("daqhats", _daqhats, frozenset({"vehicle"})),
    ]
    if with_torch:
        plan.append(("torch", _torch, frozenset({"training"})))
    if with_px4:
        plan.append(("px4 sitl build", _px4_build(px4_build), frozenset({"px4-sitl"})))
        plan.append(("px4 sitl tools", _px4_tools, frozenset({"px4-sitl"})))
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


def _command_needs(args: object) -> list[tuple[str, tuple[str, ...], str]]:
    """(what, modules, extra) that a parsed ``flowdrone`` command line needs beyond the flight install."""
    command = getattr(args, "command", None)
    needs: list[tuple[str, tuple[str, ...], str]] = []
    if command == "fly":
        if getattr(args, "backend", None) == "sim":
            needs.append(("fly --backend sim", ("pybullet",), "sim"))
        if getattr(args, "plot", None) is not None:
            needs.append(("fly --plot", ("matplotlib",), "plot"))
    elif command == "sim-vehicle":
        needs.append(("sim-vehicle", ("pybullet", "pymavlink"), "sim"))
    elif command == "campaign":
        needs.append(("campaign", ("pybullet", "matplotlib"), "sim"))
    elif command == "report":
        needs.append(("report", ("matplotlib",), "plot"))
    elif command == "train":
        needs.append(("train", EXTRAS["train"], "train"))
    elif command == "sensor" and getattr(args, "sensor_command", None) == "train":
        needs.append(("sensor train", ("torch",), "train"))
    return needs


def missing_extra(args: object) -> str | None:
    """What to tell the user when ``args`` (a parsed ``flowdrone`` command line) needs an extra that is
    not installed, or None."""
    for what, modules, extra in _command_needs(args):
        missing = missing_modules(modules)
        if missing:
            return (
                f"{what} needs {', '.join(missing)}, which this installation lacks (the flight install "
                f"has no simulator and no torch): {install_hint(extra)}"
            )
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """The ``flowdrone`` command: ``flowdrone_app.cli.main`` once the extras the command needs are there.

    A command that needs an extra this installation lacks exits 2 naming it, before anything is flown or
    written; a missing extra's module that still comes up while the command runs is answered the same way
    instead of a traceback."""
    from flowdrone_app.cli import build_parser
    from flowdrone_app.cli import main as cli_main

    argv = list(sys.argv[1:] if argv is None else argv)
    message = missing_extra(build_parser().parse_args(argv))  # bad usage exits 2 here, as in cli.main
    if message is None:
        try:
            return cli_main(argv)
        except ModuleNotFoundError as exc:
            root = (exc.name or "").partition(".")[0]
            if root not in EXTRA_OF:
                raise
            hint = install_hint(EXTRA_OF[root])
            message = f"{root} is not installed (the flight install carries no {root}): {hint}"
    print(f"flowdrone: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
