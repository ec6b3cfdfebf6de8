"""The sim laser's rays, cast in the plane against a world's boxes and walls (compiled).

Every obstacle of a world file is an upright box standing on the floor and the scan is a
horizontal plane, so a ray's first hit is where it crosses the nearest edge of a box's
footprint (or the arena's wall) — the same point pybullet's `rayTestBatch` finds against the
scene's boxes (tests/test_sim.py checks the two agree on random poses). Cast here, a scan of
several rays per beam (sim.laser_rays) costs a few tens of microseconds where pybullet
spends a few microseconds per ray.

`world_segments(world, height)` lists the edges the scan plane at `height` meets: each box
taller than that gives its four footprint edges; the walls give the arena's inner border.
`cast(...)` fills one hit fraction per ray of an evenly spaced fan. Each edge is tried only
against the rays inside the angle it subtends from the sensor, so a field of hundreds of
small obstacles costs little more than a bare room.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sguide.common.sim.world import World


def world_segments(world: World, height: float) -> np.ndarray:
    """(n, 4) float64: x1, y1, x2, y2 of every obstacle edge the plane at `height` meets."""
    hx, hy = world.half_extents
    corners = [(hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy)]
    edges = []
    if world.wall_height > height:
        edges += [(*corners[i], *corners[(i + 1) % 4]) for i in range(4)]
    for box in world.boxes:
        if box.height > height:
            c = box.corners()
            edges += [(*c[i], *c[(i + 1) % 4]) for i in range(4)]
    return np.array(edges, dtype=np.float64).reshape(-1, 4)


@njit(cache=True)
def _wrap(a: float) -> float:
    """`a` in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def cast(
    segments: np.ndarray,
    ox: float,
    oy: float,
    first: float,
    step: float,
    max_range: float,
    out: np.ndarray,
) -> None:
    """Hit fractions (distance / max_range; 1 = nothing within range) of the len(out) rays
    from (ox, oy) at world angles first + i * step (step > 0), into `out`."""
    n = len(out)
    out[:] = 1.0
    span = (n - 1) * step
    for s in range(len(segments)):
        x1, y1 = segments[s, 0] - ox, segments[s, 1] - oy
        x2, y2 = segments[s, 2] - ox, segments[s, 3] - oy
        ex, ey = x2 - x1, y2 - y1
        # Skip edges wholly beyond range: the nearest point of the edge to the sensor.
        length2 = ex * ex + ey * ey
        u = 0.0 if length2 <= 0.0 else min(max(-(x1 * ex + y1 * ey) / length2, 0.0), 1.0)
        if math.hypot(x1 + u * ex, y1 + u * ey) > max_range:
            continue
        # The arc of angles the edge subtends (< pi: the sensor is not on it), from `first`.
        a1 = _wrap(math.atan2(y1, x1) - first)
        sweep = _wrap(math.atan2(y2, x2) - math.atan2(y1, x1))
        lo, hi = (a1, a1 + sweep) if sweep >= 0.0 else (a1 + sweep, a1)
        for shift in (0.0, 2.0 * math.pi):  # the arc may sit across the -pi/pi seam
            a_lo, a_hi = lo + shift, hi + shift
            if a_hi < -1e-9 or a_lo > span + 1e-9:
                continue
            k0 = max(int(math.ceil(a_lo / step - 1e-9)), 0)
            k1 = min(int(math.floor(a_hi / step + 1e-9)), n - 1)
            for k in range(k0, k1 + 1):
                theta = first + k * step
                dx, dy = math.cos(theta), math.sin(theta)
                denom = dx * ey - dy * ex
                if abs(denom) < 1e-12:
                    continue  # the ray runs along the edge: the edges beside it end it
                t = (x1 * ey - y1 * ex) / denom
                along = (x1 * dy - y1 * dx) / denom
                if t >= 0.0 and -1e-12 <= along <= 1.0 + 1e-12:
                    fraction = t / max_range
                    if fraction < out[k]:
                        out[k] = fraction


@njit(cache=True)
def nearest_per_beam(hits: np.ndarray, rays: int, out: np.ndarray) -> None:
    """out[b] = the smallest of hits[b * rays : (b + 1) * rays]: each beam's nearest ray."""
    for b in range(len(out)):
        best = hits[b * rays]
        for j in range(1, rays):
            if hits[b * rays + j] < best:
                best = hits[b * rays + j]
        out[b] = best
