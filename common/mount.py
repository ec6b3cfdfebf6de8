"""Where a planar laser sits on the base: `LaserMount`, the one place its geometry lives.

The policy sees ranges as a laser at the base's centre, facing forward, right side up, would
measure them (the sim's laser, common/sim/sensors.py). A real one is often elsewhere: turned
(an RPLidar mounted backwards: yaw pi), ahead of the centre (x, y), or hanging upside down
(roll pi, which mirrors the scan: its angles run the other way round). A mount is the pose of
the laser's frame in the base frame, as ROS's tf_static gives it (base_link or
base_footprint -> the scan's frame_id); only its planar part matters, so a laser tilted out
of the floor's plane (it would not scan the plane the policy was trained on) is refused.

A reading at angle theta and range r in the laser's frame is the point
``(x, y) + r * (cos(yaw + s*theta), sin(yaw + s*theta))`` in the base frame, s = -1 upside
down and +1 otherwise; seen from the base's centre it has a bearing and a range
(`rebase`). The sim's laser (`Laser(mount=...)` in `sguide robot-sim`) casts its rays from
the same pose, so a mounted robot in the sim is a mounted robot on the topics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TILT_LIMIT_DEG = 5.0  # a scan plane more than this out of the floor's is not the policy's


@dataclass(frozen=True)
class LaserMount:
    """The laser's planar pose on the base: offset (m), yaw (rad), upside down or not."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    upside_down: bool = False

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.x, self.y, self.yaw)):
            raise ValueError(f"laser mount {self.x}, {self.y}, {self.yaw}: not finite")

    @property
    def identity(self) -> bool:
        return self == LaserMount()

    def describe(self) -> str:
        side = "upside down (roll 180°: scan mirrored)" if self.upside_down else "upright"
        return f"x {self.x:+.3f} m, y {self.y:+.3f} m, yaw {math.degrees(self.yaw):+.1f}°, {side}"

    @classmethod
    def parse(cls, text: str, separator: str | None = None) -> LaserMount:
        """``"x y yaw [roll]"`` (actor.ros_laser_mount; ``separator`` "," for the CLI's
        ``x,y,yaw[,roll]``): metres and radians; roll 0 (upright) or pi (upside down)."""
        parts = text.split() if separator is None else [p.strip() for p in text.split(separator)]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(
                f"laser mount {text!r}: expected numbers x y yaw [roll] (metres, radians)"
            ) from None
        if len(values) not in (3, 4):
            raise ValueError(
                f"laser mount {text!r}: expected 3 or 4 numbers x y yaw [roll], got {len(values)}"
            )
        roll = values[3] if len(values) == 4 else 0.0
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"laser mount {text!r}: not finite")
        flipped = abs(math.remainder(roll, 2 * math.pi))
        if min(flipped, abs(flipped - math.pi)) > math.radians(TILT_LIMIT_DEG):
            raise ValueError(
                f"laser mount {text!r}: roll {roll:g} rad is neither 0 (upright) nor pi "
                "(upside down): the laser would not scan the floor's plane"
            )
        return cls(values[0], values[1], values[2], flipped > math.pi / 2)

    @classmethod
    def from_pose(cls, translation: Sequence[float], rotation: np.ndarray) -> LaserMount:
        """The mount of a laser frame at `translation` with 3 x 3 `rotation` in the base
        frame (a tf_static chain composed); ValueError if its scan plane is tilted."""
        rot = np.asarray(rotation, dtype=np.float64)
        z = rot[:, 2]  # the laser's own z axis, in the base frame
        tilt = math.degrees(math.acos(min(1.0, abs(float(z[2])))))
        if tilt > TILT_LIMIT_DEG:
            raise ValueError(
                f"the laser's scan plane is tilted {tilt:.1f}° out of the floor's (more than "
                f"{TILT_LIMIT_DEG:g}°): not the plane the policy was trained on"
            )
        yaw = math.atan2(float(rot[1, 0]), float(rot[0, 0]))
        return cls(float(translation[0]), float(translation[1]), yaw, bool(z[2] < 0))

    def ray_angles(self, angles: np.ndarray) -> np.ndarray:
        """The base-frame direction of each laser angle (radians, not wrapped)."""
        sign = -1.0 if self.upside_down else 1.0
        return self.yaw + sign * np.asarray(angles, dtype=np.float64)

    def points(self, angles: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """(n, 2) base-frame points of finite readings (`ranges` metres at `angles`)."""
        a = self.ray_angles(angles)
        r = np.asarray(ranges, dtype=np.float64)
        return np.column_stack([self.x + r * np.cos(a), self.y + r * np.sin(a)])

    def rebase(self, angles: np.ndarray, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(bearing, range) of each reading seen from the base's centre. ``inf`` (no return)
        keeps its ray's direction and stays ``inf``; a reading at the laser itself (0) at
        the laser's offset (or along its ray, for a centred laser)."""
        a = self.ray_angles(angles)
        r = np.asarray(ranges, dtype=np.float64)
        far = ~np.isfinite(r)
        near = np.where(far, 0.0, r)
        px, py = self.x + near * np.cos(a), self.y + near * np.sin(a)
        dist = np.hypot(px, py)
        bearing = np.where(far | (dist < 1e-9), a, np.arctan2(py, px))
        return bearing, np.where(far, r, dist)

    def as_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Translation and quaternion (x, y, z, w) of this mount (for a tf_static message)."""
        half = self.yaw / 2
        if not self.upside_down:
            return (self.x, self.y, 0.0), (0.0, 0.0, math.sin(half), math.cos(half))
        # Rz(yaw) Rx(pi): (w, x, y, z) = (0, cos(yaw/2), sin(yaw/2), 0)
        return (self.x, self.y, 0.0), (math.cos(half), math.sin(half), 0.0, 0.0)


def quaternion_matrix(q: Sequence[float]) -> np.ndarray:
    """The 3 x 3 rotation of a unit quaternion (x, y, z, w), normalised first."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
