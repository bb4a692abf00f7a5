"""Load a :class:`FlowdroneConfig` from the packaged TOML defaults, user files and ``--set`` overrides.

Precedence (later wins): ``defaults/flowdrone.toml`` < each ``--config`` file in order < each
``--set section.key=value``. A ``--config`` argument is a path or the name of a packaged profile
(``px4-defaults``). Any problem raises :class:`ConfigError` naming the file, field, value and why.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable, Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from flowdrone_app.config.models import FlowdroneConfig

DEFAULTS_PACKAGE = "flowdrone_app.config"
DEFAULT_FILE = "flowdrone.toml"
PROFILES = {"px4-defaults": "px4_defaults.toml", "x500": "flowdrone.toml"}


class ConfigError(ValueError):
    """An invalid configuration file or value; the message says where and why."""


def _packaged_text(name: str) -> str:
    return resources.files(DEFAULTS_PACKAGE).joinpath("defaults", name).read_text(encoding="utf-8")


MAX_INPUT_CHARS = 1_000_000  # a configuration, campaign or card file: far above any real one
MAX_NESTING = 32  # tables and arrays within each other: the deepest real file has 4


def nesting_problem(data: Any, max_depth: int = MAX_NESTING) -> str:
    """Why ``data`` (parsed TOML or JSON) is nested too deep to be an input ("" when it is not); walked
    without recursion, so that any depth is answered."""
    stack: list[tuple[Any, int]] = [(data, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, Mapping | list | tuple):
            if depth > max_depth:
                return f"nested more than {max_depth} levels deep (tables and arrays within each other)"
            children = node.values() if isinstance(node, Mapping) else node
            stack.extend((c, depth + 1) for c in children)
    return ""


def _bounded(
    text: str,
    source: str,
    error: type[ValueError],
    parse: Callable[[str], Any],
    decode_error: type[Exception],
    what: str,
) -> Any:
    """``parse(text)`` bounded in size and nesting before and after parsing, so that no input file ends
    in a traceback; ``error`` (naming ``source``) for anything refused."""
    if len(text) > MAX_INPUT_CHARS:
        raise error(f"{source}: {len(text)} characters: an input file is at most {MAX_INPUT_CHARS}")
    try:
        data = parse(text)
    except decode_error as exc:
        raise error(f"{source}: not {what}: {exc}") from None
    except RecursionError:
        raise error(f"{source}: nested too deep to read (tables and arrays within each other)") from None
    why = nesting_problem(data)
    if why:
        raise error(f"{source}: {why}")
    return data


def parse_toml_text(text: str, source: str, error: type[ValueError] = ConfigError) -> dict[str, Any]:
    """TOML from an input file, bounded (:func:`_bounded`)."""
    return _bounded(text, source, error, tomllib.loads, tomllib.TOMLDecodeError, "valid TOML")


def parse_json_text(
    text: str, source: str, error: type[ValueError] = ConfigError, what: str = "valid JSON"
) -> Any:
    """JSON from an input file, bounded (``what`` it should be, for the message when it is not JSON)."""
    return _bounded(text, source, error, json.loads, json.JSONDecodeError, what)


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    return parse_toml_text(text, source)


def _read_source(spec: str | Path) -> tuple[dict[str, Any], str]:
    spec_str = str(spec)
    if spec_str in PROFILES:
        name = PROFILES[spec_str]
        return _parse_toml(_packaged_text(name), f"<packaged {name}>"), f"<packaged {name}>"
    path = Path(spec)
    if not path.is_file():
        profiles = ", ".join(sorted(PROFILES))
        raise ConfigError(f"config file {spec_str!r} does not exist (nor is it a profile: {profiles})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    return _parse_toml(text, str(path)), str(path)


def _deep_merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_override(text: str) -> dict[str, Any]:
    """``"vehicle.mass_kg=1.9"`` -> ``{"vehicle": {"mass_kg": 1.9}}``; values are TOML (bare words are
    strings)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    dotted, raw = text.split("=", 1)
    keys = [k.strip() for k in dotted.split(".")]
    if not all(keys):
        raise ConfigError(f"--set {text!r}: empty key in {dotted!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    tree: dict[str, Any] = {keys[-1]: value}
    for key in reversed(keys[:-1]):
        tree = {key: tree}
    return tree


def _lookup(data: Mapping[str, Any], loc: Iterable[Any]) -> Any:
    cur: Any = data
    for part in loc:
        try:
            cur = cur[part]
        except (KeyError, IndexError, TypeError):
            return None
    return cur


def _format_errors(exc: ValidationError, sources: list[tuple[dict[str, Any], str]]) -> str:
    lines = []
    for err in exc.errors():
        loc = [p for p in err["loc"] if p != "__root__"]
        dotted = ".".join(str(p) for p in loc) or "(top level)"
        origin = "defaults"
        for data, name in sources:
            if _lookup(data, loc) is not None:
                origin = name
        value = err.get("input")
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        shown = "" if isinstance(value, dict) else f" = {value!r}"
        lines.append(f"{origin}: {dotted}{shown}: {msg}")
    return "invalid configuration:\n  " + "\n  ".join(lines)


def load_config(
    files: Iterable[str | Path] = (),
    overrides: Iterable[str] = (),
) -> FlowdroneConfig:
    """Resolve the configuration; raise :class:`ConfigError` with a clear message when it is invalid."""
    sources: list[tuple[dict[str, Any], str]] = [
        (
            _parse_toml(_packaged_text(DEFAULT_FILE), f"<packaged {DEFAULT_FILE}>"),
            f"<packaged {DEFAULT_FILE}>",
        )
    ]
    sources.extend(_read_source(f) for f in files)
    sources.extend((parse_override(o), f"--set {o}") for o in overrides)
    merged: dict[str, Any] = {}
    for data, _name in sources:
        merged = _deep_merge(merged, data)
    try:
        return FlowdroneConfig.model_validate(merged)
    except ValidationError as exc:
        raise ConfigError(_format_errors(exc, sources)) from None


def add_config_arguments(parser: Any) -> None:
    """``--config FILE`` and ``--set KEY=VALUE`` (repeatable) on an argparse parser: what
    :func:`load_config` takes as ``args.config`` and ``args.overrides``."""
    parser.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="FILE",
        help="TOML file (or profile name: px4-defaults) over the defaults; repeatable",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        dest="overrides",
        help="override one field, e.g. vehicle.mass_kg=1.9; repeatable",
    )
