"""Geodesic distance to the goal: the length of the shortest path the robot's centre can
take around the obstacles, on the world's occupancy grid (occupancy.py, CELL = 5 cm).

`sim.progress_distance = geodesic` rewards Eq. 1's progress term on this distance instead of
the straight line: a detour through a doorway then earns reward, and driving into the wall
between the robot and the goal earns none (the straight-line distance rewards it and
punishes every step towards a door that leads away from the goal first). The observation
keeps the straight-line goal vector: the policy must still read the way from its scans.

The field is a Dijkstra from the goal's cell over the cells the robot's centre may occupy
(farther than the robot's radius from everything), 16-connected (the 8 neighbours and the
8 knight moves, each only when the cells it passes are free), which is within ~3 % of the
Euclidean length in the open. A position between cell centres reads the smallest of
(a nearby centre's distance + the straight step to that centre), so the distance changes
smoothly as the robot moves.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit

from sguide.common.sim.occupancy import CELL, Occupancy
from sguide.common.sim.world import ROBOT_RADIUS

# (row, column) steps: 8 neighbours and 8 knight moves.
_STEPS = np.array(
    [(0, 1), (1, 0), (0, -1), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1),
     (1, 2), (2, 1), (-1, 2), (-2, 1), (1, -2), (2, -1), (-1, -2), (-2, -1)],
    dtype=np.int64,
)  # fmt: skip
_LENGTHS = np.hypot(_STEPS[:, 0], _STEPS[:, 1])


@njit(cache=True)
def _passable(free: np.ndarray, r: int, c: int, dr: int, dc: int) -> bool:
    """Whether the step (dr, dc) from free cell (r, c) stays on free cells: its end, and the
    cells a diagonal or knight move cuts across."""
    rows, cols = free.shape
    r2, c2 = r + dr, c + dc
    if r2 < 0 or r2 >= rows or c2 < 0 or c2 >= cols or not free[r2, c2]:
        return False
    if abs(dr) == 1 and abs(dc) == 1:
        return free[r + dr, c] and free[r, c + dc]
    if abs(dr) == 2:  # knight move: the two cells of the row it passes
        return free[r + dr // 2, c] and free[r + dr // 2, c + dc]
    if abs(dc) == 2:
        return free[r, c + dc // 2] and free[r + dr, c + dc // 2]
    return True


@njit(cache=True)
def _dijkstra(free: np.ndarray, goal_r: int, goal_c: int, steps, lengths) -> np.ndarray:
    """Path length in cells from (goal_r, goal_c) to every free cell; inf where unreachable."""
    rows, cols = free.shape
    dist = np.full((rows, cols), np.inf)
    dist[goal_r, goal_c] = 0.0
    heap = [(0.0, goal_r * cols + goal_c)]
    while heap:
        d, idx = heapq.heappop(heap)
        r, c = idx // cols, idx % cols
        if d > dist[r, c]:
            continue
        for k in range(steps.shape[0]):
            dr, dc = steps[k, 0], steps[k, 1]
            if not _passable(free, r, c, dr, dc):
                continue
            nd = d + lengths[k]
            if nd < dist[r + dr, c + dc]:
                dist[r + dr, c + dc] = nd
                heapq.heappush(heap, (nd, (r + dr) * cols + c + dc))
    return dist


class GeodesicField:
    """Distances (m) from one goal over one world's grid; `distance(x, y)` reads it."""

    def __init__(self, grid: Occupancy, goal: tuple[float, float]) -> None:
        self.grid = grid
        self.goal = (float(goal[0]), float(goal[1]))
        free = grid.distance > ROBOT_RADIUS
        g_row, g_col = grid.cell_of(*self.goal)
        free[g_row, g_col] = True  # the goal's own cell, even if the goal is near a wall
        self.metres = _dijkstra(free, g_row, g_col, _STEPS, _LENGTHS) * CELL
        # From the goal's cell centre to the goal itself.
        cx, cy = grid.xs[g_col], grid.ys[g_row]
        self._goal_offset = math.hypot(cx - self.goal[0], cy - self.goal[1])

    def distance(self, x: float, y: float) -> float:
        """Geodesic distance from (x, y) to the goal (the straight line within a cell of the
        goal); inf where no cell around (x, y) reaches the goal."""
        straight = math.hypot(x - self.goal[0], y - self.goal[1])
        if straight <= CELL:
            return straight
        g = self.grid
        row, col = g.cell_of(x, y)
        best = math.inf
        for r in range(max(row - 1, 0), min(row + 2, len(g.ys))):
            for c in range(max(col - 1, 0), min(col + 2, len(g.xs))):
                d = self.metres[r, c]
                if d < math.inf:
                    best = min(best, d + math.hypot(x - g.xs[c], y - g.ys[r]))
        if best == math.inf:
            return best
        return max(best - self._goal_offset, straight)  # never shorter than the straight line
