"""Can the robot get from the start to every goal of a world? An occupancy-grid check.

The arena is cut into square cells (`CELL` m); each cell centre gets its exact distance to
the nearest box or wall. A cell is free for the robot's centre when that distance is at
least `passage_radius(clearance)` = robot radius + clearance / 2: a gap is passable when
it is at least 2 × robot radius + clearance wide. A 4-connected flood fill from the start
then marks what the robot can reach. The world generator (worldgen.py) keeps only worlds
this check passes, and the tests hold the shipped worlds to it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


def occupancy(world: World) -> Occupancy:
    """The distance grid of `world` (vectorised form of World.obstacle_distance)."""
    hx, hy = world.half_extents
    xs = np.arange(-hx + CELL / 2, hx, CELL)
    ys = np.arange(-hy + CELL / 2, hy, CELL)
    x, y = np.meshgrid(xs, ys)
    distance = np.minimum(hx - np.abs(x), hy - np.abs(y))
    for box in world.boxes:
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        dx, dy = x - box.center[0], y - box.center[1]
        ox = np.maximum(np.abs(c * dx + s * dy) - box.size[0] / 2, 0.0)
        oy = np.maximum(np.abs(-s * dx + c * dy) - box.size[1] / 2, 0.0)
        np.minimum(distance, np.hypot(ox, oy), out=distance)
    return Occupancy(xs=xs, ys=ys, distance=distance)


def flood_fill(free: np.ndarray, seed: tuple[int, int]) -> np.ndarray:
    """The cells of `free` (bool [rows, columns]) 4-connected to `seed`; empty if it is not free."""
    reached = np.zeros_like(free)
    if not free[seed]:
        return reached
    reached[seed] = True
    count = 1
    while True:
        # Several dilation steps between the (costlier) convergence checks.
        for _ in range(8):
            grown = reached.copy()
            grown[1:] |= reached[:-1]
            grown[:-1] |= reached[1:]
            grown[:, 1:] |= reached[:, :-1]
            grown[:, :-1] |= reached[:, 1:]
            reached = grown & free
        new_count = int(reached.sum())
        if new_count == count:
            return reached
        count = new_count


def goal_cells(world: World, grid: Occupancy) -> np.ndarray:
    """Cells whose centre satisfies the world's goal rule (World.is_goal_allowed)."""
    x, y = np.meshgrid(grid.xs, grid.ys)
    e = world.exclude_center
    outside = ~((np.abs(x) < e) & (np.abs(y) < e))
    return outside & (grid.distance >= world.clearance)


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
