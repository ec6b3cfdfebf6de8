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

`sim.goal_observation = path` also shows the policy the way: `waypoint(x, y)` follows a
planned path (a second Dijkstra whose steps cost more near walls, like a planner's
inflation) downhill from the robot and returns its farthest point that a straight drive
reaches clear of the walls, the way a navigation stack's global planner hands its local
planner a carrot on the plan.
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
# The waypoint's path (sim.goal_observation = path) costs more per metre nearer than
# PATH_INFLATION to an obstacle: up to INFLATION_COST times at the robot's radius.
PATH_INFLATION = 0.5
INFLATION_COST = 4.0
# A straight drive to the waypoint keeps this far (m) beyond the robot's radius off the walls.
PATH_MARGIN = 0.1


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
def _dijkstra(
    free: np.ndarray, weight: np.ndarray, goal_r: int, goal_c: int, steps, lengths
) -> np.ndarray:
    """Path cost in cells from (goal_r, goal_c) to every free cell, a step costing its length
    times the mean `weight` of its two end cells; inf where unreachable."""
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
            nd = d + lengths[k] * 0.5 * (weight[r, c] + weight[r + dr, c + dc])
            if nd < dist[r + dr, c + dc]:
                dist[r + dr, c + dc] = nd
                heapq.heappush(heap, (nd, (r + dr) * cols + c + dc))
    return dist


@njit(cache=True)
def _downhill(free, weight, dist, row, col, steps, lengths):
    """The cells of the path from (row, col) down the cost field `dist` to the goal's cell,
    each step to the neighbour whose cost plus the step's is smallest: the cheapest path, as
    Dijkstra built it. Rows and columns, (row, col) first."""
    rows, cols = [row], [col]
    while dist[row, col] > 0.0:
        here, best, best_k = dist[row, col], math.inf, -1
        for k in range(steps.shape[0]):
            dr, dc = steps[k, 0], steps[k, 1]
            if not _passable(free, row, col, dr, dc) or dist[row + dr, col + dc] >= here:
                continue
            step = lengths[k] * 0.5 * (weight[row, col] + weight[row + dr, col + dc])
            d = dist[row + dr, col + dc] + step  # == here on a cheapest path
            if d < best:
                best, best_k = d, k
        if best_k < 0:  # no neighbour nearer the goal: cannot happen on a Dijkstra field
            break
        row += steps[best_k, 0]
        col += steps[best_k, 1]
        rows.append(row)
        cols.append(col)
    return np.array(rows), np.array(cols)


@njit(cache=True)
def _clear_line(clearance, x0, y0, x1, y1, left, bottom, required):
    """Whether every cell the segment (x0, y0)→(x1, y1) passes (sampled each half cell) is
    at least `required` from the nearest obstacle."""
    n = int(math.ceil(math.hypot(x1 - x0, y1 - y0) / (0.5 * CELL))) + 1
    rows, cols = clearance.shape
    for i in range(n + 1):
        t = i / n
        c = int(round((x0 + t * (x1 - x0) - left) / CELL))
        r = int(round((y0 + t * (y1 - y0) - bottom) / CELL))
        c = min(max(c, 0), cols - 1)
        r = min(max(r, 0), rows - 1)
        if clearance[r, c] < required:
            return False
    return True


@njit(cache=True)
def _farthest_clear(clearance, rows, cols, x, y, left, bottom, required):
    """The index of the last path cell a straight line from (x, y) reaches at `required`
    clearance (the path's second cell if none does: the first step along it)."""
    for i in range(len(rows) - 1, 0, -1):
        px, py = left + cols[i] * CELL, bottom + rows[i] * CELL
        if _clear_line(clearance, x, y, px, py, left, bottom, required):
            return i
    return min(1, len(rows) - 1)


class GeodesicField:
    """Distances (m) from one goal over one world's grid; `distance(x, y)` reads it."""

    def __init__(self, grid: Occupancy, goal: tuple[float, float]) -> None:
        self.grid = grid
        self.goal = (float(goal[0]), float(goal[1]))
        free = grid.distance > ROBOT_RADIUS
        g_row, g_col = grid.cell_of(*self.goal)
        free[g_row, g_col] = True  # the goal's own cell, even if the goal is near a wall
        self._free = free
        self._g_cell = (g_row, g_col)
        self.metres = _dijkstra(free, np.ones(free.shape), g_row, g_col, _STEPS, _LENGTHS) * CELL
        self._path_cost: np.ndarray | None = None  # made by the first waypoint()
        self._last_query: tuple[float, float] | None = None
        self._last_distance = math.inf
        # From the goal's cell centre to the goal itself.
        cx, cy = grid.xs[g_col], grid.ys[g_row]
        self._goal_offset = math.hypot(cx - self.goal[0], cy - self.goal[1])

    def _entry(self, x: float, y: float) -> tuple[float, int, int]:
        """The smallest (a cell's distance + the straight step to its centre) over the
        cells around (x, y), and that cell; inf (and the cell of (x, y)) where none reaches
        the goal."""
        g = self.grid
        row, col = g.cell_of(x, y)
        best, best_cell = math.inf, (row, col)
        for r in range(max(row - 1, 0), min(row + 2, len(g.ys))):
            for c in range(max(col - 1, 0), min(col + 2, len(g.xs))):
                d = self.metres[r, c]
                if d < math.inf:
                    d += math.hypot(x - g.xs[c], y - g.ys[r])
                    if d < best:
                        best, best_cell = d, (r, c)
        return best, *best_cell

    def distance(self, x: float, y: float) -> float:
        """Geodesic distance from (x, y) to the goal (the straight line within a cell of the
        goal); inf where no cell around (x, y) reaches the goal. The last answer is kept:
        an env step with sim.goal_observation = path and geodesic progress asks twice."""
        if (x, y) == self._last_query:
            return self._last_distance
        self._last_query, self._last_distance = (x, y), self._distance(x, y)
        return self._last_distance

    def _distance(self, x: float, y: float) -> float:
        straight = math.hypot(x - self.goal[0], y - self.goal[1])
        if straight <= CELL:
            return straight
        best = self._entry(x, y)[0]
        if best == math.inf:
            return best
        return max(best - self._goal_offset, straight)  # never shorter than the straight line

    def _planned_cost(self) -> np.ndarray:
        """The planned path's cost field, made on first use."""
        if self._path_cost is None:
            # The planned path keeps off the walls where there is room (a planner's
            # inflation): the shortest path grazes every corner at the robot's radius.
            g = self.grid
            near = np.clip((PATH_INFLATION - g.distance) / (PATH_INFLATION - ROBOT_RADIUS), 0, 1)
            self._weight = 1.0 + (INFLATION_COST - 1.0) * near
            self._path_cost = _dijkstra(self._free, self._weight, *self._g_cell, _STEPS, _LENGTHS)
        return self._path_cost

    def _path_start(self, x: float, y: float) -> tuple[int, int] | None:
        """The cell by (x, y) the planned path starts from; None where none reaches the goal."""
        best, row, col = self._entry(x, y)
        if best == math.inf or not math.isfinite(self._planned_cost()[row, col]):
            return None
        return row, col

    def _path_cells(self, row: int, col: int) -> tuple[np.ndarray, np.ndarray]:
        """Rows and columns of the planned path from cell (row, col) to the goal's."""
        cost = self._planned_cost()
        return _downhill(self._free, self._weight, cost, row, col, _STEPS, _LENGTHS)

    def path(self, x: float, y: float) -> np.ndarray | None:
        """The planned path from (x, y) to the goal, (n, 2) metres: (x, y) first, then the
        cells' centres, then the goal (what a global planner publishes); None where no cell
        around (x, y) reaches the goal."""
        start = self._path_start(x, y)
        if start is None:
            return None
        rows, cols = self._path_cells(*start)
        g = self.grid
        return np.vstack([(x, y), np.column_stack([g.xs[cols], g.ys[rows]]), self.goal])

    def waypoint(self, x: float, y: float) -> tuple[float, float] | None:
        """Where to head from (x, y): the farthest point of the planned path that a straight
        drive from (x, y) reaches clear of the walls (by PATH_MARGIN beyond the robot's
        radius, or by what the robot has now if less). In the open that is the goal; round a
        corner, the corner's far side. None where no cell around (x, y) reaches the goal."""
        start = self._path_start(x, y)
        if start is None:
            return None
        g = self.grid
        required = min(ROBOT_RADIUS + PATH_MARGIN, float(g.distance[g.cell_of(x, y)]))
        left, bottom = float(g.xs[0]), float(g.ys[0])
        if _clear_line(g.distance, x, y, *self.goal, left, bottom, required):
            return self.goal  # in sight: no path to walk
        rows, cols = self._path_cells(*start)
        i = _farthest_clear(g.distance, rows, cols, x, y, left, bottom, required)
        return float(g.xs[cols[i]]), float(g.ys[rows[i]])
