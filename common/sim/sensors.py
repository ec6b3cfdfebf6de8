"""The laser scanner (rays cast in the scan plane, raycast.py) and the depth camera (tiny
renderer).

Both follow common/obs.py: laser beam i at −fov/2 + i·fov/(n−1), right to left; depth
images row-major, top row first, left column first, linear z-depth scaled d/range in [0, 1].

A scan as a real driver reports it (REP-117: `inf` no return, `-inf` too close, `NaN`
invalid) becomes policy input through `scan_fractions`, the same way for the sim and a robot.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
from numba import njit

from sguide.common.mount import LaserMount
from sguide.common.obs import ObsLayout
from sguide.common.sim.raycast import cast, nearest_per_beam, world_segments
from sguide.common.sim.world import World


class Laser:
    """A planar scanner at `height` above the floor, centred on the robot base (or where
    `mount` puts it: `sguide robot-sim --laser-mount`, common/mount.py).

    Each beam is the nearest return of `rays` rays spread over its sector
    (`ObsLayout.beam_sectors`), as the robot path reduces a real scan's samples, so an
    obstacle narrower than the beam spacing is seen as a real scanner sees it. The rays are
    cast in the scan plane against the world's boxes and walls (common/sim/raycast.py), the
    points pybullet's ray test finds in the same scene, at a fraction of its cost; the
    scanner sits above the base's top, so no ray can hit the robot itself.
    """

    def __init__(
        self,
        world: World,
        layout: ObsLayout,
        height: float,
        rays: int = 1,
        mount: LaserMount | None = None,
    ) -> None:
        if rays < 1:
            raise ValueError(f"rays per beam = {rays}: must be >= 1")
        self.beams, self.rays = layout.beams, rays
        self.max_range = layout.max_range
        angles = layout.sector_ray_angles(rays)
        # Every ray lies in its own beam's sector: the rule the robot path reduces by.
        expected = np.repeat(np.arange(self.beams), rays)
        assert np.array_equal(layout.beam_sectors(angles), expected), "rays outside sectors"
        self.mount = mount or LaserMount()
        # sim.laser_spacing = authors_gap: cast the whole even scan it subsamples, keep
        # the samples their code keeps (beam i = raw sample pick[i]).
        self.pick: np.ndarray | None = None
        if layout.beam_spacing != "even":
            if rays != 1:
                raise ValueError(f"laser spacing {layout.beam_spacing} takes 1 ray per beam")
            n = layout.raw_samples
            angles = np.linspace(-np.radians(layout.fov_deg) / 2, np.radians(layout.fov_deg) / 2, n)
            self.pick = np.searchsorted(angles, layout.beam_angles() - 1e-9)
        directions = self.mount.ray_angles(angles)  # in the base frame, evenly spaced
        # An upside-down laser sweeps the other way: cast from its last ray, read reversed.
        self.reversed = len(directions) > 1 and directions[1] < directions[0]
        self.first = float(directions[-1] if self.reversed else directions[0])
        self.step = float(abs(directions[1] - directions[0])) if len(directions) > 1 else 1.0
        self.segments = world_segments(world, height)
        self._hits = np.empty(len(angles))

    def fractions(self, pose: tuple[float, float, float]) -> np.ndarray:
        """Hit fraction of each beam in [0, 1] (1 = nothing within range); range = f·max_range:
        the nearest of its rays, from the base at `pose` (x, y, yaw)."""
        x, y, yaw = pose
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = x + c * self.mount.x - s * self.mount.y, y + s * self.mount.x + c * self.mount.y
        cast(self.segments, ox, oy, yaw + self.first, self.step, self.max_range, self._hits)
        hits = self._hits[::-1] if self.reversed else self._hits
        if self.pick is not None:
            return hits[self.pick].copy()
        beams = np.empty(self.beams)
        nearest_per_beam(np.ascontiguousarray(hits), self.rays, beams)
        return beams


class DepthCamera:
    """A forward-looking pinhole depth camera at the base centre, `height` above the floor.

    Linear z-depth (along the optical axis), scaled d/far in [0, 1]; 1 = nothing nearer
    than the far clip. The camera sits above the base, outside its own view.
    """

    def __init__(self, client: int, layout: ObsLayout, height: float, near: float) -> None:
        self.client = client
        self.width, self.height_px = layout.width, layout.height
        self.far, self.near = layout.max_range, near
        self.mount_height = height
        hfov = math.radians(layout.fov_deg)
        vfov = 2 * math.atan(math.tan(hfov / 2) * self.height_px / self.width)
        self.projection = p.computeProjectionMatrixFOV(
            math.degrees(vfov), self.width / self.height_px, near, self.far, physicsClientId=client
        )
        # z = far·near / (far − (far − near)·buffer), divided by far for the observation.
        self._a = self.near
        self._b = self.far - self.near

    def frame(self, x: float, y: float, yaw: float) -> np.ndarray:
        """One image as a flat float32 array of H·W scaled depths, row-major."""
        h = self.mount_height
        view = p.computeViewMatrix(
            [x, y, h],
            [x + math.cos(yaw), y + math.sin(yaw), h],
            [0, 0, 1],
            physicsClientId=self.client,
        )
        image = p.getCameraImage(
            self.width,
            self.height_px,
            view,
            self.projection,
            shadow=0,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        buffer = np.asarray(image[3], dtype=np.float32).reshape(-1)
        scaled = self._a / (self.far - self._b * buffer)
        return np.clip(scaled, 0.0, 1.0, out=scaled)


def rep117_scan(fractions: np.ndarray, max_range: float) -> np.ndarray:
    """Ranges in metres as a driver reports them: `inf` where a beam hit nothing in range."""
    return scan_and_ranges(fractions, max_range)[0]


def scan_and_ranges(fractions: np.ndarray, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """(the REP-117 scan, `rep117_scan`; the ranges in metres, fraction x max_range, with no
    `inf`) of hit fractions, in one compiled pass: the env needs both at every step."""
    f = np.ascontiguousarray(fractions, dtype=np.float64)
    scan, ranges = np.empty_like(f), np.empty_like(f)
    if f.ndim == 1:
        _scan_and_ranges(f, max_range, scan, ranges)
    else:
        _scan_and_ranges(f.reshape(-1), max_range, scan.reshape(-1), ranges.reshape(-1))
    return scan, ranges


@njit(cache=True)
def _scan_and_ranges(
    fractions: np.ndarray, max_range: float, scan: np.ndarray, ranges: np.ndarray
) -> None:
    for i in range(fractions.size):
        ranges[i] = fractions[i] * max_range
        scan[i] = math.inf if fractions[i] >= 1.0 else ranges[i]


def scan_fractions(scan: np.ndarray, max_range: float) -> np.ndarray:
    """Policy input of a REP-117 scan: each range / max_range, in [0, 1].

    `inf` (no return) reads as max range, like a beam that hit nothing; `-inf` (too close) as
    0; `NaN` (invalid) is interpolated from the nearest valid beams of the same scan (as
    ROS laser_filters' InterpolationFilter does: no state across scans), or max range when
    no beam is valid. Finite ranges are clipped to [0, max_range]."""
    out = np.clip(np.nan_to_num(scan, nan=np.nan, posinf=max_range, neginf=0.0), 0.0, max_range)
    invalid = np.isnan(out)
    if invalid.all():
        out[:] = max_range
    elif invalid.any():
        index = np.arange(len(out))
        out[invalid] = np.interp(index[invalid], index[~invalid], out[~invalid])
    return out / max_range
