"""World files: TOML descriptions of a walled arena with box obstacles (docs/worlds.md).

```toml
name = "stage"
[arena]
size = [8.0, 8.0]          # metres, centred at the origin; walls on the border
wall_thickness = 0.1       # optional (default 0.1), walls lie outside `size`
wall_height = 0.5          # optional (default 0.5)
[[boxes]]                  # zero or more
center = [0.0, 1.25]
size = [1.0, 0.5]          # x, y extent before rotation
yaw = 0.0                  # optional, radians (default 0)
height = 0.5               # optional, metres (default 0.5)
[start]
pose = [0.0, 0.0]          # x, y
yaw = 0.0                  # optional: heading random when absent
[goals]
exclude_center = 2.0       # no goals with |x| < 2 and |y| < 2
clearance = 0.25           # metres from any box or wall
area = [-4.0, -4.0, 4.0, 4.0]  # optional: goals only in [x_min, y_min, x_max, y_max]
[sensor]
kind = "laser"             # laser | depth
```

`load_world(path)` validates every field and raises `WorldError` (a ValueError) naming the
file, the key and the problem. `resolve_world(name_or_path)` (common/sim/resolve.py) takes a shipped name, a path, or
"random" (generated worlds, common/sim/worldgen.py). `world_to_toml(world)` writes the format.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sguide.common.config import read_toml

WORLDS_DIR = Path(__file__).resolve().parent / "worlds"
# `--world random`: procedurally generated worlds, a new one every few episodes (env.py).
RANDOM_WORLD = "random"
SENSOR_KINDS = ("laser", "depth")

# Kobuki base radius (m): the start pose must leave the whole footprint free.
ROBOT_RADIUS = 0.176


class WorldError(ValueError):
    """A bad world file: the message names the file, the key and the problem."""


@dataclass(frozen=True)
class Box:
    """An upright box obstacle: centre (x, y), full extents (sx, sy), yaw, height (m)."""

    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0
    height: float = 0.5

    def corners(self) -> list[tuple[float, float]]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hx, hy = self.size[0] / 2, self.size[1] / 2
        return [
            (self.center[0] + c * px - s * py, self.center[1] + s * px + c * py)
            for px, py in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))
        ]

    def distance(self, x: float, y: float) -> float:
        """Euclidean distance from (x, y) to the box footprint; 0 inside it."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = x - self.center[0], y - self.center[1]
        px, py = c * dx + s * dy, -s * dx + c * dy
        ox = max(abs(px) - self.size[0] / 2, 0.0)
        oy = max(abs(py) - self.size[1] / 2, 0.0)
        return math.hypot(ox, oy)


@dataclass(frozen=True)
class World:
    """A parsed, validated world file."""

    name: str
    source: str  # the file it came from
    arena_size: tuple[float, float]
    boxes: tuple[Box, ...]
    start: tuple[float, float]
    start_yaw: float | None  # None: random heading per episode
    exclude_center: float
    clearance: float
    sensor: str  # "laser" | "depth"
    wall_thickness: float = 0.1
    wall_height: float = 0.5
    goal_area: tuple[float, float, float, float] | None = None  # x_min, y_min, x_max, y_max

    @property
    def half_extents(self) -> tuple[float, float]:
        return self.arena_size[0] / 2, self.arena_size[1] / 2

    def wall_distance(self, x: float, y: float) -> float:
        """Distance from (x, y) inside the arena to the nearest wall (negative outside)."""
        hx, hy = self.half_extents
        return min(hx - abs(x), hy - abs(y))

    def obstacle_distance(self, x: float, y: float) -> float:
        """Distance from (x, y) to the nearest box or wall."""
        d = self.wall_distance(x, y)
        for box in self.boxes:
            d = min(d, box.distance(x, y))
        return d

    def start_problem(self, x: float, y: float) -> str | None:
        """Why the robot cannot start at (x, y) (None: it can): outside the arena, or its
        footprint (ROBOT_RADIUS) overlapping a wall or a box."""
        hx, hy = self.half_extents
        where = f"start ({x:g}, {y:g})"
        if self.wall_distance(x, y) < 0:
            return f"{where} is outside the arena (|x| <= {hx:g}, |y| <= {hy:g})"
        if self.wall_distance(x, y) < ROBOT_RADIUS:
            return f"{where} is within the robot radius ({ROBOT_RADIUS} m) of a wall"
        for k, box in enumerate(self.boxes):
            if box.distance(x, y) <= 0:
                return f"{where} is inside obstacle boxes[{k}]"
            if box.distance(x, y) < ROBOT_RADIUS:
                return (
                    f"{where} is within the robot radius ({ROBOT_RADIUS} m) of obstacle boxes[{k}]"
                )
        return None

    def goal_bounds(self) -> tuple[float, float, float, float]:
        """The rectangle goals are drawn from: the arena less the clearance, cut to the goal
        area where the world has one (x_min, y_min, x_max, y_max)."""
        hx, hy = self.half_extents
        c = self.clearance
        box = (-hx + c, -hy + c, hx - c, hy - c)
        if self.goal_area is None:
            return box
        a = self.goal_area
        return max(box[0], a[0]), max(box[1], a[1]), min(box[2], a[2]), min(box[3], a[3])

    def is_goal_allowed(self, x: float, y: float) -> bool:
        """The goal rule: outside the exclusion square, inside the goal area if there is one,
        and `clearance` from everything."""
        e = self.exclude_center
        if abs(x) < e and abs(y) < e:
            return False
        if self.goal_area is not None:
            x0, y0, x1, y1 = self.goal_area
            if not (x0 <= x <= x1 and y0 <= y <= y1):
                return False
        return self.obstacle_distance(x, y) >= self.clearance


# ----------------------------------------------------------------------------- parsing

_TOP_KEYS = {"name", "arena", "boxes", "start", "goals", "sensor"}
_TABLE_KEYS = {
    "arena": {"size", "wall_thickness", "wall_height"},
    "start": {"pose", "yaw"},
    "goals": {"exclude_center", "clearance", "area"},
    "sensor": {"kind"},
}
_BOX_KEYS = {"center", "size", "yaw", "height"}


class _Reader:
    """Typed access to one file's data; every error names the file and the key."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, problem: str) -> WorldError:
        return WorldError(f"{self.source}: {key}: {problem}")

    def table(self, data: dict, key: str) -> dict:
        if key not in data:
            raise self.fail(key, "missing table")
        value = data[key]
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table [{key}], got {type(value).__name__}")
        return value

    def check_keys(self, table: dict, allowed: set[str], where: str) -> None:
        unknown = sorted(set(table) - allowed)
        if unknown:
            prefix = f"{where}." if where else ""
            raise self.fail(
                prefix + unknown[0], f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )

    def number(
        self,
        table: dict,
        key: str,
        where: str,
        default: float | None = None,
        minimum: float | None = None,
        strict: bool = False,
    ) -> float:
        name = f"{where}.{key}" if where else key
        if key not in table:
            if default is None:
                raise self.fail(name, "missing key")
            return default
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(name, f"expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(name, f"expected a finite number, got {value!r}")
        if minimum is not None and (value <= minimum if strict else value < minimum):
            relation = ">" if strict else ">="
            raise self.fail(name, f"must be {relation} {minimum:g}, got {value:g}")
        return value

    def pair(
        self, table: dict, key: str, where: str, positive: bool = False
    ) -> tuple[float, float]:
        name = f"{where}.{key}"
        if key not in table:
            raise self.fail(name, "missing key")
        value = table[key]
        if not isinstance(value, list):
            raise self.fail(name, f"expected a list of 2 numbers, got {value!r}")
        if len(value) != 2:
            raise self.fail(name, f"expected 2 numbers, got {len(value)}")
        out = []
        for i, item in enumerate(value):
            if (
                isinstance(item, bool)
                or not isinstance(item, (int, float))
                or not math.isfinite(item)
            ):
                raise self.fail(name, f"element {i} must be a finite number, got {item!r}")
            if positive and item <= 0:
                raise self.fail(name, f"sizes must be > 0, got {item!r}")
            out.append(float(item))
        return out[0], out[1]

    def area(
        self, table: dict, key: str, where: str, hx: float, hy: float
    ) -> tuple[float, float, float, float]:
        """[x_min, y_min, x_max, y_max]: finite, ordered, overlapping the arena."""
        name = f"{where}.{key}"
        value = table[key]
        if not isinstance(value, list) or len(value) != 4:
            raise self.fail(name, f"expected [x_min, y_min, x_max, y_max], got {value!r}")
        for i, item in enumerate(value):
            if (
                isinstance(item, bool)
                or not isinstance(item, (int, float))
                or not math.isfinite(item)
            ):
                raise self.fail(name, f"element {i} must be a finite number, got {item!r}")
        x0, y0, x1, y1 = (float(v) for v in value)
        if not (x0 < x1 and y0 < y1):
            raise self.fail(name, f"needs x_min < x_max and y_min < y_max, got {value!r}")
        if x1 <= -hx or x0 >= hx or y1 <= -hy or y0 >= hy:
            raise self.fail(
                name, f"{value!r} lies outside the arena (|x| <= {hx:g}, |y| <= {hy:g})"
            )
        return x0, y0, x1, y1


def parse_world(data: dict[str, Any], source: str) -> World:
    """Validate the decoded TOML of a world file and build a World."""
    r = _Reader(source)
    r.check_keys(data, _TOP_KEYS, "")
    if "name" not in data:
        raise r.fail("name", "missing key")
    name = data["name"]
    if not isinstance(name, str) or not name.strip():
        raise r.fail("name", f"expected a non-empty string, got {name!r}")

    arena = r.table(data, "arena")
    r.check_keys(arena, _TABLE_KEYS["arena"], "arena")
    size = r.pair(arena, "size", "arena", positive=True)
    wall_thickness = r.number(arena, "wall_thickness", "arena", 0.1, 0.0, strict=True)
    wall_height = r.number(arena, "wall_height", "arena", 0.5, 0.0, strict=True)
    hx, hy = size[0] / 2, size[1] / 2

    raw_boxes = data.get("boxes", [])
    if not isinstance(raw_boxes, list):
        raise r.fail("boxes", "expected an array of tables [[boxes]]")
    boxes = []
    for i, raw in enumerate(raw_boxes):
        where = f"boxes[{i}]"
        if not isinstance(raw, dict):
            raise r.fail(where, "expected a table")
        r.check_keys(raw, _BOX_KEYS, where)
        box = Box(
            center=r.pair(raw, "center", where),
            size=r.pair(raw, "size", where, positive=True),
            yaw=r.number(raw, "yaw", where, 0.0),
            height=r.number(raw, "height", where, 0.5, 0.0, strict=True),
        )
        for cx, cy in box.corners():
            if abs(cx) > hx + 1e-9 or abs(cy) > hy + 1e-9:
                raise r.fail(
                    where,
                    f"box outside the arena: corner ({cx:.3f}, {cy:.3f}) is beyond the "
                    f"walls at |x| = {hx:g}, |y| = {hy:g}",
                )
        boxes.append(box)

    start = r.table(data, "start")
    r.check_keys(start, _TABLE_KEYS["start"], "start")
    pose = r.pair(start, "pose", "start")
    start_yaw = r.number(start, "yaw", "start") if "yaw" in start else None

    goals = r.table(data, "goals")
    r.check_keys(goals, _TABLE_KEYS["goals"], "goals")
    exclude_center = r.number(goals, "exclude_center", "goals", None, 0.0)
    clearance = r.number(goals, "clearance", "goals", None, 0.0)
    goal_area = r.area(goals, "area", "goals", hx, hy) if "area" in goals else None

    sensor = r.table(data, "sensor")
    r.check_keys(sensor, _TABLE_KEYS["sensor"], "sensor")
    if "kind" not in sensor:
        raise r.fail("sensor.kind", "missing key")
    kind = sensor["kind"]
    if kind not in SENSOR_KINDS:
        raise r.fail("sensor.kind", f"expected one of {', '.join(SENSOR_KINDS)}, got {kind!r}")

    world = World(
        name=name,
        source=source,
        arena_size=size,
        boxes=tuple(boxes),
        start=pose,
        start_yaw=start_yaw,
        exclude_center=exclude_center,
        clearance=clearance,
        sensor=kind,
        wall_thickness=wall_thickness,
        wall_height=wall_height,
        goal_area=goal_area,
    )
    problem = world.start_problem(*pose)
    if problem is not None:
        raise r.fail("start.pose", problem)
    return world


def load_world(path: str | Path) -> World:
    """Read and validate a world file; WorldError names the file, key and problem."""
    data = read_toml(path, WorldError, "world file")
    return parse_world(data, str(path))


def shipped_worlds() -> list[str]:
    """Names of the world files shipped in common/sim/worlds/."""
    return sorted(p.stem for p in WORLDS_DIR.glob("*.toml"))


def world_folder(text: str | Path) -> Path | None:
    """The folder `text` names: a directory, or a shipped set (e.g. "heldout"); else None."""
    p = Path(text).expanduser()
    if p.is_dir():
        return p
    shipped = WORLDS_DIR / str(text)
    return shipped if "/" not in str(text) and shipped.is_dir() else None


def world_files(folder: Path) -> list[Path]:
    """The world files (*.toml, sorted) of `folder`; WorldError if it holds none."""
    files = sorted(folder.glob("*.toml"))
    if not files:
        raise WorldError(f"{folder}: the folder holds no world files (*.toml)")
    return files


def _toml_number(value: float) -> str:
    return repr(float(value))


def _toml_pair(pair: tuple[float, float]) -> str:
    return f"[{_toml_number(pair[0])}, {_toml_number(pair[1])}]"


def world_to_toml(world: World, header: str = "") -> str:
    """The world file text of `world` (the format above; `load_world` reads it back equal).

    `header` becomes leading `#` comment lines."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    lines += [f"name = {_toml_string(world.name)}", "", "[arena]"]
    lines += [f"size = {_toml_pair(world.arena_size)}"]
    lines += [f"wall_thickness = {_toml_number(world.wall_thickness)}"]
    lines += [f"wall_height = {_toml_number(world.wall_height)}"]
    for box in world.boxes:
        lines += ["", "[[boxes]]", f"center = {_toml_pair(box.center)}"]
        lines += [f"size = {_toml_pair(box.size)}", f"yaw = {_toml_number(box.yaw)}"]
        lines += [f"height = {_toml_number(box.height)}"]
    lines += ["", "[start]", f"pose = {_toml_pair(world.start)}"]
    if world.start_yaw is not None:
        lines += [f"yaw = {_toml_number(world.start_yaw)}"]
    lines += ["", "[goals]", f"exclude_center = {_toml_number(world.exclude_center)}"]
    lines += [f"clearance = {_toml_number(world.clearance)}"]
    if world.goal_area is not None:
        lines += [f"area = [{', '.join(_toml_number(v) for v in world.goal_area)}]"]
    lines += ["", "[sensor]", f"kind = {_toml_string(world.sensor)}", ""]
    return "\n".join(lines)


def _toml_string(text: str) -> str:
    # A TOML basic string: backslash and quote escaped; control characters are not allowed
    # in world names (parse_world takes whatever TOML decoded, so refuse them here).
    if any(ord(ch) < 0x20 for ch in text):
        raise WorldError(f"world name {text!r}: control characters cannot be written")
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
