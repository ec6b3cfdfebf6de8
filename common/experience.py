"""What experience means, in one place: the fields that define it and its fingerprint.

A transition, a switch episode or a set of weights means something only under the config
that made it: the reward constants, the discount and the n-step horizon, the observation's
layout and encoding (the sensors, the stack, the trail, the goal vector), the action bounds,
the control period and the networks' shape. Each process reads its own config, so they can
disagree while every array keeps its shape. `EXPERIENCE_FIELDS` lists those fields; an
`Experience` holds their values (as canonical JSON text) and a short hash of them, the
fingerprint, that every chunk, episode, weights message, checkpoint and policy file carries.
A receiver refuses what has another fingerprint; `differences` names the fields.

To add a field (a new sensor setting, say): put its ``section.key`` in `EXPERIENCE_FIELDS`.
A ``sim.laser_*``, ``sim.depth_*`` or ``sim.camera_*`` field must be in it or in
`SENSOR_FIELDS_OUTSIDE` (tests/test_experience.py checks), so a new sensor field is never
left out by accident. Adding a field changes every fingerprint: files of earlier versions
are compared by their saved config, field by field, not by their stamp.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import re
import typing
from dataclasses import dataclass
from typing import Any

from sguide.common.config import Config, saved_value

# Every field that defines what a transition, an episode or the networks' weights mean.
EXPERIENCE_FIELDS: tuple[str, ...] = (
    # the reward (Eq. 1) and what ends an episode as terminal (a discount of 0)
    "sim.reach_reward",
    "sim.crash_reward",
    "sim.time_penalty",
    "sim.reach_distance",
    "sim.train_crash_margin",
    "sim.train_margin_per_speed",
    "sim.progress_distance",
    "sim.progress_gamma",
    "sim.timeout_terminal",
    "sim.crash",
    "sim.stall_steps",
    "sim.stall_range",
    # the discount of each transition's bootstrap: gamma^m over the m <= n rewards it sums
    "ddpg.gamma",
    "ddpg.n_step",
    # the action: its bounds, and how long one is held
    "sim.v_min",
    "sim.v_max",
    "sim.w_max",
    "sim.control_dt",
    # the observation: the sensors and their encoding, the stack, the trail, the goal vector
    "sim.laser_beams",
    "sim.laser_fov_deg",
    "sim.laser_range",
    "sim.laser_rays",
    "sim.laser_scale",
    "sim.laser_spacing",
    "sim.laser_raw_samples",
    "sim.laser_height",
    "sim.depth_width",
    "sim.depth_height",
    "sim.depth_fov_deg",
    "sim.depth_range",
    "sim.camera_height",
    "sim.camera_near",
    "sim.stack",
    "sim.trail",
    "sim.trail_every",
    "sim.goal_observation",
    # the networks the weights fill: their shapes, and how the switch's outputs are read
    "ddpg.hidden",
    "switch.hidden",
    "switch.arch",
    "switch.baseline_activation",
    "switch.baseline_hidden",
    "switch.kind",
    "switch.order",
)

# Sensor fields that change how often a reading is disturbed, not what a reading means
# (the sim-to-real realism): two actors may differ in them and still share a replay.
SENSOR_FIELDS_OUTSIDE: tuple[str, ...] = (
    "sim.laser_noise_std",
    "sim.laser_no_return",
    "sim.laser_invalid",
)

FINGERPRINT_LEN = 12  # hex digits: the first 48 bits of a SHA-256
_FINGERPRINT = re.compile(f"[0-9a-f]{{{FINGERPRINT_LEN}}}")


def fingerprint_problem(text: object) -> str | None:
    """What is wrong with `text` as a fingerprint (FINGERPRINT_LEN lowercase hex digits), or
    None."""
    if not isinstance(text, str):
        return f"must be a string, got {type(text).__name__}"
    if not _FINGERPRINT.fullmatch(text):
        return f"must be {FINGERPRINT_LEN} hex digits, got {text[:40]!r} ({len(text)} characters)"
    return None


def _canonical(section: str, key: str, value: Any) -> str:
    """The value as JSON text, normalised by the field's declared type (so 240 and 240.0 of
    a float field, or a list read from "a,b", give the same text)."""
    typ = _field_types()[f"{section}.{key}"]
    if typ is float:
        value = float(value)
    elif typ is int:
        value = int(value)
    elif typ is bool:
        value = bool(value)
    elif typ is list:
        value = list(value)
    return json.dumps(value, sort_keys=True)


@functools.cache
def _field_types() -> dict[str, Any]:
    """``section.key`` -> the declared type of every config field."""
    out = {}
    for sec in dataclasses.fields(Config):
        hints = typing.get_type_hints(sec.default_factory)  # type: ignore[arg-type]
        out.update({f"{sec.name}.{name}": typ for name, typ in hints.items()})
    return out


def _hash(values: dict[str, str]) -> str:
    text = json.dumps(sorted(values.items()), separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:FINGERPRINT_LEN]


@dataclass(frozen=True)
class Experience:
    """The values of EXPERIENCE_FIELDS (``section.key`` -> canonical JSON text) and their
    fingerprint."""

    values: dict[str, str]
    fingerprint: str

    @classmethod
    def of(cls, cfg: Config) -> Experience:
        """The experience a process with config `cfg` makes and reads."""
        values = {}
        for name in EXPERIENCE_FIELDS:
            section, _, key = name.partition(".")
            values[name] = _canonical(section, key, getattr(getattr(cfg, section), key))
        return cls(values, _hash(values))

    @classmethod
    def saved(cls, sections: dict[str, Any]) -> Experience:
        """The experience of a config saved as JSON sections (`config.to_dict`, in a
        checkpoint or policy file), a field it lacks read as what leaving it out meant
        (`config.saved_value`)."""
        values = {}
        for name in EXPERIENCE_FIELDS:
            section, _, key = name.partition(".")
            values[name] = _canonical(section, key, saved_value(sections, name))
        return cls(values, _hash(values))

    @classmethod
    def announced(cls, values: dict[str, str]) -> Experience:
        """The experience another process announced (its values, as sent)."""
        return cls(dict(values), _hash(values))


def differences(mine: dict[str, str], theirs: dict[str, str]) -> list[str]:
    """The fields two experiences differ in, each as ``name (here X, there Y)``; a field one
    of them lacks (another version's list) reads as "-"."""
    out = []
    for name in sorted(set(mine) | set(theirs)):
        here, there = mine.get(name, "-"), theirs.get(name, "-")
        if here != there:
            out.append(f"{name} (here {here}, there {there})")
    return out


def setting(text: str) -> str:
    """A canonical JSON value as `--set` takes it: a list as a,b,c, a string bare."""
    value = json.loads(text)
    if isinstance(value, list):
        return ",".join(str(v) for v in value)
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def check_same(saved: Experience, now: Experience, what: str) -> None:
    """ValueError naming each field `saved` (a file's: a checkpoint, a policy file) differs
    in from `now` (this run's config), and the overrides that make them agree; `what` says
    what the file was made of ("trained", "its transitions were made")."""
    differ = [n for n in EXPERIENCE_FIELDS if saved.values.get(n) != now.values.get(n)]
    if not differ:
        return
    was = "; ".join(f"{n} was {saved.values[n]}, now {now.values[n]}" for n in differ)
    fix = " ".join(f"--set {n}={setting(saved.values[n])}" for n in differ)
    raise ValueError(
        f"{what} with other experience (fingerprint {saved.fingerprint}, this run's "
        f"{now.fingerprint}): {was}; to use it as it was made: {fix}"
    )
