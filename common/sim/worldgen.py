"""Seeded procedural worlds for training on varied rooms (`--world random`).

`generate_world(seed)` draws one laser world of one of these kinds, all in the world-file
format (world.py):

- "boxes": an arena cluttered with boxes of random size and yaw;
- "rooms": interior walls split the arena into 2–6 rooms; every wall between two rooms has
  a doorway, so all rooms connect; some furniture;
- "corridor": a long narrow arena with pillars on alternate sides;
- "aisles": rows of shelves (long boxes) with aisles between them and cross-aisles;
- "field": a field of many small obstacles (posts and boxes of 0.1–0.4 m at any yaw, some
  chairs and tables as four thin legs; from sparse to dense; a forest with every gap wide
  enough, or clutter with one way kept through it) across the arena; mostly the start on one
  side and the goals beyond the field on the other (crossing it is the task), otherwise
  goals anywhere, inside it too;
- "field-rooms", "field-aisles": rooms or aisles with such a field of clutter in them.

The first four start at the origin; field worlds start near one end of the arena. A field
keeps a way through it at least `field_passage_min`–`field_passage_max` wide (drawn per
world; 2 robot diameters up by default): the obstacles keep off a random lane from the start
to the far side, and other gaps may be narrower than the robot. Pockets of goals that the
clutter cuts off are opened by removing the obstacle nearest to them.

A candidate is kept only if `occupancy.world_problems` finds nothing: the start clear, the
goal region at least `min_goal_area`, and every goal reachable from the start through gaps
of at least 2 × robot radius + clearance (for field kinds: the world's drawn passage).
Otherwise the generator draws again from the same seeded stream (deterministic); after
`MAX_TRIES` it raises WorldGenError.

Seed spaces: training (`--world random`, env.py) draws world seeds from `TRAIN_SEEDS`; the
held-out test sets (`sguide worlds generate --held-out`, common/sim/worlds/heldout*/) come
from `HELD_OUT_SEEDS`. The two ranges are disjoint, so training never draws a test world.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from sguide.common.config import FIELD_WORLD_KINDS, WORLD_KINDS
from sguide.common.sim.occupancy import (
    CELL,
    flood_fill,
    goal_cells,
    occupancy,
    passage_radius,
    world_problems,
)
from sguide.common.sim.world import ROBOT_RADIUS, Box, World

TRAIN_SEEDS = (0, 2**31)  # [low, high) of world seeds `--world random` trains on
HELD_OUT_SEEDS = (2**31, 2**32)  # the held-out test set's world seeds; training never draws these
FIELD_KINDS, KINDS = FIELD_WORLD_KINDS, WORLD_KINDS
MAX_TRIES = 200
FIELD_CROSSING = 0.7  # share of "field" worlds whose goals lie beyond the field
MAX_CARVES = 12  # passes of removing clutter that cuts goals off, before a redraw
CARVE_PER_PASS = 4  # cut-off places opened per pass
WALL = 0.1  # interior wall thickness, m
ROOM_MIN = 2.0  # narrowest room, m


class WorldGenError(ValueError):
    """A generator parameter out of range, or parameters no valid world can be drawn from."""


@dataclass(frozen=True)
class GenParams:
    """What the generator draws from (lengths in metres). `check()` names a bad field."""

    kinds: tuple[str, ...] = KINDS  # each world's kind is drawn uniformly from these
    arena_min: float = 6.0  # side lengths drawn in [arena_min, arena_max]
    arena_max: float = 12.0
    max_boxes: int = 10  # boxes / furniture / pillars per world, at most
    box_min: float = 0.2  # box side lengths drawn in [box_min, box_max]
    box_max: float = 1.5
    door_min: float = 0.8  # doorway and cross-aisle widths drawn in [door_min, door_max]
    door_max: float = 1.4
    clearance: float = 0.1  # passages >= 2 x robot radius + clearance
    goal_clearance: float = 0.3  # goals.clearance of every generated world
    exclude_center: float = 1.0  # goals.exclude_center of every generated world
    min_goal_area: float = 2.0  # m² of allowed goal positions a world must offer
    field_density_min: float = 0.3  # field obstacles per m² drawn in [min, max] per world
    field_density_max: float = 2.5
    field_obstacle_min: float = 0.1  # field obstacle side lengths drawn in [min, max]
    field_obstacle_max: float = 0.4
    field_passage_min: float = 4 * ROBOT_RADIUS  # a field's way through: 2 robot diameters up
    field_passage_max: float = 1.2
    field_spacing: float = 0.1  # the least gap between two clutter pieces' discs, m
    field_furniture: float = 0.2  # share of field pieces that are chairs or tables (4 legs)
    field_forest: float = 0.5  # share of fields whose every gap is at least the passage

    def check(self) -> None:
        """Raise WorldGenError naming the first parameter out of range."""

        def fail(name: str, problem: str) -> WorldGenError:
            return WorldGenError(f"{name} = {getattr(self, name)!r}: {problem}")

        if not self.kinds or any(k not in KINDS for k in self.kinds):
            raise fail("kinds", f"must be one or more of {', '.join(KINDS)}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "kinds" and not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise fail(f.name, "must be a finite number")
        if self.clearance < 0:
            raise fail("clearance", "must be >= 0")
        need = passage_radius(self.clearance)
        if self.arena_min < 3.0:
            raise fail("arena_min", "must be >= 3.0 m")
        if not self.arena_min <= self.arena_max <= 50.0:
            raise fail("arena_max", f"must be in [arena_min ({self.arena_min:g}), 50] m")
        if not 0 <= self.max_boxes <= 100 or int(self.max_boxes) != self.max_boxes:
            raise fail("max_boxes", "must be a whole number in [0, 100]")
        if not 0.05 <= self.box_min <= self.box_max:
            raise fail("box_min", f"must be in [0.05, box_max ({self.box_max:g})] m")
        if self.box_max > self.arena_min / 2:
            raise fail("box_max", f"must be <= arena_min / 2 ({self.arena_min / 2:g}) m")
        smallest_door = 2 * need + 2 * CELL
        if self.door_min < smallest_door:
            raise fail(
                "door_min",
                f"must be >= 2 x robot radius ({ROBOT_RADIUS}) + clearance ({self.clearance:g}) "
                f"+ 2 grid cells ({CELL:g}) = {smallest_door:.3f} m",
            )
        if not self.door_min <= self.door_max <= ROOM_MIN - 2 * WALL:
            raise fail("door_max", f"must be in [door_min, {ROOM_MIN - 2 * WALL:g}] m")
        if not need <= self.goal_clearance <= 1.0:
            raise fail(
                "goal_clearance", f"must be in [{need:.3f}, 1.0] m (robot radius + clearance / 2)"
            )
        if not 0 <= self.exclude_center <= self.arena_min / 2 - self.goal_clearance:
            raise fail("exclude_center", "must be in [0, arena_min / 2 - goal_clearance] m")
        if not 0 <= self.min_goal_area <= self.arena_min**2 / 4:
            raise fail(
                "min_goal_area", f"must be in [0, arena_min² / 4 = {self.arena_min**2 / 4:g}] m²"
            )
        if not 0.05 <= self.field_density_min <= 3.0:
            raise fail("field_density_min", "must be in [0.05, 3] obstacles per m²")
        if not self.field_density_min <= self.field_density_max <= 3.0:
            raise fail("field_density_max", "must be in [field_density_min, 3] obstacles per m²")
        if not 0.05 <= self.field_obstacle_min <= self.field_obstacle_max:
            raise fail("field_obstacle_min", "must be in [0.05, field_obstacle_max] m")
        if self.field_obstacle_max > 1.0:
            raise fail("field_obstacle_max", "must be <= 1.0 m (larger obstacles are boxes)")
        if self.field_passage_min < smallest_door:
            raise fail(
                "field_passage_min",
                f"must be >= 2 x robot radius ({ROBOT_RADIUS}) + clearance ({self.clearance:g}) "
                f"+ 2 grid cells ({CELL:g}) = {smallest_door:.3f} m",
            )
        if not self.field_passage_min <= self.field_passage_max <= 2.0:
            raise fail("field_passage_max", "must be in [field_passage_min, 2] m")
        if not 0.0 <= self.field_spacing <= 1.0:
            raise fail("field_spacing", "must be in [0, 1] m")
        if not 0.0 <= self.field_furniture <= 1.0:
            raise fail("field_furniture", "must be in [0, 1]")
        if not 0.0 <= self.field_forest <= 1.0:
            raise fail("field_forest", "must be in [0, 1]")


@dataclass(frozen=True)
class Doorway:
    """A gap in an interior wall: centre (x, y), width along the wall, the wall's axis."""

    center: tuple[float, float]
    width: float
    axis: str  # "x": the wall runs along x; "y": along y


@dataclass(frozen=True)
class Generated:
    """One generated world, its seed and kind, and the doorways it was built with."""

    world: World
    seed: int
    kind: str
    doorways: tuple[Doorway, ...] = ()
    passage: float = 0.0  # the narrowest gap its goals are reachable through, m
    field: tuple[float, float, float, float] | None = None  # the cluttered rectangle
    field_density: float = 0.0  # clutter pieces per m² there, as placed (before carving)


class _Draft:
    """A world under construction: arena half extents, boxes, doorways, free discs; for a
    field, its start, goal area, and the way kept through it."""

    def __init__(self, rng: np.random.Generator, p: GenParams, hx: float, hy: float) -> None:
        self.rng, self.p, self.hx, self.hy = rng, p, hx, hy
        self.boxes: list[Box] = []
        self.doorways: list[Doorway] = []
        self.start = (0.0, 0.0)
        self.goal_area: tuple[float, float, float, float] | None = None
        self.exclude_center = p.exclude_center
        self.passage = 2 * passage_radius(p.clearance)  # what the validity check asks for
        self.removable = 0  # boxes from this index on are field clutter (carve may drop them)
        self.field_rect: tuple[float, float, float, float] | None = None
        self.pieces = 0  # clutter pieces placed (a chair or a table is one piece of 4 legs)
        # Discs no box may enter: around the start, so the robot can turn there.
        self.keep_free: list[tuple[float, float, float]] = [
            (0.0, 0.0, passage_radius(p.clearance) + 0.3)
        ]

    def move_start(self, x: float, y: float) -> None:
        self.start = (x, y)
        self.keep_free[0] = (x, y, self.keep_free[0][2])

    def wall(self, axis: str, at: float, lo: float, hi: float) -> None:
        """A wall along `axis` at the other coordinate `at`, from `lo` to `hi`."""
        if hi - lo <= 1e-6:
            return
        mid, length = (lo + hi) / 2, hi - lo
        if axis == "x":
            self.boxes.append(Box(center=(mid, at), size=(length, WALL)))
        else:
            self.boxes.append(Box(center=(at, mid), size=(WALL, length)))

    def wall_with_door(self, axis: str, at: float, lo: float, hi: float) -> None:
        """A wall segment from `lo` to `hi` with one doorway clear of the segment's ends."""
        p, rng = self.p, self.rng
        width = float(rng.uniform(p.door_min, p.door_max))
        margin = WALL / 2 + CELL  # keeps the doorway clear of the crossing walls
        lo_c, hi_c = lo + margin + width / 2, hi - margin - width / 2
        if hi_c < lo_c:  # too short for a door: leave the segment open
            return
        centre = float(rng.uniform(lo_c, hi_c))
        self.wall(axis, at, lo, centre - width / 2)
        self.wall(axis, at, centre + width / 2, hi)
        xy = (centre, at) if axis == "x" else (at, centre)
        self.doorways.append(Doorway(center=_mm(xy), width=width, axis=axis))
        self.keep_free.append((xy[0], xy[1], width / 2 + 2 * passage_radius(p.clearance)))

    def scatter(self, n: int, small: bool = False) -> None:
        """Up to `n` boxes of random size and yaw, inside the arena, off the free discs."""
        p, rng = self.p, self.rng
        top = min(p.box_max, 0.5) if small else p.box_max
        for _ in range(n):
            for _ in range(20):
                box = Box(
                    center=(
                        float(rng.uniform(-self.hx, self.hx)),
                        float(rng.uniform(-self.hy, self.hy)),
                    ),
                    size=(float(rng.uniform(p.box_min, top)), float(rng.uniform(p.box_min, top))),
                    yaw=float(rng.uniform(0.0, math.pi)),
                )
                inside = all(abs(cx) <= self.hx and abs(cy) <= self.hy for cx, cy in box.corners())
                if inside and all(box.distance(x, y) >= r for x, y, r in self.keep_free):
                    self.boxes.append(box)
                    break

    def field(
        self,
        rect: tuple[float, float, float, float],
        density_scale: float = 1.0,
        lane_to: tuple[float, float] | None = None,
    ) -> None:
        """Clutter `rect` (x0, y0, x1, y1) with pieces at a density drawn from the field range
        (× `density_scale`), off the free discs and the boxes already placed. A piece is a post
        or a box of any yaw, or (a `field_furniture` share) a chair or a table: four thin legs.
        A `field_forest` share of fields are a forest, every two pieces at least this world's
        passage apart; the others are clutter, pieces `field_spacing` apart, and with `lane_to` none within
        half the passage (+ a cell) of a random lane from the start to that point: the way
        kept through."""
        p, rng = self.p, self.rng
        self.passage = float(rng.uniform(p.field_passage_min, p.field_passage_max))
        x0, y0, x1, y1 = rect
        self.field_rect = rect
        density = float(rng.uniform(p.field_density_min, p.field_density_max)) * density_scale
        count = int(round(density * (x1 - x0) * (y1 - y0)))
        forest = rng.random() < p.field_forest
        spacing = self.passage + CELL if forest else p.field_spacing
        lane = self._lane(lane_to, rect) if lane_to is not None and not forest else None
        lane_keep = self.passage / 2 + CELL
        fixed = list(self.boxes)
        self.removable = len(self.boxes)
        centres = np.zeros((count, 2))
        radii = np.zeros(count)
        placed = 0
        for _ in range(count):
            for _ in range(30):
                centre = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
                piece, r = self._piece(centre)
                cx, cy = centre
                corners = [c for b in piece for c in b.corners()]
                if not all(abs(x) <= self.hx and abs(y) <= self.hy for x, y in corners):
                    continue
                gaps = np.hypot(*(centres[:placed] - centre).T) - radii[:placed] - r
                if placed and gaps.min() < spacing:
                    continue
                if any(b.distance(cx, cy) - r < spacing for b in fixed):
                    continue
                if any(math.hypot(cx - x, cy - y) - r < k for x, y, k in self.keep_free):
                    continue
                if lane is not None and _polyline_distance(lane, cx, cy) - r < lane_keep:
                    continue
                self.boxes.extend(piece)
                centres[placed], radii[placed] = centre, r
                placed += 1
                break
        self.pieces = placed

    def _piece(self, centre: tuple[float, float]) -> tuple[list[Box], float]:
        """One piece of clutter at `centre` and the radius of the disc that holds it."""
        p, rng = self.p, self.rng
        yaw = float(rng.uniform(0.0, math.pi))
        kind = rng.random()
        if kind < p.field_furniture:
            if kind < p.field_furniture / 2:  # a chair: legs a seat's width apart
                a = b = float(rng.uniform(0.38, 0.46))
                leg = float(rng.uniform(0.03, 0.05))
            else:  # a table, without its top: the robot may pass between its legs
                a, b = float(rng.uniform(0.6, 1.4)), float(rng.uniform(0.5, 0.8))
                leg = float(rng.uniform(0.04, 0.07))
            c, s = math.cos(yaw), math.sin(yaw)
            legs = [
                Box(
                    center=(centre[0] + c * px - s * py, centre[1] + s * px + c * py),
                    size=(leg, leg),
                    yaw=yaw,
                )
                for px in (-(a - leg) / 2, (a - leg) / 2)
                for py in (-(b - leg) / 2, (b - leg) / 2)
            ]
            return legs, math.hypot(a, b) / 2
        if kind < p.field_furniture + (1 - p.field_furniture) / 2:  # a post: square, thin
            side = float(rng.uniform(p.field_obstacle_min, min(0.2, p.field_obstacle_max)))
            size = (side, side)
        else:
            size = (
                float(rng.uniform(p.field_obstacle_min, p.field_obstacle_max)),
                float(rng.uniform(p.field_obstacle_min, p.field_obstacle_max)),
            )
        return [Box(center=centre, size=size, yaw=yaw)], math.hypot(*size) / 2

    def _lane(self, to: tuple[float, float], rect: tuple[float, float, float, float]) -> np.ndarray:
        """A random walk in y from the start across the field's x extent to `to`."""
        x0, y0, x1, y1 = rect
        half = self.passage / 2 + CELL + 0.1
        lo, hi = max(y0, -self.hy) + half, min(y1, self.hy) - half
        points = [self.start]
        y = float(np.clip(self.start[1], lo, hi))
        for x in np.arange(x0, x1, 0.8):
            y = float(np.clip(y + self.rng.normal(0.0, 0.7), lo, hi))
            points.append((float(x), y))
        points.append(to)
        return np.array(points)

    def world(self, name: str) -> World:
        """The draft as a World, lengths rounded to millimetres (tidy files; checked after)."""
        p = self.p
        boxes = tuple(
            Box(center=_mm(b.center), size=_mm(b.size), yaw=round(b.yaw, 4)) for b in self.boxes
        )
        area = None
        if self.goal_area is not None:
            area = tuple(round(v, 3) for v in self.goal_area)
        return World(
            name=name,
            source=f"<generated {name}>",
            # Rounded up, with 2 mm to spare, so rounded boxes stay inside the walls.
            arena_size=(_mm_up(2 * self.hx), _mm_up(2 * self.hy)),
            boxes=boxes,
            start=_mm(self.start),
            start_yaw=None,
            exclude_center=self.exclude_center,
            # A goal must be a place the robot fits through this world's narrowest way (a
            # cell to spare: the check reads cell centres).
            clearance=max(p.goal_clearance, round(self.passage / 2 + CELL, 3)),
            sensor="laser",
            goal_area=area,
        )


def _polyline_distance(points: np.ndarray, x: float, y: float) -> float:
    """Distance from (x, y) to the polyline through `points`."""
    a, b = points[:-1], points[1:]
    ab = b - a
    length2 = np.maximum((ab**2).sum(1), 1e-12)
    t = np.clip(((x - a[:, 0]) * ab[:, 0] + (y - a[:, 1]) * ab[:, 1]) / length2, 0, 1)
    px, py = a[:, 0] + t * ab[:, 0], a[:, 1] + t * ab[:, 1]
    return float(np.hypot(px - x, py - y).min())


def _mm(pair: tuple[float, float]) -> tuple[float, float]:
    return round(pair[0], 3), round(pair[1], 3)


def _mm_up(length: float) -> float:
    return math.ceil(length * 1000) / 1000 + 0.002


def _arena(rng: np.random.Generator, p: GenParams) -> tuple[float, float]:
    return (
        float(rng.uniform(p.arena_min, p.arena_max)) / 2,
        float(rng.uniform(p.arena_min, p.arena_max)) / 2,
    )


def _boxes(rng: np.random.Generator, p: GenParams) -> _Draft:
    draft = _Draft(rng, p, *_arena(rng, p))
    draft.scatter(int(rng.integers(p.max_boxes // 2, p.max_boxes + 1)))
    return draft


def _splits(rng: np.random.Generator, half: float, keep_out: float) -> list[float]:
    """Interior wall coordinates across [-half, half]: rooms >= ROOM_MIN, none through the
    start's disc (|c| >= keep_out); possibly none."""
    most = int(2 * half // ROOM_MIN) - 1
    for _ in range(20):
        n = int(rng.integers(0, min(most, 2) + 1)) if most > 0 else 0
        cuts = sorted(float(c) for c in rng.uniform(-half + ROOM_MIN, half - ROOM_MIN, n))
        edges = [-half, *cuts, half]
        if all(b - a >= ROOM_MIN for a, b in zip(edges, edges[1:], strict=False)) and all(
            abs(c) >= keep_out for c in cuts
        ):
            return cuts
    return []


def _rooms(rng: np.random.Generator, p: GenParams, furniture: bool = True) -> _Draft:
    draft = _Draft(rng, p, *_arena(rng, p))
    keep_out = draft.keep_free[0][2] + WALL
    xs = _splits(rng, draft.hx, keep_out)
    ys = _splits(rng, draft.hy, keep_out)
    if not xs and not ys:  # at least one wall: otherwise this is the boxes kind
        xs = [keep_out + float(rng.uniform(0.0, max(draft.hx - ROOM_MIN - keep_out, 0.0)))]
        xs = [x * (1 if rng.random() < 0.5 else -1) for x in xs]
    # A wall line is cut by the walls across it into segments, each between two rooms,
    # each with one doorway: every room then connects to its neighbours.
    for x in xs:
        edges = [-draft.hy, *ys, draft.hy]
        for lo, hi in zip(edges, edges[1:], strict=False):
            draft.wall_with_door("y", x, lo, hi)
    for y in ys:
        edges = [-draft.hx, *xs, draft.hx]
        for lo, hi in zip(edges, edges[1:], strict=False):
            draft.wall_with_door("x", y, lo, hi)
    if furniture:
        draft.scatter(int(rng.integers(0, p.max_boxes // 2 + 1)))
    return draft


def _corridor(rng: np.random.Generator, p: GenParams) -> _Draft:
    length = float(rng.uniform(p.arena_min, p.arena_max)) * 1.2
    width = float(rng.uniform(2 * passage_radius(p.clearance) + 0.9, 2.6))
    draft = _Draft(rng, p, length / 2, width / 2)
    # Pillars against alternate side walls, leaving the corridor passable beside them.
    depth_max = width - 2 * passage_radius(p.clearance) - 2 * CELL - 0.3
    x = -length / 2 + float(rng.uniform(0.5, 1.5))
    side = 1.0 if rng.random() < 0.5 else -1.0
    count = 0
    while x < length / 2 - 0.5 and count < p.max_boxes:
        depth = float(rng.uniform(0.15, max(min(0.6, depth_max), 0.16)))
        along = float(rng.uniform(0.2, 0.6))
        box = Box(center=(x, side * (width / 2 - depth / 2)), size=(along, depth))
        if all(box.distance(cx, cy) >= r for cx, cy, r in draft.keep_free):
            draft.boxes.append(box)
            count += 1
        x += float(rng.uniform(1.2, 2.5))
        side = -side
    return _maybe_turned(rng, draft)


def _aisles(rng: np.random.Generator, p: GenParams) -> _Draft:
    draft = _Draft(rng, p, *_arena(rng, p))
    hx, hy = draft.hx, draft.hy
    end_gap = float(rng.uniform(p.door_min, max(p.door_min, 1.6)))
    cross = float(rng.uniform(p.door_min, p.door_max))
    cross_at = float(rng.uniform(-hx / 2, hx / 2))
    y = float(rng.uniform(0.7, 1.0))  # the start's aisle edge: the origin lies in an aisle
    sign_rows: list[tuple[float, float]] = []
    while True:
        depth = float(rng.uniform(0.4, 0.8))
        if y + depth + 2 * passage_radius(p.clearance) + 2 * CELL > hy:
            break
        sign_rows.append((y + depth / 2, depth))
        y += depth + float(rng.uniform(max(p.door_min, 1.0), 2.0))
    for centre, depth in sign_rows:
        for sign in (1.0, -1.0):
            for lo, hi in (
                (-hx + end_gap, cross_at - cross / 2),
                (cross_at + cross / 2, hx - end_gap),
            ):
                if hi - lo > 0.3:
                    draft.boxes.append(
                        Box(center=((lo + hi) / 2, sign * centre), size=(hi - lo, depth))
                    )
    return _maybe_turned(rng, draft)


def _maybe_turned(rng: np.random.Generator, draft: _Draft) -> _Draft:
    """Half the time, swap x and y: the same layout running the other way."""
    if rng.random() < 0.5:
        draft.hx, draft.hy = draft.hy, draft.hx
        draft.boxes = [
            Box(center=(b.center[1], b.center[0]), size=(b.size[1], b.size[0]), yaw=-b.yaw)
            for b in draft.boxes
        ]
        draft.move_start(draft.start[1], draft.start[0])
        if draft.goal_area is not None:
            x0, y0, x1, y1 = draft.goal_area
            draft.goal_area = (y0, x0, y1, x1)
        if draft.field_rect is not None:
            x0, y0, x1, y1 = draft.field_rect
            draft.field_rect = (y0, x0, y1, x1)
    return draft


def _field(rng: np.random.Generator, p: GenParams) -> _Draft:
    """Start near the west wall; the field across the arena; goals beyond it (crossing) or
    anywhere east of the start, inside the field too."""
    hx = (float(rng.uniform(p.arena_min, p.arena_max)) + 2.0) / 2  # room to cross in
    hy = max(float(rng.uniform(p.arena_min, p.arena_max)) - 1.0, 3.0) / 2
    draft = _Draft(rng, p, hx, hy)
    draft.exclude_center = 0.0
    sx = -hx + float(rng.uniform(0.6, 1.0))
    draft.move_start(sx, float(rng.uniform(-hy + 0.8, hy - 0.8)))
    x0 = sx + float(rng.uniform(0.8, 1.3))
    crossing = rng.random() < FIELD_CROSSING
    if crossing:
        x1 = hx - float(rng.uniform(1.2, 2.0))
        draft.goal_area = (x1 + 0.3, -hy, hx, hy)
    else:  # goals inside the field: sparser, so fewer goals are cut off in pockets
        x1 = hx - float(rng.uniform(0.2, 0.8))
        draft.goal_area = (x0 - 0.5, -hy, hx, hy)
    lane_to = (hx - 0.6, float(rng.uniform(-hy + 0.8, hy - 0.8)))
    draft.field((x0, -hy, x1, hy), density_scale=1.0 if crossing else 0.6, lane_to=lane_to)
    return _maybe_turned(rng, draft)


def _field_rooms(rng: np.random.Generator, p: GenParams) -> _Draft:
    """Rooms joined by doorways, clutter in them (at a lower density: rooms are small)."""
    draft = _rooms(rng, p, furniture=False)
    draft.field((-draft.hx, -draft.hy, draft.hx, draft.hy), density_scale=0.6)
    return draft


def _field_aisles(rng: np.random.Generator, p: GenParams) -> _Draft:
    """Shelf rows, clutter in the aisles between them."""
    draft = _aisles(rng, p)
    # Aisles are 1-2 m wide: a little clutter already narrows most of them.
    draft.field((-draft.hx, -draft.hy, draft.hx, draft.hy), density_scale=0.3)
    return draft


_LAYOUTS: dict[str, Callable[[np.random.Generator, GenParams], _Draft]] = {
    "boxes": _boxes,
    "rooms": _rooms,
    "corridor": _corridor,
    "aisles": _aisles,
    "field": _field,
    "field-rooms": _field_rooms,
    "field-aisles": _field_aisles,
}


def _carve(draft: _Draft, name: str) -> World:
    """The draft's world with field obstacles removed, nearest first, where they cut goals
    off from the start through gaps of the draft's passage (at most MAX_CARVES)."""
    need = draft.passage / 2
    world = draft.world(name)
    for _ in range(MAX_CARVES):
        grid = occupancy(world)
        reached = flood_fill(grid.distance >= need, grid.cell_of(*world.start))
        if not reached.any():
            return world
        rows, cols = np.nonzero(goal_cells(world, grid) & ~reached)
        if not len(rows):
            return world
        # Cut-off goal cells, nearest the start first, each at least a metre from those
        # taken before (up to CARVE_PER_PASS); drop the clutter nearest to each.
        xs, ys = grid.xs[cols], grid.ys[rows]
        order = np.argsort(np.hypot(xs - world.start[0], ys - world.start[1]), kind="stable")
        picked: list[tuple[float, float]] = []
        for i in order:
            if all(math.hypot(xs[i] - x, ys[i] - y) >= 1.0 for x, y in picked):
                picked.append((float(xs[i]), float(ys[i])))
                if len(picked) == CARVE_PER_PASS:
                    break
        drop = set()
        for x, y in picked:
            clutter = [j for j in range(draft.removable, len(draft.boxes)) if j not in drop]
            if clutter:
                drop.add(min(clutter, key=lambda j: world.boxes[j].distance(x, y)))
        if not drop:
            return world
        draft.boxes = [b for j, b in enumerate(draft.boxes) if j not in drop]
        world = draft.world(name)
    return world


def generate_world(seed: int, params: GenParams | None = None) -> Generated:
    """The valid world of `seed` under `params` (deterministic); WorldGenError if none."""
    p = params or GenParams()
    p.check()
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise WorldGenError(f"seed = {seed!r}: must be a whole number >= 0")
    rng = np.random.default_rng(int(seed))
    name = f"gen-{int(seed)}"
    last: list[str] = []
    for _ in range(MAX_TRIES):
        kind = p.kinds[int(rng.integers(len(p.kinds)))]
        draft = _LAYOUTS[kind](rng, p)
        world = _carve(draft, name) if kind in FIELD_KINDS else draft.world(name)
        clearance = draft.passage - 2 * ROBOT_RADIUS
        last = world_problems(world, clearance, p.min_goal_area)
        if not last:
            field, density = draft.field_rect, 0.0
            if field is not None:
                area = (field[2] - field[0]) * (field[3] - field[1])
                density = draft.pieces / area
            return Generated(
                world=world,
                seed=int(seed),
                kind=kind,
                doorways=tuple(draft.doorways),
                passage=draft.passage,
                field=field,
                field_density=density,
            )
    raise WorldGenError(
        f"seed {seed}: no valid world in {MAX_TRIES} draws with these parameters "
        f"(last problem: {last[0]}); widen the arena or lower max_boxes / min_goal_area"
    )


def world_seeds(seed: int, count: int, held_out: bool = False) -> list[int]:
    """`count` distinct world seeds drawn by `seed` from the training or held-out space."""
    low, high = HELD_OUT_SEEDS if held_out else TRAIN_SEEDS
    rng = np.random.default_rng(seed)
    out: list[int] = []
    while len(out) < count:
        s = int(rng.integers(low, high))
        if s not in out:
            out.append(s)
    return out


def draw_training_world(rng: np.random.Generator, params: GenParams | None = None) -> Generated:
    """A world from the training seed space, its seed drawn from `rng` (`--world random`)."""
    return generate_world(int(rng.integers(*TRAIN_SEEDS)), params)


def params_for(kinds: list[str] | tuple[str, ...]) -> GenParams:
    """The generator's defaults drawing only `kinds` (sim.world_kinds)."""
    return GenParams(kinds=tuple(kinds))
