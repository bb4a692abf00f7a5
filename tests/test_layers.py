"""The layers of docs/ARCHITECTURE.md, read off the imports: nothing imports a layer above its own.

Parsed, not imported: every ``import`` and ``from ... import`` of ``flowdrone_app``, ``sim`` and
``missions`` modules. A module's top-level imports must run down (or sideways, within its layer); an
import inside a function may run up only where it is listed below, each with its reason.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# lowest first; a module belongs to the longest prefix that names it
LAYERS: list[tuple[int, tuple[str, ...]]] = [
    (0, ("flowdrone_app.core",)),
    (1, ("flowdrone_app.config",)),
    (2, ("flowdrone_app.models", "flowdrone_app.sensing")),
    (3, ("flowdrone_app.backends", "sim", "missions")),
    (4, ("flowdrone_app.runtime",)),
    (
        5,
        (
            "flowdrone_app.app",
            "flowdrone_app.cli",
            "flowdrone_app.install_check",
            "flowdrone_app.plotting",
            "flowdrone_app.ui",
            "flowdrone_app.campaign",
            "flowdrone_app.sensor_cli",
            "flowdrone_app.sensor_record",
            "flowdrone_app.sensor_training",
            "flowdrone_app.flight_setup",
            "flowdrone_app",  # the package's __init__
        ),
    ),
]

# (importing module, imported module): lazy imports that run up, and why (none today)
LAZY_UP: set[tuple[str, str]] = set()


def layer_of(module: str) -> int:
    best, level = "", -1
    for lvl, prefixes in LAYERS:
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > len(best):
                best, level = p, lvl
    if level < 0:
        raise KeyError(module)
    return level


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module, at top level?) of every project import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: list[tuple[str, bool]] = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = top and not isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                out.extend((a.name, top) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                out.append((child.module, top))
            visit(child, inner)

    visit(tree, True)
    return [(m, top) for m, top in out if m.split(".")[0] in ("flowdrone_app", "sim", "missions")]


SOURCES = sorted(
    p
    for d in ("flowdrone_app", "sim", "missions")
    for p in (ROOT / d).rglob("*.py")
    if "__pycache__" not in p.parts
)


def test_every_module_has_a_layer():
    for path in SOURCES:
        layer_of(_module_name(path))


@pytest.mark.parametrize("path", SOURCES, ids=[_module_name(p) for p in SOURCES])
def test_imports_run_down_the_layers(path):
    me = _module_name(path)
    mine = layer_of(me)
    for target, top in _imports(path):
        if layer_of(target) <= mine:
            continue
        assert not top, f"{me} (layer {mine}) imports {target} (layer {layer_of(target)}) at the top"
        assert (me, target) in LAZY_UP, f"{me} imports {target} (a layer up) lazily, and it is not listed"


def test_the_listed_exceptions_are_still_needed():
    found = {(_module_name(p), t) for p in SOURCES for t, top in _imports(p) if not top}
    assert LAZY_UP <= found, f"no longer imported lazily: {LAZY_UP - found}"


def _resolve(target: str, modules: set[str]) -> str | None:
    """The project module an import names (``from pkg import mod`` imports ``pkg``: the longest match)."""
    while target and target not in modules:
        target = target.rpartition(".")[0]
    return target or None


def test_no_import_cycles():
    """Top-level imports (``TYPE_CHECKING`` ones included) form no cycle: each module can be read, and
    changed, without the ones that import it."""
    modules = {_module_name(p): p for p in SOURCES}
    graph = {
        m: {r for t, top in _imports(p) if top and (r := _resolve(t, set(modules))) and r != m}
        for m, p in modules.items()
    }
    # a package's __init__ importing its own modules is how packages work: not a cycle to report
    graph = {m: {t for t in deps if not m.startswith(t + ".")} for m, deps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycle = [*stack[stack.index(t) :], t]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_the_command_line_imports_no_simulator():
    """``flowdrone --help`` builds every subcommand's parser: none of it may load the simulator, pymavlink,
    torch or MAVSDK (a flight computer may have none of them; the help must still come at once)."""
    import subprocess
    import sys

    probe = (
        "import sys\n"
        "from flowdrone_app.cli import build_parser\n"
        "build_parser()\n"
        "heavy = ('pybullet', 'pymavlink', 'torch', 'gymnasium', 'mavsdk', 'ray')\n"
        # the parsers of sim-vehicle and px4-sitl, the standard library and the config loader only
        "PARSERS = ('sim.vehicle_cli', 'sim.px4_sitl', 'sim.px4_sitl.cli')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy or "
        "(m.startswith('sim.') and m not in PARSERS)))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_training_needs_no_pybullet():
    """The trainer steps the numpy twins (sim.batched_env, sim.parallel_env): pybullet, which has no
    wheel for the Pi's aarch64, is for the single-vehicle simulator only."""
    import subprocess
    import sys

    probe = (
        "import sys\n"
        "import sim.batched_env, sim.parallel_env, sim.training.ppo\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pybullet', 'gymnasium')))\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
