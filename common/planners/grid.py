"""Occupancy grids for the planner baselines: cells over the arena, each holding its clearance.

A cell's clearance is the distance (m) from its centre to the nearest known obstacle. The
global planner blocks cells closer than the robot radius + a safety clearance (the inflation
of a move_base costmap) and makes cells within an inflation radius dearer to cross.

- `world_clearance`: the true map, from the world file's boxes and walls (Oracle).
- `SeenMap`: what the laser has hit so far (MoveBase without a map, and the local planner's
  memory of obstacles that have left the field of view).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sguide.common.sim.world import World


@dataclass(frozen=True)
class Grid:
    """Square cells of `resolution` m over the arena; cell (i, j) is row i (y), column j (x)."""

    origin: tuple[float, float]  # (x, y) of the lower-left corner of cell (0, 0)
    resolution: float
    shape: tuple[int, int]  # (rows, columns)

    @classmethod
    def for_world(cls, world: World, resolution: float) -> Grid:
        """A grid covering `world`'s arena (walls on its border)."""
        if not resolution > 0:
            raise ValueError(f"grid resolution must be > 0 m, got {resolution!r}")
        hx, hy = world.half_extents
        shape = (math.ceil(2 * hy / resolution), math.ceil(2 * hx / resolution))
        return cls(origin=(-hx, -hy), resolution=resolution, shape=shape)

    def cell(self, x: float, y: float) -> tuple[int, int]:
        """The cell holding (x, y), clamped to the grid."""
        j = int((x - self.origin[0]) // self.resolution)
        i = int((y - self.origin[1]) // self.resolution)
        return min(max(i, 0), self.shape[0] - 1), min(max(j, 0), self.shape[1] - 1)

    def center(self, i: int, j: int) -> tuple[float, float]:
        r = self.resolution
        return self.origin[0] + (j + 0.5) * r, self.origin[1] + (i + 0.5) * r

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        """x and y of every cell centre, each of `shape`."""
        r = self.resolution
        xs = self.origin[0] + (np.arange(self.shape[1]) + 0.5) * r
        ys = self.origin[1] + (np.arange(self.shape[0]) + 0.5) * r
        return np.meshgrid(xs, ys)

    def window(self, x: float, y: float, radius: float) -> tuple[slice, slice]:
        """Row and column slices of the cells within `radius` of (x, y) (a square)."""
        i0, j0 = self.cell(x - radius, y - radius)
        i1, j1 = self.cell(x + radius, y + radius)
        return slice(i0, i1 + 1), slice(j0, j1 + 1)


def world_clearance(world: World, grid: Grid) -> np.ndarray:
    """Each cell centre's distance to the nearest box or wall of `world` (the true map)."""
    xs, ys = grid.centers()
    return np.vectorize(world.obstacle_distance, otypes=[np.float64])(xs, ys)


class SeenMap:
    """The obstacles the laser has hit: one remembered hit point per cell, and the clearance
    of every cell to those points up to `reach` m (beyond it, `inf`: nothing known)."""

    def __init__(self, grid: Grid, reach: float) -> None:
        self.grid, self.reach = grid, reach
        self.clearance = np.full(grid.shape, np.inf)
        self.occupied = np.zeros(grid.shape, dtype=bool)
        self.hits = np.zeros((*grid.shape, 2))  # the latest hit point in each occupied cell
        self._xs, self._ys = grid.centers()

    def mark(self, points: np.ndarray) -> int:
        """Record hit points ([N, 2], world frame); returns how many cells became occupied."""
        new = 0
        for x, y in points:
            i, j = self.grid.cell(x, y)
            self.hits[i, j] = (x, y)
            new += not self.occupied[i, j]
            self.occupied[i, j] = True
            rows, cols = self.grid.window(x, y, self.reach)
            d = np.hypot(self._xs[rows, cols] - x, self._ys[rows, cols] - y)
            np.minimum(self.clearance[rows, cols], d, out=self.clearance[rows, cols])
        return new

    def points_near(self, x: float, y: float, radius: float) -> np.ndarray:
        """The remembered hit points in the cells within `radius` of (x, y), [N, 2]."""
        rows, cols = self.grid.window(x, y, radius)
        return self.hits[rows, cols][self.occupied[rows, cols]]
