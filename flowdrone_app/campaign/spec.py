"""The campaign file: a TOML description of many flights, validated and expanded into a flight list.

A campaign names a mission, the controllers (or named groups of one controller with their own
settings), the seeds and, optionally, gust directions, injected faults, named conditions (each a list
of overrides), configuration applied to every flight and randomized sweeps. :func:`load_campaign`
validates the file (any problem raises :class:`ConfigError` naming the file, the field and the value)
and :func:`expand` turns it into the same ordered list of :class:`FlightSpec` every time, each with a
stable id such as ``wind-aware_d000_s03`` (``wind-aware_d000_cgust-3_s03`` under a condition).

The format is documented in docs/CAMPAIGNS.md and in missions/campaigns/paper.toml.
"""

from __future__ import annotations

import hashlib
import json
import re
import zlib
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, model_validator

from flowdrone_app.config.loader import PROFILES, ConfigError, load_config, parse_override, parse_toml_text
from flowdrone_app.core.controllers import AUTOPILOT_HOLD, CONTROLLERS
from flowdrone_app.core.faults import (
    POLICY_CONTROLLERS,
    Fault,
    FaultSpecError,
    never_fires_for,
    never_fires_in,
)
from flowdrone_app.flight_setup import build_controller
from flowdrone_app.models.policy import PolicyError
from flowdrone_app.config.models import FlowdroneConfig

FORMAT_VERSION = 1
# the flight controllers ``flowdrone fly`` knows: one list for the application and the campaigns
KNOWN_CONTROLLERS: tuple[str, ...] = (*CONTROLLERS, AUTOPILOT_HOLD)
KNOWN_MISSIONS = ("hover-gust",)
SWEPT_DIRECTION_KEY = "mission.direction_deg"
_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]*$"
_CONDITION_NAME = r"^[A-Za-z0-9._-]+$"
CONDITION_NAME_MAX = 40  # it is part of every flight id and folder name
_SHORT_SWEEP_KEYS = {"peak_speed_m_s": "mission.peak_speed_m_s", "direction_deg": SWEPT_DIRECTION_KEY}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


MAX_SEED = 2**63 - 1  # sim.seed's range, as flowdrone fly --seed bounds it
MAX_SEEDS = 10_000  # seeds per campaign: 10 000 flights of each group and condition is weeks of flying
MAX_FLIGHTS = 100_000  # flights per campaign, all groups, directions, faults and conditions together


class SeedRange(_Strict):
    """``seeds = { count = 10, first = 100 }``: seeds first, first + 1, ..., first + count - 1."""

    count: int = Field(gt=0, le=MAX_SEEDS)
    first: int = Field(0, ge=0)

    @model_validator(mode="after")
    def _last_in_range(self) -> SeedRange:
        if self.first + self.count - 1 > MAX_SEED:
            raise ValueError(f"the last seed ({self.first + self.count - 1}) is above {MAX_SEED}")
        return self


class UniformRange(_Strict):
    """``key = [low, high]`` in ``[sweep]``: one value drawn uniformly per seed (integers for int fields)."""

    low: float
    high: float


class Choice(_Strict):
    """``key = { choice = [a, b, c] }`` in ``[sweep]``: one of the values, drawn per seed."""

    choice: list[float | int | bool | str] = Field(min_length=1)


class GroupSpec(_Strict):
    """``[groups.NAME]``: settings of one group of flights; ``controller`` defaults to NAME."""

    controller: str | None = None
    config: list[str] = Field(default_factory=list)
    overrides: list[str] = Field(default_factory=list)
    policy: str | None = None
    wind_source: Literal["sensor", "truth"] | None = None


def _seeds_tag(value: Any) -> str:
    return "<list>" if isinstance(value, list) else "<range>"


def _sweep_tag(value: Any) -> str:
    return "<choice>" if isinstance(value, Mapping) and "choice" in value else "<range>"


def _range_from_list(dotted: str, value: Any) -> Any:
    if isinstance(value, list):
        if len(value) != 2:
            raise ValueError(f"sweep.{dotted} = {value!r}: a range is [low, high], got {len(value)} values")
        return {"low": value[0], "high": value[1]}
    if isinstance(value, Mapping):
        return value
    raise ValueError(f"sweep.{dotted} = {value!r}: a sweep value is [low, high] or {{ choice = [...] }}")


SeedsField = Annotated[
    Annotated[
        list[Annotated[int, Field(ge=0, le=MAX_SEED)]],
        Field(min_length=1, max_length=MAX_SEEDS),
        Tag("<list>"),
    ]
    | Annotated[SeedRange, Tag("<range>")],
    Discriminator(_seeds_tag),
]
SweepValue = Annotated[
    Annotated[UniformRange, Tag("<range>")] | Annotated[Choice, Tag("<choice>")],
    Discriminator(_sweep_tag),
]


class Px4CampaignOptions(_Strict):
    """``[px4]`` of a ``backend = "px4-sitl"`` campaign: how PX4 SITL and its simulator bridge run."""

    speed_factor: float = Field(4.0, ge=0.5, le=10.0, description="PX4_SIM_SPEED_FACTOR")
    sensor_noise: float = Field(1.0, ge=0.0, le=10.0, description="the bridge's sensor errors times this")
    gps_wander_m: float | None = Field(None, ge=0.0, le=5.0, description="None: Gazebo Classic's GPS (mm)")
    build: str | None = Field(
        None, description="the PX4 SITL build folder (default: FLOWDRONE_PX4_BUILD, ...)"
    )


class CampaignSpec(_Strict):
    """The campaign file as written (before expansion)."""

    backend: Literal["sim", "px4-sitl"] = Field(
        "sim",
        description="sim: the lockstep simulator; px4-sitl: every flight through PX4 SITL with FlowDrone's "
        "vehicle as its simulator (one flight at a time)",
    )
    px4: Px4CampaignOptions | None = None

    name: str = Field(pattern=_NAME)
    description: str = ""
    mission: str = "hover-gust"
    controllers: list[str] = Field(min_length=1)
    seeds: SeedsField
    directions_deg: list[float] | None = Field(None, min_length=1)
    faults: list[str] | None = Field(
        None,
        min_length=1,
        description='injected faults, each flown by every group: "none" or TARGET:TYPE@T:S',
    )
    conditions: dict[str, list[str]] | None = Field(
        None,
        min_length=1,
        description="named conditions, each a list of overrides; every group flies every condition",
    )
    config: list[str] = Field(default_factory=list)
    overrides: list[str] = Field(default_factory=list)
    wind_source: Literal["sensor", "truth"] = "sensor"
    seed: int = Field(0, ge=0, description="the campaign seed: the sweeps' draws come from it")
    groups: dict[str, GroupSpec] = Field(default_factory=dict)
    sweep: dict[str, SweepValue] = Field(default_factory=dict)

    @property
    def seed_list(self) -> list[int]:
        if isinstance(self.seeds, SeedRange):
            return list(range(self.seeds.first, self.seeds.first + self.seeds.count))
        return list(self.seeds)


@dataclass(frozen=True)
class FlightSpec:
    """One flight of a campaign, fully resolved: what a worker needs to fly it with ``fly_sync``."""

    id: str
    group: str
    controller: str
    mission: str
    seed: int
    direction_deg: float  # the gust direction this flight flies (drawn, when swept)
    direction_label: str  # "d000"; "drnd" when the direction is swept
    config_files: tuple[str, ...]
    overrides: tuple[str, ...]
    policy: str | None
    wind_source: str
    sweep: dict[str, Any] = field(default_factory=dict)
    config_sha256: str = ""  # of the resolved configuration: a resumed flight must match it
    faults: tuple[str, ...] = ()  # injected on purpose (``flowdrone fly --inject-fault``)
    fault_label: str = ""  # "fnone", "fmast2-stuck": in the id when the campaign injects faults
    condition: str = ""  # the [conditions] name ("" without conditions); its overrides are in overrides
    backend: str = "sim"  # "px4-sitl": through PX4 SITL on FlowDrone's simulator (``px4`` says how)
    px4: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["config_files"] = list(self.config_files)
        out["overrides"] = list(self.overrides)
        out["faults"] = list(self.faults)
        if not self.condition:  # a flight of a campaign without conditions is recorded as before
            del out["condition"]
        if self.backend == "sim":  # so is a flight of the lockstep simulator
            del out["backend"], out["px4"]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FlightSpec:
        d = dict(data)
        d["config_files"] = tuple(d.get("config_files", ()))
        d["overrides"] = tuple(d.get("overrides", ()))
        d["faults"] = tuple(d.get("faults", ()))
        names = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in d.items() if k in names})

    def load_config(self) -> FlowdroneConfig:
        return load_config(self.config_files, self.overrides)

    def parsed_faults(self) -> tuple[Fault, ...]:
        return tuple(Fault.parse(f) for f in self.faults)


@dataclass(frozen=True)
class Campaign:
    spec: CampaignSpec
    source: Path  # the campaign file
    flights: tuple[FlightSpec, ...]
    # (group, fault, why): the drills not flown by a group because they cannot fire in its flights
    skipped: tuple[tuple[str, str, str], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        spec = self.spec.model_dump(mode="json")
        if spec.get("conditions") is None:  # a campaign without conditions is recorded as before
            spec.pop("conditions", None)
        out = {
            "format_version": FORMAT_VERSION,
            "source": str(self.source),
            "spec": spec,
        }
        if self.skipped:  # a campaign without skipped drills is recorded as before
            out["skipped_drills"] = [{"group": g, "fault": f, "why": w} for g, f, w in self.skipped]
        return out


# --- reading and validating -------------------------------------------------------------------------


def _flatten_sweep(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``[sweep] sim.drag_scale = [..]`` parses as nested tables; flatten them back into dotted keys."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and "choice" not in value:
            out.update(_flatten_sweep(value, f"{dotted}."))
        else:
            out[_SHORT_SWEEP_KEYS.get(dotted, dotted)] = _range_from_list(dotted, value)
    return out


def _format_validation(exc: ValidationError, source: str) -> str:
    lines = []
    for err in exc.errors():
        loc = [str(p) for p in err["loc"] if not str(p).startswith("<")]
        dotted = ".".join(loc) or "(top level)"
        msg = "unknown field" if err["type"] == "extra_forbidden" else err["msg"]
        value = err.get("input")
        shown = "" if isinstance(value, dict) else f" = {value!r}"
        lines.append(f"{source}: {dotted}{shown}: {msg}")
    return "invalid campaign:\n  " + "\n  ".join(lines)


def parse_campaign(data: Mapping[str, Any], source: str) -> CampaignSpec:
    """Validate the campaign's structure; :class:`ConfigError` names the file, the field and the value."""
    raw = dict(data)
    if isinstance(raw.get("sweep"), Mapping):
        try:
            raw["sweep"] = _flatten_sweep(raw["sweep"])
        except ValueError as exc:
            raise ConfigError(f"invalid campaign:\n  {source}: {exc}") from None
    try:
        spec = CampaignSpec.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_format_validation(exc, source)) from None
    _check_semantics(spec, source)
    return spec


def _field_annotation(dotted: str) -> Any:
    """The annotation of a configuration field such as ``sim.drag_scale``; KeyError when there is none."""
    model: Any = FlowdroneConfig
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        fields = getattr(model, "model_fields", None)
        if fields is None or part not in fields:
            raise KeyError(dotted)
        ann = fields[part].annotation
        if i == len(parts) - 1:
            return ann
        model = ann
    raise KeyError(dotted)


def _fail(source: str, where: str, value: Any, why: str) -> None:
    raise ConfigError(f"invalid campaign:\n  {source}: {where} = {value!r}: {why}")


def _check_names(spec: CampaignSpec, source: str) -> None:
    if spec.mission not in KNOWN_MISSIONS:
        _fail(source, "mission", spec.mission, f"unknown mission; known: {', '.join(KNOWN_MISSIONS)}")
    seen: set[str] = set()
    for i, name in enumerate(spec.controllers):
        if name in seen:
            _fail(source, f"controllers.{i}", name, "listed twice")
        seen.add(name)
        if not re.match(_NAME, name):
            _fail(source, f"controllers.{i}", name, "a group name is letters, digits, '_', '-', '.'")
        group = spec.groups.get(name)
        controller = (group.controller if group else None) or name
        if controller not in KNOWN_CONTROLLERS:
            where = f"groups.{name}.controller" if group and group.controller else f"controllers.{i}"
            why = f"unknown controller; known: {', '.join(KNOWN_CONTROLLERS)} (or a [groups.NAME] table)"
            _fail(source, where, controller, why)
    for name in spec.groups:
        if name not in seen:
            _fail(source, f"groups.{name}", name, "defined but not listed in controllers")


def _check_sweep(spec: CampaignSpec, source: str) -> None:
    for key, value in spec.sweep.items():
        try:
            ann = _field_annotation(key)
        except KeyError:
            _fail(source, f"sweep.{key}", _sweep_shown(value), "not a configuration field")
        if isinstance(value, UniformRange):
            if value.low > value.high:
                _fail(source, f"sweep.{key}", [value.low, value.high], "low > high")
            if ann is bool:
                _fail(
                    source, f"sweep.{key}", [value.low, value.high], "a bool field takes { choice = [...] }"
                )
    if SWEPT_DIRECTION_KEY in spec.sweep and spec.directions_deg is not None:
        _fail(
            source,
            "directions_deg",
            spec.directions_deg,
            "give directions_deg or sweep a direction, not both",
        )


def _sweep_shown(value: UniformRange | Choice) -> Any:
    return [value.low, value.high] if isinstance(value, UniformRange) else {"choice": value.choice}


def _check_semantics(spec: CampaignSpec, source: str) -> None:
    _check_names(spec, source)
    seeds = spec.seed_list
    if len(set(seeds)) != len(seeds):
        _fail(source, "seeds", seeds, "a seed is listed twice")
    if spec.directions_deg is not None:
        labels = [direction_label(d) for d in spec.directions_deg]
        if len(set(labels)) != len(labels):
            _fail(source, "directions_deg", spec.directions_deg, "two directions give the same id")
    _check_sweep(spec, source)
    labels: dict[str, str] = {}
    for i, text in enumerate(spec.faults or []):
        try:
            label = fault_label(text)
        except FaultSpecError as exc:
            _fail(source, f"faults.{i}", text, str(exc))
        if label in labels:
            _fail(source, f"faults.{i}", text, f"same target and type as {labels[label]!r}: one per campaign")
        labels[label] = text
    _check_conditions(spec, source)
    overrides = [("overrides", spec.overrides)]
    overrides += [(f"groups.{n}.overrides", g.overrides) for n, g in spec.groups.items()]
    for where, items in overrides:
        for i, text in enumerate(items):
            try:
                parse_override(text)
            except ConfigError as exc:
                _fail(source, f"{where}.{i}", text, str(exc))


def override_key(text: str) -> str:
    """The dotted field an override sets: ``"sim.drag_scale = 0.7"`` -> ``sim.drag_scale``."""
    return ".".join(k.strip() for k in text.split("=", 1)[0].split("."))


def _check_conditions(spec: CampaignSpec, source: str) -> None:
    """Names usable in ids and folders (unique even to a case-blind file system), overrides well formed,
    and none that a later step would silently overwrite (directions_deg, the sweep)."""
    folded: dict[str, str] = {}
    for name, items in (spec.conditions or {}).items():
        if not re.match(_CONDITION_NAME, name):
            _fail(source, "conditions", name, "a condition name is letters, digits, '.', '_', '-'")
        if len(name) > CONDITION_NAME_MAX:
            _fail(source, "conditions", name, f"a condition name is at most {CONDITION_NAME_MAX} characters")
        if name.lower() in folded:
            _fail(source, "conditions", name, f"the same name as {folded[name.lower()]!r} but for case")
        folded[name.lower()] = name
        for i, text in enumerate(items):
            where = f"conditions.{name}.{i}"
            try:
                parse_override(text)
            except ConfigError as exc:
                _fail(source, where, text, str(exc))
            key = override_key(text)
            if key == SWEPT_DIRECTION_KEY and spec.directions_deg is not None:
                _fail(source, where, text, "a condition sets the direction, or directions_deg does: not both")
            if key in spec.sweep:
                _fail(source, where, text, f"sweep.{key} is drawn after the condition and would replace it")


def load_campaign(path: str | Path) -> Campaign:
    """Read, validate and expand a campaign file; any problem raises :class:`ConfigError`."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"campaign file {str(path)!r} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    data = parse_toml_text(text, str(path))
    spec = parse_campaign(data, str(path))
    skipped: list[tuple[str, str, str]] = []
    flights = expand(spec, path, skipped)
    return Campaign(spec, path, flights, tuple(skipped))


# --- expansion --------------------------------------------------------------------------------------


def direction_label(direction_deg: float) -> str:
    """``0`` -> ``d000``, ``90`` -> ``d090``, ``22.5`` -> ``d022p5`` (stable, sortable, file-name safe)."""
    d = float(direction_deg)
    if d == round(d):
        return f"d{round(d):03d}"
    return "d" + f"{d:05.1f}".replace(".", "p").replace("-", "m")


def flight_id(group: str, dir_label: str, seed: int, fault: str = "", condition: str = "") -> str:
    """``GROUP_dDDD[_fTARGET-TYPE][_cCONDITION]_sSS``: ``wind-aware_d000_cgust-3_s03``."""
    parts = [group, dir_label, fault, f"c{condition}" if condition else ""]
    return "_".join(p for p in parts if p) + f"_s{seed:02d}"


# the condition in a flight id, for a folder without its flight.json: what precedes "_sSS" is the direction
# label, or a fault label, unless the campaign has conditions
_ID_CONDITION = re.compile(r"_(?:drnd|d[m-]?\d+(?:p\d+)?)(?:_f[a-z0-9-]+)?_c([A-Za-z0-9._-]+)_s\d+$")


def condition_of_id(flight_id_: str) -> str:
    """The condition named in a flight id (``""`` when it names none)."""
    m = _ID_CONDITION.search(flight_id_)
    return m.group(1) if m else ""


def fault_label(text: str) -> str:
    """``none`` -> ``fnone``, ``mast2:stuck@14:5`` -> ``fmast2-stuck`` (FaultSpecError when not a fault)."""
    if text == "none":
        return "fnone"
    f = Fault.parse(text)
    return f"f{f.target}-{f.kind}"


def _resolve_file(spec: str, base: Path) -> str:
    if spec in PROFILES:
        return spec
    p = Path(spec)
    return str(p if p.is_absolute() else (base / p).resolve())


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    return json.dumps(str(value))


def draw_sweep(spec: CampaignSpec, seed: int) -> dict[str, Any]:
    """The swept values of ``seed``: the same for every group and direction of that seed.

    Each field has its own generator seeded from (campaign seed, flight seed, the field's name), so adding
    a field to the sweep leaves the other fields' draws unchanged.
    """
    out: dict[str, Any] = {}
    for key in sorted(spec.sweep):
        value = spec.sweep[key]
        rng = np.random.default_rng([spec.seed, seed, zlib.crc32(key.encode())])
        if isinstance(value, Choice):
            out[key] = value.choice[int(rng.integers(len(value.choice)))]
        elif _field_annotation(key) is int:
            out[key] = int(rng.integers(round(value.low), round(value.high) + 1))
        else:
            out[key] = float(rng.uniform(value.low, value.high))
    return out


def config_sha256(config: FlowdroneConfig | Mapping[str, Any]) -> str:
    """A short hash of a resolved configuration (or of its JSON dump, as a flight log's sidecar holds it)."""
    data = config.model_dump(mode="json") if isinstance(config, FlowdroneConfig) else config
    text = json.dumps(data, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _group_settings(spec: CampaignSpec, group: str, base: Path) -> tuple[str, tuple[str, ...], list[str]]:
    g = spec.groups.get(group) or GroupSpec()
    files = tuple(_resolve_file(f, base) for f in (*spec.config, *g.config))
    return g.controller or group, files, [*spec.overrides, *g.overrides]


def _check_group_policy(source: str, group: str, controller: str, given: Any, policy: str) -> None:
    """A group's policy folder loads as its controller would load it, before any flight is flown."""
    where = f"groups.{group}.policy"
    if controller not in POLICY_CONTROLLERS:
        _fail(source, where, given, f"the {controller} controller flies no learned policy")
    if not Path(policy).is_dir():
        _fail(source, where, given, f"no policy directory {policy}")
    try:  # every check the flight makes of it (layout, prior, scales, weights), as the flight makes them
        build_controller(controller, FlowdroneConfig(), Path(policy))
    except PolicyError as exc:
        _fail(source, where, given, f"not a usable policy: {exc}")


def expand(
    spec: CampaignSpec, source: Path, skipped: list[tuple[str, str, str]] | None = None
) -> tuple[FlightSpec, ...]:
    """Every flight, in order: group, direction, fault, condition, seed. Each configuration is validated.

    A drill that cannot fire in a flight (it starts after the mission's end, or the loop watchdog's in
    virtual time) fails the campaign; one the group's controller lacks the target of (policy:* for the
    baseline) is not flown for that group, and is named in ``skipped``.

    A flight's overrides, later wins: the campaign's, the group's, the condition's, the direction, the
    sweep's draws (a condition may set the direction only without directions_deg: _check_conditions).
    """
    base = source.parent
    directions: list[float | None] = list(spec.directions_deg) if spec.directions_deg is not None else [None]
    fault_list: list[str | None] = list(spec.faults) if spec.faults is not None else [None]
    conditions: list[tuple[str, list[str]]] = list((spec.conditions or {"": []}).items())
    total = len(spec.controllers) * len(directions) * len(fault_list) * len(conditions) * len(spec.seed_list)
    if total > MAX_FLIGHTS:
        _fail(
            str(source),
            "seeds",
            spec.seeds if isinstance(spec.seeds, SeedRange) else f"{len(spec.seed_list)} seeds",
            f"{total} flights (groups x directions x faults x conditions x seeds): a campaign is at most "
            f"{MAX_FLIGHTS}",
        )
    flights: list[FlightSpec] = []
    configs: dict[tuple[tuple[str, ...], tuple[str, ...]], FlowdroneConfig] = {}
    for group in spec.controllers:
        controller, files, overrides = _group_settings(spec, group, base)
        g = spec.groups.get(group) or GroupSpec()
        policy = _resolve_file(g.policy, base) if g.policy else None
        if policy is not None:
            _check_group_policy(str(source), group, controller, g.policy, policy)
        for direction, fault, (condition, cond_overrides), seed in (
            (d, f, c, s) for d in directions for f in fault_list for c in conditions for s in spec.seed_list
        ):
            swept = draw_sweep(spec, seed)
            ov = [*overrides, *cond_overrides]
            if direction is not None:
                ov.append(f"mission.direction_deg={direction!r}")
            ov += [f"{k}={_toml_value(v)}" for k, v in swept.items()]
            key = (files, tuple(ov))
            if key not in configs:
                try:
                    configs[key] = load_config(files, ov)
                except ConfigError as exc:
                    where = f"conditions.{condition}: " if condition else ""
                    raise ConfigError(f"{source}: {where}group {group!r}, seed {seed}: {exc}") from None
            cfg = configs[key]
            if fault not in (None, "none"):
                drill = Fault.parse(str(fault))
                why = never_fires_in(drill, cfg.mission.duration_s, virtual_clock=spec.backend == "sim")
                if why:
                    i = list(spec.faults or []).index(fault)
                    _fail(str(source), f"faults.{i}", fault, why)
                why = never_fires_for(drill, controller)
                if why:
                    if skipped is not None and (group, str(fault), why) not in skipped:
                        skipped.append((group, str(fault), why))
                    continue
            label = "drnd" if SWEPT_DIRECTION_KEY in swept else direction_label(cfg.mission.direction_deg)
            flabel = fault_label(fault) if fault is not None else ""
            flights.append(
                FlightSpec(
                    id=flight_id(group, label, seed, flabel, condition),
                    group=group,
                    controller=controller,
                    mission=spec.mission,
                    seed=seed,
                    direction_deg=float(cfg.mission.direction_deg),
                    direction_label=label,
                    config_files=files,
                    overrides=tuple(ov),
                    policy=policy,
                    wind_source=g.wind_source or spec.wind_source,
                    sweep=swept,
                    config_sha256=config_sha256(cfg),
                    faults=() if fault in (None, "none") else (str(fault),),
                    fault_label=flabel,
                    condition=condition,
                    backend=spec.backend,
                    px4=None
                    if spec.backend == "sim"
                    else (spec.px4 or Px4CampaignOptions()).model_dump(mode="json"),
                )
            )
    return tuple(flights)
