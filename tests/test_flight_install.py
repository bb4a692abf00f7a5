"""The flight install (issue 15): ``pip install flowdrone`` without extras, as on the flight computer.

The end-to-end test builds a virtual environment of its own from a copy of the sources with pip as set up on
this machine (its index, the C kernel built by setup.py where a compiler is found), dependencies resolved
by pip: no torch, pybullet, gymnasium, pymavlink or matplotlib may come with it. There, ``flowdrone check
--for vehicle`` passes, the jobs that need an extra exit 2 naming it, and ``flowdrone fly --backend mavsdk``
flies a short mission against ``flowdrone sim-vehicle`` run from this (the full) environment.

The environment's dependencies are cached in the temporary folder, keyed by pyproject.toml (and the
Python): a rerun only reinstalls the project (a few seconds). The cache is locked while a run uses it, so
runs side by side wait for each other instead of sharing a half-built environment.

The tests above it check the same guard in this environment, an extra made missing by hand.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from flowdrone_app import install_check
from flowdrone_app.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "pybullet", "gymnasium", "pymavlink", "matplotlib")  # none of it in the flight install
SOURCES = ("pyproject.toml", "setup.py", "README.md", "flowdrone_app", "sim", "missions", "policies")
SHORT = ["mission.calm_time_s=1.5", "mission.gust_time_s=3.5", "link.ready_hold_s=0"]  # 200 ticks at 40 Hz
CACHE = Path(tempfile.gettempdir()) / "flowdrone-flight-install"


# --- the guard, in this environment (an extra made missing by hand) ---------------------------------------


@pytest.fixture
def lacking(monkeypatch):
    """``lacking("pybullet", ...)``: the install guard and the checks see those modules as not installed."""

    def make(*absent: str) -> None:
        monkeypatch.setattr(install_check, "missing_modules", lambda mods: [m for m in mods if m in absent])

    return make


def test_this_environment_has_every_extra():
    for line in (["fly"], ["sim-vehicle"], ["train", "--controller", "wind-aware", "--out", "x"]):
        assert install_check.missing_extra(build_parser().parse_args(line)) is None


@pytest.mark.parametrize(
    ("line", "extra"),
    [
        (["fly"], "sim"),  # --backend sim is the default
        (["fly", "--backend", "sim"], "sim"),
        (["fly", "--backend", "mavsdk", "--plot", "f.png"], "plot"),
        (["sim-vehicle"], "sim"),
        (["campaign", "c.toml", "--out", "o"], "sim"),
        (["report", "o"], "plot"),
        (["train", "--controller", "wind-aware", "--out", "o"], "train"),
        (["sensor", "train", "s.csv", "--out", "o"], "train"),
    ],
)
def test_a_command_that_needs_a_missing_extra_is_refused_naming_it(lacking, line, extra):
    lacking(*HEAVY)
    message = install_check.missing_extra(build_parser().parse_args(line))
    assert message is not None and f"pip install 'flowdrone[{extra}]'" in message


def test_a_flight_through_mavsdk_needs_no_extra(lacking):
    lacking(*HEAVY)
    assert install_check.missing_extra(build_parser().parse_args(["fly", "--backend", "mavsdk"])) is None
    assert install_check.missing_extra(build_parser().parse_args(["check", "--for", "sim"])) is None


def test_the_command_exits_2_before_anything_is_written(lacking, tmp_path, capsys):
    lacking("pybullet")
    logs = tmp_path / "logs"
    assert install_check.main(["fly", "--backend", "sim", "--log-dir", str(logs)]) == 2
    err = capsys.readouterr().err
    assert "fly --backend sim needs pybullet" in err and "pip install 'flowdrone[sim]'" in err
    assert not logs.exists()


def test_a_missing_extra_found_while_running_is_named_too(monkeypatch, capsys):
    import flowdrone_app.cli

    def raises(name: str):
        def main(argv):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)

        return main

    monkeypatch.setattr(flowdrone_app.cli, "main", raises("torch.nn"))
    assert install_check.main(["check"]) == 2
    assert "torch is not installed" in capsys.readouterr().err
    monkeypatch.setattr(flowdrone_app.cli, "main", raises("not_an_extra"))
    with pytest.raises(ModuleNotFoundError):
        install_check.main(["check"])


def test_the_checks_name_the_extra_to_install(lacking):
    lacking("pybullet", "torch")
    by_name = {c.name: c for c in install_check.run_checks(with_torch=True)}
    assert by_name["pybullet"].status == "fail" and "'flowdrone[sim]'" in by_name["pybullet"].detail
    assert by_name["torch"].status == "fail" and "'flowdrone[train]'" in by_name["torch"].detail
    lacking("pymavlink")
    pybullet = {c.name: c for c in install_check.run_checks(with_torch=False)}["pybullet"]
    assert (
        pybullet.status == "warn" and "pymavlink" in pybullet.detail and "'flowdrone[sim]'" in pybullet.detail
    )


# --- the flight install itself ----------------------------------------------------------------------------


def _env() -> dict[str, str]:
    """This environment's, pip's settings (its index) included, without what points Python elsewhere."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def _run(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)


def _copy_sources(dest: Path) -> Path:
    """What pip installs from: the project's sources, without this checkout's builds and caches."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so", "*.egg-info", "build")
    dest.mkdir()
    for name in SOURCES:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        else:
            shutil.copy2(src, dest / name)
    return dest


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _flight_venv(src: Path, cwd: Path) -> Path:
    """The cached environment for this pyproject.toml, with the project (re)installed from ``src``:
    dependencies resolved by pip, no extras."""
    key = hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + sys.version.encode()).hexdigest()[:16]
    venv = CACHE / key
    CACHE.mkdir(parents=True, exist_ok=True)
    py = venv / "bin" / "python"
    if not (venv / ".complete").exists():
        for old in CACHE.iterdir():  # other pyproject.toml's environments: stale
            if old.is_dir():
                shutil.rmtree(old, ignore_errors=True)
        made = _run([sys.executable, "-m", "venv", str(venv)], cwd)
        assert made.returncode == 0, made.stderr
    inst = _run([str(py), "-m", "pip", "install", "--quiet", str(src)], cwd)
    assert inst.returncode == 0, f"pip install of the flight install failed:\n{inst.stdout}\n{inst.stderr}"
    (venv / ".complete").touch()
    return venv


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _sim_vehicle(cwd: Path, port: int, mast_port: int, seed: int) -> Iterator[list[str]]:
    """``flowdrone sim-vehicle`` from this (the full) environment; its output lines, once it is ready."""
    script = Path(sys.executable).parent / "flowdrone"
    flowdrone = [str(script)] if script.exists() else [sys.executable, "-m", "flowdrone_app.cli"]
    cmd = [
        *flowdrone,
        "sim-vehicle",
        "--url",
        f"udpout://127.0.0.1:{port}",
        "--mast-url",
        f"udp://127.0.0.1:{mast_port}",
        "--seed",
        str(seed),
        "--ready-after-s",
        "1",
        "--estimator",
        "ideal",
        *[a for o in SHORT for a in ("--set", o)],
    ]
    proc = subprocess.Popen(
        cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 30
        while not any("ready" in line for line in lines):
            assert proc.poll() is None, "sim-vehicle exited:\n" + "\n".join(lines)
            assert time.monotonic() < deadline, "sim-vehicle never got ready:\n" + "\n".join(lines)
            time.sleep(0.05)
        yield lines
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        reader.join(5)


@pytest.mark.slow
@pytest.mark.flight_install
def test_the_flight_install_flies_through_mavsdk_without_simulator_or_torch(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    src = _copy_sources(tmp_path / "src")
    with _locked(CACHE.with_suffix(".lock")):
        venv = _flight_venv(src, work)
        py, flowdrone = str(venv / "bin" / "python"), str(venv / "bin" / "flowdrone")

        # the installed project, not this checkout; none of the simulator's or the trainers' packages
        probe = (
            "import importlib.util, json, flowdrone_app, mavsdk, numpy, pydantic, rich, aiohttp\n"
            f"heavy = [m for m in {HEAVY!r} if importlib.util.find_spec(m)]\n"
            "print(json.dumps([flowdrone_app.__file__, heavy]))"
        )
        out = _run([py, "-c", probe], work)
        assert out.returncode == 0, out.stderr
        where, present = json.loads(out.stdout)
        assert Path(where).is_relative_to(venv) and present == []

        # ready to fly a vehicle; the other jobs name the extra they need
        check = _run([flowdrone, "check", "--for", "vehicle", "--json"], work)
        assert check.returncode == 0, check.stdout + check.stderr
        by_name = {c["name"]: c for c in json.loads(check.stdout)["checks"]}
        assert all(by_name[n]["status"] == "ok" for n in ("configuration", "sensor model", "controllers"))
        assert by_name["mavsdk"]["status"] == "ok"
        assert by_name["sensor kernel"]["status"] in ("ok", "warn")  # the C kernel, or numpy without gcc
        sim_check = _run([flowdrone, "check", "--for", "sim", "--json"], work)
        assert sim_check.returncode == 1 and "pip install 'flowdrone[sim]'" in sim_check.stdout
        logs = work / "logs"
        for line, extra in (
            (["fly", "--backend", "sim", "--log-dir", str(logs)], "sim"),
            (["train", "--controller", "wind-aware", "--out", str(work / "run")], "train"),
        ):
            refused = _run([flowdrone, *line], work)
            assert refused.returncode == 2, refused.stdout + refused.stderr
            assert f"pip install 'flowdrone[{extra}]'" in refused.stderr and "Traceback" not in refused.stderr
        assert not logs.exists() and not (work / "run").exists()

        # a short mission through MAVSDK, the MAST on its UDP side channel, the learned controller
        port, mast_port = _free_udp_port(), _free_udp_port()
        with _sim_vehicle(work, port, mast_port, seed=3) as vehicle:
            fly = [
                flowdrone,
                "fly",
                "--backend",
                "mavsdk",
                "--url",
                f"udpin://127.0.0.1:{port}",
                "--daq",
                f"udp:127.0.0.1:{mast_port}",
                "--controller",
                "wind-aware",
                "--seed",
                "3",
                "--no-dashboard",
                "--json",
                "--log-dir",
                str(logs),
                *[a for o in SHORT for a in ("--set", o)],
            ]
            flown = _run(fly, work, timeout=120)
            assert flown.returncode == 0, flown.stdout + flown.stderr + "\n".join(vehicle)
    result = json.loads(flown.stdout)
    assert result["success"] and result["backend"] == "mavsdk" and result["loop"]["ticks"] == 200
    assert result["sensing"]["samples"] > 4000 and result["sensing"]["invalid_ticks"] <= 5
    assert Path(result["log_path"]).exists()
