"""World files: the shipped worlds, the loader's validation and the name/path resolver."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.world import (
    ROBOT_RADIUS,
    Box,
    WorldError,
    load_world,
    shipped_worlds,
)

VALID = """\
name = "t"
[arena]
size = [6.0, 4.0]
[[boxes]]
center = [2.0, 0.0]
size = [0.5, 1.0]
yaw = 0.3
[start]
pose = [0.0, 0.0]
[goals]
exclude_center = 1.0
clearance = 0.25
[sensor]
kind = "laser"
"""


def _write(tmp_path, text: str, name: str = "w.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_stage_world_matches_the_paper():
    w = resolve_world("stage")
    assert w.name == "stage" and w.sensor == "laser"
    assert w.arena_size == (8.0, 8.0)
    assert w.start == (0.0, 0.0) and w.start_yaw is None
    assert w.exclude_center == 2.0 and w.clearance == 0.25
    bars = sorted(
        (
            b.center[0] - b.size[0] / 2,
            b.center[0] + b.size[0] / 2,
            b.center[1] - b.size[1] / 2,
            b.center[1] + b.size[1] / 2,
        )
        for b in w.boxes
    )
    assert all(b.yaw == 0.0 for b in w.boxes)
    assert bars == sorted(
        [
            (-0.5, 0.5, 1.0, 1.5),
            (-0.5, 0.5, -1.5, -1.0),
            (-2.0, -1.5, -1.0, 1.0),
            (1.5, 2.0, -1.0, 1.0),
        ]
    )


def test_gazebo_world_is_a_cluttered_depth_room():
    w = resolve_world("gazebo")
    assert w.sensor == "depth"
    assert len(w.boxes) >= 10
    areas = {round(b.size[0] * b.size[1], 2) for b in w.boxes}
    assert len(areas) >= 4  # mixed sizes
    assert w.start == (0.0, 0.0)
    assert w.obstacle_distance(0.0, 0.0) > ROBOT_RADIUS
    # Enough free goal area: a good share of uniform points in the arena are allowed goals.
    rng = np.random.default_rng(0)
    hx, hy = w.half_extents
    pts = rng.uniform([-hx, -hy], [hx, hy], size=(4000, 2))
    assert np.mean([w.is_goal_allowed(x, y) for x, y in pts]) > 0.3


def test_resolver_names_paths_and_unknown(tmp_path):
    assert set(shipped_worlds()) >= {"stage", "gazebo"}
    path = _write(tmp_path, VALID)
    assert resolve_world(str(path)).name == "t"
    assert resolve_world(path).source == str(path)
    with pytest.raises(WorldError, match="stage") as err:
        resolve_world("no_such_world")
    assert "gazebo" in str(err.value)


def test_valid_file_defaults(tmp_path):
    w = load_world(_write(tmp_path, VALID))
    assert w.wall_thickness == 0.1 and w.wall_height == 0.5
    assert w.boxes[0].height == 0.5 and w.boxes[0].yaw == pytest.approx(0.3)
    assert w.start_yaw is None


def test_box_distance_matches_brute_force():
    box = Box(center=(1.0, -0.5), size=(1.2, 0.4), yaw=0.7)
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    # Dense points on the box outline, in world coordinates.
    t = np.linspace(-0.5, 0.5, 401)
    local = np.concatenate(
        [
            np.stack([t * 1.2, np.full_like(t, 0.2)], 1),
            np.stack([t * 1.2, np.full_like(t, -0.2)], 1),
            np.stack([np.full_like(t, 0.6), t * 0.4], 1),
            np.stack([np.full_like(t, -0.6), t * 0.4], 1),
        ]
    )
    outline = np.stack(
        [1.0 + c * local[:, 0] - s * local[:, 1], -0.5 + s * local[:, 0] + c * local[:, 1]], 1
    )
    rng = np.random.default_rng(1)
    for x, y in rng.uniform(-2, 3, size=(50, 2)):
        brute = np.min(np.hypot(outline[:, 0] - x, outline[:, 1] - y))
        d = box.distance(x, y)
        if d > 0:
            assert d == pytest.approx(brute, abs=2e-3)
    assert box.distance(1.0, -0.5) == 0.0


def _replace(old: str, new: str) -> str:
    assert old in VALID
    return VALID.replace(old, new)


_NO_SENSOR = VALID.replace('[sensor]\nkind = "laser"\n', "")
MALFORMED = [
    # (file text, key the message must name, problem it must state)
    (_replace('name = "t"\n', ""), "name", "missing"),
    (_replace('name = "t"', "name = 3"), "name", "string"),
    (_replace("size = [6.0, 4.0]", ""), "arena.size", "missing"),
    (_replace("size = [6.0, 4.0]", 'size = "big"'), "arena.size", "list"),
    (_replace("size = [6.0, 4.0]", "size = [6.0, 4.0, 1.0]"), "arena.size", "2 numbers, got 3"),
    (_replace("size = [6.0, 4.0]", "size = [-6.0, 4.0]"), "arena.size", "> 0"),
    (_replace("size = [6.0, 4.0]", "size = [6.0, true]"), "arena.size", "number"),
    (_replace("[arena]\n", "[arena]\ncolour = 1\n"), "arena.colour", "unknown key"),
    (_replace("[arena]\n", "[arena]\nwall_thickness = -0.1\n"), "arena.wall_thickness", "> 0"),
    (_replace('name = "t"\n', 'name = "t"\nextra = 1\n'), "extra", "unknown key"),
    (_replace("center = [2.0, 0.0]", "center = [2.0]"), "boxes[0].center", "2 numbers, got 1"),
    (_replace("center = [2.0, 0.0]", ""), "boxes[0].center", "missing"),
    (_replace("size = [0.5, 1.0]", "size = [0.0, 1.0]"), "boxes[0].size", "> 0"),
    (_replace("yaw = 0.3", 'yaw = "north"'), "boxes[0].yaw", "number"),
    (_replace("yaw = 0.3", "height = -1.0"), "boxes[0].height", "> 0"),
    (_replace("yaw = 0.3", "mass = 1.0"), "boxes[0].mass", "unknown key"),
    (_replace("center = [2.0, 0.0]", "center = [2.9, 0.0]"), "boxes[0]", "outside the arena"),
    (_replace("pose = [0.0, 0.0]", "pose = [2.0, 0.1]"), "start.pose", "obstacle boxes[0]"),
    (_replace("pose = [0.0, 0.0]", "pose = [2.95, 0.0]"), "start.pose", "of a wall"),
    (_replace("pose = [0.0, 0.0]", "pose = [0.0, 0.0]\nyaw = [1]"), "start.yaw", "number"),
    (_replace("[start]\npose = [0.0, 0.0]\n", ""), "start", "missing"),
    (_replace("exclude_center = 1.0\n", ""), "goals.exclude_center", "missing"),
    (_replace("clearance = 0.25", "clearance = -0.25"), "goals.clearance", ">= 0"),
    (_replace('kind = "laser"', 'kind = "sonar"'), "sensor.kind", "laser, depth"),
    (_replace('kind = "laser"', ""), "sensor.kind", "missing"),
    (_NO_SENSOR, "sensor", "missing table"),
    (
        _NO_SENSOR.replace('name = "t"', 'name = "t"\nsensor = "laser"'),
        "sensor",
        "expected a table",
    ),
    (_replace("[[boxes]]", "[[boxes]"), "TOML", "line 4"),
]


@pytest.mark.parametrize(
    "text, key, problem", MALFORMED, ids=[f"{k}-{i}" for i, (_, k, _) in enumerate(MALFORMED)]
)
def test_malformed_world_names_file_key_and_problem(tmp_path, text, key, problem):
    path = _write(tmp_path, text, "bad_world.toml")
    with pytest.raises(WorldError) as err:
        load_world(path)
    message = str(err.value)
    assert message.startswith(str(path))
    assert f": {key}:" in message or key == "TOML"
    assert problem in message


def test_missing_file_is_a_world_error(tmp_path):
    with pytest.raises(WorldError, match="not found"):
        load_world(tmp_path / "nope.toml")
    with pytest.raises(WorldError, match="nope.toml"):
        resolve_world(str(tmp_path / "nope.toml"))


def test_world_error_is_a_value_error():
    assert issubclass(WorldError, ValueError)
