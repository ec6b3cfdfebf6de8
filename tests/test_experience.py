"""common/experience.py: the fields that define experience, their fingerprint, and the
check that names what differs."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest

from sguide.common.config import (
    Config,
    ConfigError,
    _field,
    apply_overrides,
    check_value,
    load_config,
    to_dict,
)
from sguide.common.experience import (
    EXPERIENCE_FIELDS,
    FINGERPRINT_LEN,
    SENSOR_FIELDS_OUTSIDE,
    Experience,
    check_same,
    differences,
    fingerprint_problem,
)

SENSOR_PREFIXES = ("sim.laser_", "sim.depth_", "sim.camera_")


def all_fields() -> list[str]:
    return [
        f"{sec.name}.{f.name}"
        for sec in dataclasses.fields(Config)
        for f in dataclasses.fields(sec.default_factory())
    ]


def changed(name: str, cfg: Config) -> object:
    """Another value of field `name` than cfg's that the field's own check accepts."""
    section, _, key = name.partition(".")
    value = getattr(getattr(cfg, section), key)
    cls = type(getattr(cfg, section))
    check = _field(cls, key).metadata.get("check")
    if getattr(check, "choices", None):
        options = [c for c in check.choices if c != value]
    elif isinstance(value, bool):
        options = [not value]
    elif isinstance(value, int):
        options = [value + 1, value - 1]
    elif isinstance(value, float):
        options = [value * 0.5, value + 0.05, value - 0.05, value * 1.5]
    elif isinstance(value, list):
        options = [list(reversed(value))]
    else:
        raise AssertionError(f"no other value for {name} = {value!r}")
    for option in options:
        if option == value:
            continue
        try:
            check_value(cls, section, key, option, "test")
        except ConfigError:
            continue
        return option
    raise AssertionError(f"no valid other value for {name} = {value!r}")


def test_the_list_names_real_config_fields_once() -> None:
    known = set(all_fields())
    assert len(set(EXPERIENCE_FIELDS)) == len(EXPERIENCE_FIELDS)
    assert set(EXPERIENCE_FIELDS) <= known, set(EXPERIENCE_FIELDS) - known
    assert set(SENSOR_FIELDS_OUTSIDE) <= known and not set(SENSOR_FIELDS_OUTSIDE) & set(
        EXPERIENCE_FIELDS
    )


def test_every_sensor_field_is_placed_in_or_out_of_experience() -> None:
    """A new sim.laser_* / depth_* / camera_* field must be put in EXPERIENCE_FIELDS (it
    changes what an observation means) or in SENSOR_FIELDS_OUTSIDE (realism noise only)."""
    sensor = [n for n in all_fields() if n.startswith(SENSOR_PREFIXES)]
    unplaced = [n for n in sensor if n not in EXPERIENCE_FIELDS + SENSOR_FIELDS_OUTSIDE]
    assert not unplaced, f"add these to EXPERIENCE_FIELDS or SENSOR_FIELDS_OUTSIDE: {unplaced}"
    assert {"sim.laser_rays", "sim.laser_scale", "sim.laser_beams"} <= set(EXPERIENCE_FIELDS)


@pytest.mark.parametrize("name", EXPERIENCE_FIELDS)
def test_changing_any_field_changes_the_fingerprint_and_names_that_field(name: str) -> None:
    base = Config()
    other = Config()
    section, _, key = name.partition(".")
    setattr(getattr(other, section), key, changed(name, base))
    mine, theirs = Experience.of(base), Experience.of(other)
    assert mine.fingerprint != theirs.fingerprint
    assert (
        len(theirs.fingerprint) == FINGERPRINT_LEN
        and fingerprint_problem(theirs.fingerprint) is None
    )
    (line,) = differences(mine.values, theirs.values)
    assert line.startswith(f"{name} (here ")
    # A file made with the other value is refused naming it, and the --set the error
    # gives makes this run agree with it.
    with pytest.raises(ValueError, match=re.escape(name)) as e:
        check_same(theirs, mine, "it was trained")
    fix = re.findall(r"--set (\S+)", str(e.value))
    fixed = Config()
    apply_overrides(fixed, fix)
    assert Experience.of(fixed) == theirs


def test_fields_outside_experience_leave_the_fingerprint_alone() -> None:
    base = Experience.of(Config())
    other = Config()
    other.sim.world, other.sim.max_steps, other.sim.laser_noise_std = "office", 50, 0.05
    other.ddpg.lr_actor, other.replay.capacity, other.actor.chunk = 3e-4, 5000, 10
    assert Experience.of(other) == base


def test_a_saved_config_reads_as_it_meant() -> None:
    cfg = Config()
    cfg.ddpg.n_step = 1
    assert Experience.saved(json.loads(json.dumps(to_dict(cfg)))) == Experience.of(cfg)
    # A file from before sim.laser_scale was trained on the linear scale (and one ray), even
    # on random worlds, where six rays are the default now.
    now = load_config(None, ["sim.world=random"])
    sections = to_dict(now)
    del sections["sim"]["laser_scale"], sections["sim"]["laser_rays"]
    old = Experience.saved(sections)
    assert set(d.split(" ")[0] for d in differences(Experience.of(now).values, old.values)) == {
        "sim.laser_scale",
        "sim.laser_rays",
    }


def test_values_are_canonical_whatever_their_source() -> None:
    """A float field set as an int, or a list from "a,b,c", is the same experience."""
    cfg = Config()
    apply_overrides(cfg, ["sim.laser_fov_deg=240", "switch.order=ddpg,pid,oa", "ddpg.gamma=0.99"])
    assert Experience.of(cfg) == Experience.of(Config())


@pytest.mark.parametrize("bad", ["abc", "0" * (FINGERPRINT_LEN + 1), "G" * FINGERPRINT_LEN, 7])
def test_fingerprint_problems_are_named(bad: object) -> None:
    assert fingerprint_problem(bad) is not None
