"""The laser scanner (one rayTestBatch per scan) and the depth camera (tiny renderer).

Both follow common/obs.py: laser beam i at −fov/2 + i·fov/(n−1), right to left; depth
images row-major, top row first, left column first, linear z-depth scaled d/range in [0, 1].

A scan as a real driver reports it (REP-117: `inf` no return, `-inf` too close, `NaN`
invalid) becomes policy input through `scan_fractions`, the same way for the sim and a robot.
"""

from __future__ import annotations

import math
from operator import itemgetter

import numpy as np
import pybullet as p

from sguide.common.mount import LaserMount
from sguide.common.obs import ObsLayout
from sguide.common.sim.scene import BASE_Z

_HIT_FRACTION = itemgetter(2)


class Laser:
    """A planar scanner at `height` above the floor, centred on the robot base (or where
    `mount` puts it: `sguide robot-sim --laser-mount`, common/mount.py).

    Each beam is the nearest return of `rays` rays spread over its sector
    (`ObsLayout.beam_sectors`), as the robot path reduces a real scan's samples, so an
    obstacle narrower than the beam spacing is seen as a real scanner sees it. One
    rayTestBatch per scan, the rays given in the base's own frame (pybullet's
    `parentObjectUniqueId`), so a scan needs no per-step geometry in Python. The scanner
    sits above the base's top, so no ray starts inside the robot and none can hit it.
    """

    def __init__(
        self,
        client: int,
        robot: int,
        layout: ObsLayout,
        height: float,
        rays: int = 1,
        mount: LaserMount | None = None,
    ) -> None:
        if rays < 1:
            raise ValueError(f"rays per beam = {rays}: must be >= 1")
        self.client, self.robot = client, robot
        self.beams, self.rays = layout.beams, rays
        self.max_range = layout.max_range
        angles = layout.sector_ray_angles(rays)
        # Every ray lies in its own beam's sector: the rule the robot path reduces by.
        expected = np.repeat(np.arange(self.beams), rays)
        assert np.array_equal(layout.beam_sectors(angles), expected), "rays outside sectors"
        z = height - BASE_Z  # the base frame's origin is its centre of mass
        mount = mount or LaserMount()
        directions = mount.ray_angles(angles)  # in the base frame
        self.ray_from = np.zeros((len(angles), 3))
        self.ray_from[:] = (mount.x, mount.y, z)
        self.ray_to = np.stack(
            [
                mount.x + self.max_range * np.cos(directions),
                mount.y + self.max_range * np.sin(directions),
                np.full(len(angles), z),
            ],
            axis=1,
        )

    def fractions(self) -> np.ndarray:
        """Hit fraction of each beam in [0, 1] (1 = nothing within range); range = f·max_range:
        the nearest of its rays."""
        hits = p.rayTestBatch(
            self.ray_from,
            self.ray_to,
            parentObjectUniqueId=self.robot,
            parentLinkIndex=-1,
            numThreads=1,
            physicsClientId=self.client,
        )
        each = np.fromiter(map(_HIT_FRACTION, hits), np.float64, len(hits))
        if self.rays == 1:
            return each
        return each.reshape(self.beams, self.rays).min(axis=1)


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
    return np.where(fractions >= 1.0, np.inf, fractions * max_range)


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
