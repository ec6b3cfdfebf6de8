"""The global planner: A* (networkx) over an 8-connected grid of clearances, like move_base's
navfn: cells closer than `lethal` to an obstacle are blocked, cells within `inflation` cost more
the closer they are. A straight segment is taken as it is when no cell along it is blocked.
"""

from __future__ import annotations

import math
from functools import lru_cache

import networkx as nx
import numpy as np

from sguide.common.planners.grid import Grid

# Cost factor of a cell at the lethal distance (1 at `inflation` and beyond).
INFLATION_COST = 4.0
_NEIGHBOURS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2)))


@lru_cache(maxsize=4)
def grid_graph(rows: int, cols: int) -> nx.Graph:
    """The 8-connected graph of a rows × cols grid: node i·cols + j, edge `length` in cells."""
    g = nx.Graph()
    g.add_nodes_from(range(rows * cols))
    for di, dj, length in _NEIGHBOURS:
        for i in range(rows - di):
            for j in range(max(0, -dj), min(cols, cols - dj)):
                g.add_edge(i * cols + j, (i + di) * cols + j + dj, length=length)
    return g


def cells_along(grid: Grid, a: np.ndarray, b: np.ndarray) -> list[tuple[int, int]]:
    """The cells the segment a→b passes through, sampled every half cell, in order."""
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / (grid.resolution / 2))) + 1)
    return [grid.cell(*(a + t * (b - a))) for t in np.linspace(0.0, 1.0, n)]


def segment_is_free(
    grid: Grid, clearance: np.ndarray, a: np.ndarray, b: np.ndarray, lethal: float
) -> bool:
    """True when no cell along a→b, except b's own, is closer than `lethal` to an obstacle."""
    end = grid.cell(*b)
    return all(clearance[c] >= lethal for c in cells_along(grid, a, b) if c != end)


def plan_path(
    grid: Grid,
    clearance: np.ndarray,
    start: np.ndarray,
    goal: np.ndarray,
    lethal: float,
    inflation: float,
) -> np.ndarray | None:
    """Waypoints [M, 2] from `start` to `goal` (both included), or None when the goal cannot
    be reached without crossing a blocked cell. The start and goal cells are never blocked:
    the robot is at one, and a goal may lie closer to a wall than the lethal distance. A robot
    already nearer an obstacle than `lethal` may leave at the clearance it has."""
    start, goal = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
    s_cell, g_cell = grid.cell(*start), grid.cell(*goal)
    lethal = min(lethal, float(clearance[s_cell]) - grid.resolution / 2)
    if segment_is_free(grid, clearance, start, goal, lethal):
        return np.stack([start, goal])
    rows, cols = grid.shape
    source, target = s_cell[0] * cols + s_cell[1], g_cell[0] * cols + g_cell[1]
    flat = clearance.ravel()
    closeness = np.clip((inflation - flat) / max(inflation - lethal, 1e-9), 0.0, 1.0)
    cost = (1.0 + (INFLATION_COST - 1.0) * closeness).tolist()
    blocked = (flat < lethal).tolist()
    blocked[source] = blocked[target] = False

    def weight(u: int, v: int, edge: dict) -> float | None:
        if blocked[v]:
            return None
        return edge["length"] * 0.5 * (cost[u] + cost[v])

    def heuristic(u: int, v: int) -> float:
        return math.hypot(u // cols - v // cols, u % cols - v % cols)

    try:
        nodes = nx.astar_path(grid_graph(rows, cols), source, target, heuristic, weight)
    except nx.NetworkXNoPath:
        return None
    cells = [grid.center(n // cols, n % cols) for n in nodes[1:-1]]
    return np.array([tuple(start), *cells, tuple(goal)])


class PathTracker:
    """A polyline to follow: where the robot is along it and the point `lookahead` m further."""

    def __init__(self, waypoints: np.ndarray) -> None:
        self.points = np.asarray(waypoints, dtype=float)
        self.segment = 0  # the robot's progress: it never moves back to an earlier segment

    def _project(self, p: np.ndarray, k: int) -> tuple[float, np.ndarray]:
        a, b = self.points[k], self.points[k + 1]
        ab = b - a
        t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
        q = a + t * ab
        return float(np.linalg.norm(p - q)), q

    def update(self, p: np.ndarray) -> float:
        """Advance to the nearest segment ahead (within a few); return the distance to the path."""
        best, best_d = self.segment, math.inf
        for k in range(self.segment, min(self.segment + 8, len(self.points) - 1)):
            d, _ = self._project(p, k)
            if d < best_d - 1e-9:
                best, best_d = k, d
        self.segment = best
        return best_d

    def carrot(self, p: np.ndarray, lookahead: float) -> np.ndarray:
        """The point `lookahead` m along the path past the robot's projection on it."""
        _, q = self._project(p, self.segment)
        left = lookahead
        for k in range(self.segment, len(self.points) - 1):
            b = self.points[k + 1]
            step = float(np.linalg.norm(b - q))
            if step >= left:
                return q + (b - q) * (left / step)
            left -= step
            q = b
        return self.points[-1].copy()

    def is_blocked(self, grid: Grid, clearance: np.ndarray, lethal: float) -> bool:
        """True when a known obstacle now blocks the rest of the path."""
        return not all(
            segment_is_free(grid, clearance, self.points[k], self.points[k + 1], lethal)
            for k in range(self.segment, len(self.points) - 1)
        )
