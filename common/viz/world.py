"""World geometry for the Rerun map: plain data, and the outlines drawn from it.

`world_geometry(obj)` accepts this module's `WorldGeometry`, any object with `.arena_size`
and `.boxes` (items with `.center`, `.size`, `.yaw`), or a world TOML table as parsed by
tomllib (`{"arena": {"size": [w, h]}, "boxes": [{"center": .., "size": .., "yaw": ..}]}`,
docs/worlds.md). Anything else is a ValueError naming what is missing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from sguide.common.types import DDPG, OA, PID
from sguide.common.viz.lazy import rr

# Three fixed, distinct colours, indexed by controller (common.types: DDPG, PID, OA = 0, 1, 2):
# DDPG blue, PID orange, OA purple. Event colours below are kept distinct from these.
CONTROLLER_COLORS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (148, 103, 189),
)
assert (DDPG, PID, OA) == (0, 1, 2)
EVENT_COLORS: dict[str, tuple[int, int, int]] = {
    "reach": (44, 160, 44),
    "crash": (214, 39, 40),
    "timeout": (127, 127, 127),
}
EVENTS = tuple(EVENT_COLORS)
WALL_COLOR = (60, 60, 60)
OBSTACLE_COLOR = (90, 90, 90)
GOAL_COLOR = (230, 180, 0)
# Opaque light red: translucent lines render darker in the web viewer and read as crash red.
LASER_COLOR = (255, 170, 170)
ROBOT_RADIUS = 0.176  # Turtlebot 2
GOAL_RADIUS = 0.3  # the default reach distance: a goal is drawn as this circle's outline
GOAL_LINE_RADIUS = 0.015  # ... thin, and under the trajectories (Ellipses2D draw before lines)
END_RADIUS = 0.12  # an episode's end marker
LASER_FOV_DEG = 240.0  # the default laser; used only when a caller gives ranges without angles


@dataclass(frozen=True)
class Box:
    """One obstacle: centre (x, y), extent (x, y) in metres, yaw in radians."""

    center: tuple[float, float]
    size: tuple[float, float]
    yaw: float = 0.0


@dataclass(frozen=True)
class WorldGeometry:
    """An arena (w, h) centred at the origin, walled on its border, and its obstacles."""

    arena_size: tuple[float, float]
    boxes: tuple[Box, ...] = ()


def _pair(value: Any, what: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"viz world: {what} must be two numbers, got {value!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"viz world: {what} must be finite, got {value!r}")
    return a, b


def _get(obj: Any, name: str, default: Any = ...) -> Any:
    if isinstance(obj, Mapping):
        if name in obj:
            return obj[name]
    elif hasattr(obj, name):
        return getattr(obj, name)
    if default is ...:
        raise ValueError(f"viz world: {type(obj).__name__} has no {name!r}")
    return default


def world_geometry(world: Any) -> WorldGeometry:
    """Normalise a world description (see the module docstring) to a WorldGeometry."""
    if isinstance(world, WorldGeometry):
        return world
    if isinstance(world, Mapping) and "arena" in world:
        size = _get(world["arena"], "size")
    else:
        size = _get(world, "arena_size")
    boxes = []
    for i, b in enumerate(_get(world, "boxes", ())):
        boxes.append(
            Box(
                center=_pair(_get(b, "center"), f"boxes[{i}].center"),
                size=_pair(_get(b, "size"), f"boxes[{i}].size"),
                yaw=float(_get(b, "yaw", 0.0) or 0.0),
            )
        )
    w, h = _pair(size, "arena size")
    if w <= 0 or h <= 0:
        raise ValueError(f"viz world: arena size must be positive, got {size!r}")
    return WorldGeometry(arena_size=(w, h), boxes=tuple(boxes))


def box_outline(box: Box) -> np.ndarray:
    """Closed outline [5, 2] of a (possibly rotated) box."""
    hx, hy = box.size[0] / 2, box.size[1] / 2
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    return corners @ np.array([[c, s], [-s, c]]) + np.asarray(box.center)


def arena_outline(size: tuple[float, float]) -> np.ndarray:
    return box_outline(Box(center=(0.0, 0.0), size=size))


def laser_rays(
    x: float, y: float, yaw: float, ranges: np.ndarray, angles: np.ndarray
) -> np.ndarray:
    """Segments [n, 2, 2] from the robot to each beam's end; angles relative to the heading."""
    a = yaw + angles
    ends = np.stack([x + ranges * np.cos(a), y + ranges * np.sin(a)], axis=-1)
    starts = np.broadcast_to(np.array([x, y]), ends.shape)
    return np.stack([starts, ends], axis=1).astype(np.float32)


def default_angles(n: int, fov_deg: float = LASER_FOV_DEG) -> np.ndarray:
    half = math.radians(fov_deg) / 2
    return np.linspace(-half, half, n)


def pack_colors(rgb: np.ndarray) -> np.ndarray:
    """Rerun's packed 0xRRGGBBAA uint32 colours from [n, 3] (opaque) or [n, 4] uint8."""
    rgb = np.asarray(rgb, dtype=np.uint32)
    alpha = rgb[:, 3] if rgb.shape[1] == 4 else np.full(len(rgb), 255, dtype=np.uint32)
    return (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | alpha


PACKED_CONTROLLER_COLORS = pack_colors(np.array(CONTROLLER_COLORS))


def segments(points: np.ndarray) -> np.ndarray:
    """Consecutive points [n+1, 2] as n two-point segments [n, 2, 2]."""
    points = np.asarray(points, dtype=np.float32)
    return np.stack([points[:-1], points[1:]], axis=1)


def _packed(color: tuple[int, ...]) -> np.ndarray:
    return pack_colors(np.array([color]))


def batches(*parts: Any) -> list:
    """One flat list of component batches from archetypes and cached batch lists:
    `rec.log(path, batches(...))` costs one log call however many parts a row has."""
    out: list = []
    for part in parts:
        out.extend(part if isinstance(part, list) else part.as_component_batches())
    return out


class Styles:
    """The constant parts of each logged archetype (radii, colours, labels), converted once.

    Building a Rerun archetype costs tens of microseconds per keyword, and each archetype
    passed to `rec.log` costs as much again; logging a row as one list of component batches
    (`batches`) of `rr.X.from_fields(<what changes>)` and these cached lists keeps a call
    near the price of the data that actually changes. What never changes on an entity
    (radii, labels, the laser's colour) is logged there once, static (`common.viz.Viz`).
    """

    def __init__(self) -> None:
        self.laser = batches(rr.LineStrips2D.from_fields(colors=_packed(LASER_COLOR), radii=0.008))
        # Static on each trajectory slot: strip width and the goal's outline. Not the end
        # marker's style: a Points2D part on an entity without Points2D positions makes the
        # viewer draw the goal's centre as a point in a colour of its own.
        self.trajectory = batches(rr.LineStrips2D.from_fields(radii=0.03), _goal_style(["goal"]))
        self._robot: dict[int, list] = {}
        self._ends: dict[str, list] = {}

    def robot(self, name: str) -> list:
        """The robot's constant style (radius, label, arrow width): logged static, once."""
        return batches(
            rr.Points2D.from_fields(radii=ROBOT_RADIUS, labels=[name]),
            rr.Arrows2D.from_fields(radii=0.025),
        )

    def robot_colors(self, controller: int) -> list:
        """The robot's colour (point and heading arrow), which follows the controller."""
        if controller not in self._robot:
            color = PACKED_CONTROLLER_COLORS[controller : controller + 1]
            self._robot[controller] = batches(
                rr.Points2D.from_fields(colors=color), rr.Arrows2D.from_fields(colors=color)
            )
        return self._robot[controller]

    def goal(self, name: str) -> list:
        """The current goal's constant style: logged static, once."""
        return batches(_goal_style([f"goal {name}"]))

    def end(self, event: str) -> list:
        """Style of an episode's end marker: its colour, and its label shown on hover only
        (so that twenty episodes do not bury the map in text)."""
        if event not in self._ends:
            self._ends[event] = batches(
                rr.Points2D.from_fields(
                    radii=END_RADIUS,
                    colors=_packed(EVENT_COLORS[event]),
                    labels=[event],
                    show_labels=False,
                )
            )
        return self._ends[event]


def _goal_style(labels: list[str]) -> rr.Ellipses2D:
    """A goal: the outline of the reach circle, its label shown on hover."""
    return rr.Ellipses2D.from_fields(
        half_sizes=[(GOAL_RADIUS, GOAL_RADIUS)],
        colors=_packed(GOAL_COLOR),
        line_radii=GOAL_LINE_RADIUS,
        labels=labels,
        show_labels=False,
    )


# The map's legend, a row of labelled dots in a view of its own (`common.viz.blueprint`):
# the controllers' colours, then the end markers', then the goal's.
LEGEND: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("DDPG", CONTROLLER_COLORS[DDPG]),
    ("PID", CONTROLLER_COLORS[PID]),
    ("OA", CONTROLLER_COLORS[OA]),
    *((event, color) for event, color in EVENT_COLORS.items()),
    ("goal", GOAL_COLOR),
)
LEGEND_SPACING = 1.0  # metres of legend space between entries (the view fits them all)


def legend() -> rr.Points2D:
    n = len(LEGEND)
    return rr.Points2D(
        positions=[(i * LEGEND_SPACING, 0.0) for i in range(n)],
        colors=[color for _, color in LEGEND],
        labels=[label for label, _ in LEGEND],
        radii=0.12,
    )


def usage_shares(usage: Any, controllers: list) -> list[float]:
    """Per-controller shares [3] from `usage` (shares or counts, normalised here), or, when it
    is None, from the controller index of each step; ValueError for anything else.
    (Plain Python: for three numbers it is several times faster than numpy.)"""
    if usage is None:
        counts = [float(controllers.count(c)) for c in range(3)]
    else:
        try:
            counts = [float(u) for u in usage]
        except (TypeError, ValueError):
            counts = []
        if len(counts) != 3 or not all(math.isfinite(c) and c >= 0 for c in counts):
            raise ValueError(
                f"viz: usage must be 3 finite non-negative numbers (ddpg, pid, oa), got {usage!r}"
            )
    total = sum(counts)
    return [c / total for c in counts] if total > 0 else counts
