"""Loading a run's config and checking it: the `Config` of every section, the TOML file,
`section.key=value` overrides (a preset is a list of them), each value coerced to its
field's type and checked by the field's check, then the checks that relate fields; and
what a config saved before a field existed meant by leaving it out.

A run is configured by an optional TOML file (``--config run.toml``) whose tables are
named after `Config`'s sections, then by CLI overrides (``--set section.field=value``, or
the sub-command's own flags). Every error names the source (the file, "override", ...),
the section.key and the problem.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sguide.common.config.fields import ConfigError, split_override
from sguide.common.config.method import (
    ControllerConfig,
    DDPGConfig,
    ReplayConfig,
    SimConfig,
    SwitchConfig,
    TrainConfig,
)
from sguide.common.config.presets import RANDOM_WORLD_DEFAULTS
from sguide.common.config.services import (
    ActorServiceConfig,
    BusConfig,
    EvaluatorConfig,
    LearnerServiceConfig,
    ReplayServiceConfig,
    RouterConfig,
    UpConfig,
    VizConfig,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass
class Config:
    """Everything, by section. The TOML file's tables use these names."""

    sim: SimConfig = field(default_factory=SimConfig)
    controllers: ControllerConfig = field(default_factory=ControllerConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    switch: SwitchConfig = field(default_factory=SwitchConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    router: RouterConfig = field(default_factory=RouterConfig)
    replay_service: ReplayServiceConfig = field(default_factory=ReplayServiceConfig)
    learner: LearnerServiceConfig = field(default_factory=LearnerServiceConfig)
    actor: ActorServiceConfig = field(default_factory=ActorServiceConfig)
    evaluator: EvaluatorConfig = field(default_factory=EvaluatorConfig)
    up: UpConfig = field(default_factory=UpConfig)
    viz: VizConfig = field(default_factory=VizConfig)


# ----------------------------------------------------------------------------- loading


def _field_type(cls: type, name: str) -> Any:
    hints = typing.get_type_hints(cls)
    return hints[name]


def _coerce(value: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        return value
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(float(value)) if float(value).is_integer() else int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if typ is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            out = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if not math.isfinite(out):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return out
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if typ is list:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return list(value)
    return value


def set_value(cfg: Config, section: str, key: str, value: Any, source: str) -> None:
    sections = {f.name: f for f in dataclasses.fields(Config)}
    if section not in sections:
        raise ConfigError(f"{source}: unknown section [{section}] (known: {', '.join(sections)})")
    sub = getattr(cfg, section)
    names = {f.name for f in dataclasses.fields(sub)}
    if key not in names:
        raise ConfigError(
            f"{source}: unknown key {section}.{key} (known: {', '.join(sorted(names))})"
        )
    where = f"{source}: {section}.{key}"
    value = _coerce(value, _field_type(type(sub), key), where)
    check_value(type(sub), section, key, value, source)
    setattr(sub, key, value)


# ----------------------------------------------------------------------------- checks


def _field(section_cls: type, key: str) -> dataclasses.Field:
    return {f.name: f for f in dataclasses.fields(section_cls)}[key]


def choices_of(section_cls: type, key: str) -> tuple[str, ...]:
    """The allowed values of a one_of field, e.g. choices_of(DDPGConfig, "impl")."""
    return _field(section_cls, key).metadata["check"].choices


def check_value(section_cls: type, section: str, key: str, value: Any, source: str) -> None:
    """Run the check of field `key` of `section_cls` on `value`; ConfigError naming
    `source: section.key`, the problem and the value."""
    check = _field(section_cls, key).metadata.get("check")
    if check is None:
        return
    try:
        problem = check(value)
    except TypeError:  # set directly in Python to the wrong type (files and --set are coerced)
        problem = f"has the wrong type {type(value).__name__}"
    if problem:
        raise ConfigError(f"{source}: {section}.{key} {problem}, got {value!r}")


def check_section(obj: Any, section: str, source: str = "config") -> None:
    """The value check of every field of one section (e.g. cfg.viz, "viz")."""
    for f in dataclasses.fields(obj):
        check_value(type(obj), section, f.name, getattr(obj, f.name), source)


def check_sim(s: SimConfig, source: str = "config") -> None:
    """The sim section alone: its fields' checks and the checks between them (the env runs
    on a SimConfig of its own)."""
    check_section(s, "sim", source)
    _check_sim_pairs(s, source)


def _check_sim_pairs(s: SimConfig, source: str) -> None:
    if not s.v_min <= s.v_max:
        raise ConfigError(
            f"{source}: sim.v_min must be <= sim.v_max ({s.v_max!r}), got {s.v_min!r}"
        )
    if s.crash == "stall" and (s.train_crash_margin > 0 or s.train_margin_per_speed > 0):
        raise ConfigError(
            f"{source}: sim.crash = stall stops the robot at contact; it takes no training "
            f"margin (sim.train_crash_margin = {s.train_crash_margin!r}, "
            f"sim.train_margin_per_speed = {s.train_margin_per_speed!r} must be 0)"
        )
    if s.laser_spacing == "authors_gap" and (
        s.laser_beams % 2 or s.laser_raw_samples < s.laser_beams or s.laser_rays != 1
    ):
        raise ConfigError(
            f"{source}: sim.laser_spacing = authors_gap takes an even sim.laser_beams of at "
            f"most sim.laser_raw_samples ({s.laser_raw_samples!r}) and sim.laser_rays = 1, "
            f"got {s.laser_beams!r} beams and {s.laser_rays!r} rays"
        )
    if not s.camera_near < s.depth_range:
        raise ConfigError(
            f"{source}: sim.camera_near must be < sim.depth_range ({s.depth_range!r}), "
            f"got {s.camera_near!r}"
        )


def plain_engine_only(cfg: Config) -> list[str]:
    """The settings of `cfg` that only the plain (autograd) learner update computes."""
    out = []
    if cfg.switch.arch != "mlp":
        out.append(f"switch.arch = {cfg.switch.arch}")
    if cfg.switch.baseline_activation != "relu":
        out.append(f"switch.baseline_activation = {cfg.switch.baseline_activation}")
    if cfg.switch.baseline_hidden not in (0, cfg.switch.hidden):
        out.append(f"switch.baseline_hidden = {cfg.switch.baseline_hidden}")
    return out


def check_across_fields(cfg: Config, source: str = "config") -> None:
    """The checks that relate two or more fields; single values are checked by their fields."""
    sw = cfg.switch
    _check_sim_pairs(cfg.sim, source)
    missing = [n for n in sw.controllers if n not in sw.order]
    if missing:
        raise ConfigError(
            f"{source}: switch.order = {list(sw.order)!r} lacks controllers in play "
            f"(switch.controllers): {missing}"
        )
    if sw.kind == "fixed" and (
        len(sw.shares) != len(sw.controllers) or abs(sum(map(float, sw.shares)) - 1.0) > 1e-6
    ):
        raise ConfigError(
            f"{source}: switch.shares must give each of switch.controllers {list(sw.controllers)!r} "
            f"a probability, summing to 1, for switch.kind fixed; got {list(sw.shares)!r}"
        )
    plain_only = plain_engine_only(cfg)
    if plain_only and cfg.ddpg.impl == "fused":
        raise ConfigError(
            f"{source}: {', '.join(plain_only)} has no fused update; ddpg.impl must be plain "
            "or auto, got 'fused'"
        )
    if cfg.replay.capacity < cfg.ddpg.batch_size:
        raise ConfigError(
            f"{source}: replay.capacity must be at least ddpg.batch_size "
            f"({cfg.ddpg.batch_size!r}), got {cfg.replay.capacity!r}"
        )


def validate(cfg: Config, source: str = "config") -> Config:
    """Check every field's value, then the cross-field checks; ConfigError naming the key."""
    for sec in dataclasses.fields(Config):
        check_section(getattr(cfg, sec.name), sec.name, source)
    check_across_fields(cfg, source)
    cfg.controllers.kp = [float(v) for v in cfg.controllers.kp]  # "1" from --set, checked above
    return cfg


def read_toml(path: str | Path, error: type[ValueError], what: str) -> dict[str, Any]:
    """The TOML table in the `what` file at `path`; `error(...)` naming the file if it is
    missing, not text, or not valid TOML. Shared by run configs and world files."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: {what} not found")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise error(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise error(f"{p}: not a text file: {e}") from None


# ----------------------------------------------------------------------------- old files
# What a config saved before a field existed meant by leaving it out, where that differs
# from the field's default now (on its world: RANDOM_WORLD_DEFAULTS included): a policy
# file or checkpoint from before `sim.laser_scale` was trained on the linear scale, the only
# one there was; one from before `sim.laser_rays` on one ray per beam.
MEANT_BEFORE_THE_FIELD: dict[str, Any] = {"sim.laser_scale": "linear", "sim.laser_rays": 1}


def saved_value(sections: dict[str, Any], name: str) -> Any:
    """`section.key` of a config saved as JSON sections (`to_dict`): its value, else what
    leaving it out meant (MEANT_BEFORE_THE_FIELD), else the default now."""
    section, _, key = name.partition(".")
    table = sections.get(section) or {}
    if key in table:
        return table[key]
    if name in MEANT_BEFORE_THE_FIELD:
        return MEANT_BEFORE_THE_FIELD[name]
    return getattr(getattr(Config(), section), key)


def apply_overrides(cfg: Config, overrides: list[str]) -> set[str]:
    """Set each `section.key=value` on `cfg` (validated per field, not as a whole); the
    `section.key` names set."""
    keys = set()
    for item in overrides:
        parsed = split_override(item)
        if parsed is None:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        section, key, value = parsed
        set_value(cfg, section, key, value, "override")
        keys.add(f"{section}.{key}")
    return keys


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults (RANDOM_WORLD_DEFAULTS where sim.world = random), then the TOML file at
    `path`, then `section.key=value` overrides."""
    cfg = Config()
    source = "defaults"
    given: set[str] = set()
    if path is not None:
        source = str(path)
        for section, table in read_toml(path, ConfigError, "config file").items():
            if not isinstance(table, dict):
                raise ConfigError(f"{path}: top-level key {section!r} must be a table [{section}]")
            for key, value in table.items():
                set_value(cfg, section, key, value, source)
                given.add(f"{section}.{key}")
    given |= apply_overrides(cfg, overrides or [])
    if cfg.sim.world == "random":
        for name, value in RANDOM_WORLD_DEFAULTS.items():
            if name not in given:
                section, _, key = name.partition(".")
                set_value(cfg, section, key, value, "RANDOM_WORLD_DEFAULTS")
    return validate(cfg, source if not overrides else f"{source} + overrides")


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    return dataclasses.asdict(cfg)


def describe_config() -> str:
    """Every field with its default and help, for --help epilogs and the README."""
    lines = []
    for sec in dataclasses.fields(Config):
        sub = sec.default_factory()  # type: ignore[misc]
        lines.append(f"[{sec.name}]  {type(sub).__doc__.splitlines()[0]}")
        for f in dataclasses.fields(sub):
            lines.append(f"  {f.name} = {getattr(sub, f.name)!r}  # {f.metadata.get('help', '')}")
    return "\n".join(lines)
