"""Can the robot get from the start to every goal of a world? An occupancy-grid check.

The arena is cut into square cells (`CELL` m); each cell centre gets its exact distance to
the nearest box or wall. A cell is free for the robot's centre when that distance is at
least `passage_radius(clearance)` = robot radius + clearance / 2: a gap is passable when
it is at least 2 × robot radius + clearance wide. A 4-connected flood fill from the start
then marks what the robot can reach. The world generator (worldgen.py) keeps only worlds
this check passes, and the tests hold the shipped worlds to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from sguide.common.sim.world import ROBOT_RADIUS, World

CELL = 0.05  # metres; generated doorways are wider than the minimum by two cells


def passage_radius(clearance: float) -> float:
    """Half the narrowest passable gap: the robot's radius plus half the clearance."""
    return ROBOT_RADIUS + clearance / 2


@dataclass(frozen=True)
class Occupancy:
    """Cell centres (`xs` columns, `ys` rows) and each centre's distance to the nearest
    box or wall (`distance`, [rows, columns], metres)."""

    xs: np.ndarray
    ys: np.ndarray
    distance: np.ndarray

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(row, column) of the cell whose centre is nearest to (x, y)."""
        col = int(np.clip(np.rint((x - self.xs[0]) / CELL), 0, len(self.xs) - 1))
        row = int(np.clip(np.rint((y - self.ys[0]) / CELL), 0, len(self.ys) - 1))
        return row, col


# Boxes whose footprint fits in a disc of this radius are measured only in a window of the
# grid around them (a field of many small obstacles would otherwise cost boxes x cells).
SMALL_BOX = 1.0
WINDOW = 1.0  # metres beyond a small box's disc that its window covers


def occupancy(world: World) -> Occupancy:
    """The distance grid of `world` (compiled form of World.obstacle_distance), exact.

    A small box is measured only in the window of cells within WINDOW of its disc; a cell
    left at WINDOW or more from everything measured then may still be nearer to a small box
    outside its window, so those cells are measured against every small box as well."""
    hx, hy = world.half_extents
    xs = np.arange(-hx + CELL / 2, hx, CELL)
    ys = np.arange(-hy + CELL / 2, hy, CELL)
    # Each box as its centre, cos and sin of its yaw, and half extents.
    boxes = np.array(
        [
            (*b.center, math.cos(b.yaw), math.sin(b.yaw), b.size[0] / 2, b.size[1] / 2)
            for b in world.boxes
        ],
        dtype=np.float64,
    ).reshape(-1, 6)
    return Occupancy(xs=xs, ys=ys, distance=_distance_grid(xs, ys, hx, hy, boxes))


@njit(cache=True)
def _box_distance(box: np.ndarray, x: float, y: float) -> float:
    c, s = box[2], box[3]
    dx, dy = x - box[0], y - box[1]
    ox = max(abs(c * dx + s * dy) - box[4], 0.0)
    oy = max(abs(-s * dx + c * dy) - box[5], 0.0)
    return math.hypot(ox, oy)


@njit(cache=True)
def _distance_grid(
    xs: np.ndarray, ys: np.ndarray, hx: float, hy: float, boxes: np.ndarray
) -> np.ndarray:
    rows, cols = len(ys), len(xs)
    out = np.empty((rows, cols))
    for r in range(rows):
        for c in range(cols):
            out[r, c] = min(hx - abs(xs[c]), hy - abs(ys[r]))
    small = np.zeros(len(boxes), dtype=np.bool_)
    for b in range(len(boxes)):
        box = boxes[b]
        radius = math.hypot(box[4], box[5])
        r0, r1, c0, c1 = 0, rows, 0, cols
        if radius <= SMALL_BOX:
            small[b] = True
            reach = radius + WINDOW
            c0, c1 = np.searchsorted(xs, box[0] - reach), np.searchsorted(xs, box[0] + reach)
            r0, r1 = np.searchsorted(ys, box[1] - reach), np.searchsorted(ys, box[1] + reach)
        for r in range(r0, r1):
            for c in range(c0, c1):
                d = _box_distance(box, xs[c], ys[r])
                if d < out[r, c]:
                    out[r, c] = d
    for r in range(rows):
        for c in range(cols):
            if out[r, c] >= WINDOW:
                for b in range(len(boxes)):
                    if small[b]:
                        d = _box_distance(boxes[b], xs[c], ys[r])
                        if d < out[r, c]:
                            out[r, c] = d
    return out


def flood_fill(free: np.ndarray, seed: tuple[int, int]) -> np.ndarray:
    """The cells of `free` (bool [rows, columns]) 4-connected to `seed`; empty if it is not free."""
    reached = np.zeros(free.shape, dtype=np.bool_)
    _fill(np.ascontiguousarray(free, dtype=np.bool_), int(seed[0]), int(seed[1]), reached)
    return reached


@njit(cache=True)
def _fill(free: np.ndarray, row: int, col: int, reached: np.ndarray) -> None:
    # A breadth-first fill with an explicit queue: a generated field world is checked several
    # times as clutter is carved, so the fill must be cheap (numba; cache=True keeps the
    # compiled code, as services/replay/kernels.py does).
    if not free[row, col]:
        return
    rows, cols = free.shape
    queue = np.empty(rows * cols, dtype=np.int64)
    queue[0] = row * cols + col
    reached[row, col] = True
    head, tail = 0, 1
    while head < tail:
        cell = queue[head]
        head += 1
        r, c = cell // cols, cell % cols
        for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            nr, nc = r + dr, c + dc
            if 0 <= nr < rows and 0 <= nc < cols and free[nr, nc] and not reached[nr, nc]:
                reached[nr, nc] = True
                queue[tail] = nr * cols + nc
                tail += 1


def goal_cells(world: World, grid: Occupancy) -> np.ndarray:
    """Cells whose centre satisfies the world's goal rule (World.is_goal_allowed)."""
    x, y = np.meshgrid(grid.xs, grid.ys)
    e = world.exclude_center
    allowed = ~((np.abs(x) < e) & (np.abs(y) < e)) & (grid.distance >= world.clearance)
    if world.goal_area is not None:
        x0, y0, x1, y1 = world.goal_area
        allowed &= (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    return allowed


def world_problems(world: World, clearance: float, min_goal_area: float = 0.0) -> list[str]:
    """What keeps the robot (radius + `clearance`) from reaching every goal; [] if nothing.

    Checked: the start is `passage_radius(clearance)` from everything; goals.clearance is at
    least that too (a goal must be a place the robot fits); the goal region covers at least
    `min_goal_area` m²; and every goal cell is reachable from the start (flood fill)."""
    need = passage_radius(clearance)
    problems = []
    start_distance = world.obstacle_distance(*world.start)
    if start_distance < need:
        problems.append(
            f"start.pose: {start_distance:.3f} m from the nearest obstacle, needs "
            f">= {need:.3f} (robot radius {ROBOT_RADIUS} + clearance {clearance:g} / 2)"
        )
    if world.clearance < need:
        problems.append(
            f"goals.clearance: {world.clearance:g} m is below the robot's {need:.3f} m "
            "(robot radius + clearance / 2): goals could lie where the robot does not fit"
        )
    grid = occupancy(world)
    goals = goal_cells(world, grid)
    area = float(goals.sum()) * CELL * CELL
    if area < min_goal_area:
        problems.append(
            f"goals: the free space holds {area:.2f} m² of allowed goals, needs "
            f">= {min_goal_area:g} m² (clearance {world.clearance:g} m)"
        )
    free = grid.distance >= need
    reached = flood_fill(free, grid.cell_of(*world.start))
    cut_off = goals & ~reached
    if cut_off.any() and not problems:
        rows, cols = np.nonzero(cut_off)
        problems.append(
            f"goals: {cut_off.sum() * CELL * CELL:.2f} m² of allowed goals are not reachable "
            f"from the start through gaps >= {2 * need:.3f} m, e.g. near "
            f"({grid.xs[cols[0]]:.2f}, {grid.ys[rows[0]]:.2f})"
        )
    return problems
