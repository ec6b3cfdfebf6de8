"""A real robot's data turned into the policy's observation, exactly as the sim builds it.

- `resample_scan`: any LaserScan (beam count, angle_min/increment, range_min/max), from a
  laser mounted anywhere on the base (common/mount.py `LaserMount`: each reading becomes a
  point in the base frame, then a bearing and a range from the base's centre), to the
  layout's beams over its field of view: each model beam owns the sector of bearings nearest
  to it and takes the nearest obstacle in it (not a single sample; `ObsLayout.beam_sectors`,
  the rule the sim's laser follows too). REP-117: ``+inf`` (no return) is max range along its
  ray, ``-inf`` (too close) an obstacle at the laser itself, ``NaN`` and finite readings
  outside [range_min, range_max] are invalid and ignored; a sector with no valid reading (or
  none at all: a narrower scanner) is an obstacle at range_min. A sector that a valid
  reading's ray crosses but no reading lands in (the offset hides it: seen from the centre,
  the laser's readings bunch up elsewhere) is what the sim makes of an invalid beam: NaN,
  interpolated from its neighbours. The result goes through the sim's own `scan_fractions`
  (common/sim/sensors.py: ranges beyond max range read as max range, as the sim's laser
  reads them), so robot and sim scans become the same input.
- `Localisation`: the robot's pose from odometry, corrected into the ``map`` frame by the
  newest ``amcl_pose`` when there is one (map ← odom from the AMCL pose and the odometry
  pose at that time; dead reckoning in between). A goal in ``odom`` is tracked in odom.
- `ObservationBuilder`: the layout's stacked frames (oldest first; every slot the first
  frame at an episode start, as `TurtlebotEnv.reset` does) + (v, ω) + the goal in the robot
  frame (`common.obs.goal_in_robot_frame`), recomputed from the pose at every step, + the
  trail of past poses where the layout has one (`common.obs.Trail`, as the sim keeps it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sguide.common.mount import LaserMount
from sguide.common.obs import N_STATE, ObsLayout, Trail, goal_in_robot_frame
from sguide.common.sim.sensors import scan_fractions
from sguide.common.transport.ros2 import Odom, Pose2D, Scan

GOAL_FRAMES = ("odom", "map")
SAME_GOAL_M = 1e-3  # re-published goals closer than this are the same goal
CENTRED = LaserMount()  # at the base's centre, facing forward, upright: the sim's laser


@dataclass(frozen=True)
class Resampled:
    ranges: np.ndarray  # metres per model beam, REP-117 (inf = no return), range_min if invalid
    valid_sectors: int  # sectors with at least one valid reading

    def enough(self) -> bool:
        """At least half the sectors valid (else the robot must stop)."""
        return 2 * self.valid_sectors >= len(self.ranges)


def resample_scan(scan: Scan, layout: ObsLayout, mount: LaserMount = CENTRED) -> Resampled:
    """`scan`, taken by a laser on `mount`, on the layout's beams (the module docstring)."""
    n = layout.beams
    r = scan.ranges
    too_close = np.isneginf(r)
    no_return = np.isposinf(r)
    in_limits = np.isfinite(r) & (r >= scan.range_min) & (r <= scan.range_max)
    readable = in_limits | too_close | no_return
    bearing, distance = mount.rebase(
        scan.angles(), np.where(too_close, 0.0, np.where(in_limits, r, np.inf))
    )
    sector = layout.beam_sectors(bearing)
    valid = (sector >= 0) & readable
    nearest = np.full(n, np.inf)
    np.minimum.at(nearest, sector[valid], distance[valid])
    counted = np.zeros(n, dtype=bool)
    counted[sector[valid]] = True
    if not mount.identity:  # a centred laser's readings lie on their rays: none is hidden
        crossed = layout.beam_sectors(mount.ray_angles(scan.angles())[readable])
        hidden = np.zeros(n, dtype=bool)
        hidden[crossed[crossed >= 0]] = True
        hidden &= ~counted
        nearest[hidden] = np.nan  # the sim's invalid beam: interpolated by scan_fractions
        counted |= hidden
        valid_sectors = int(counted.sum() - hidden.sum())
    else:
        valid_sectors = int(counted.sum())
    nearest[~counted] = scan.range_min  # a whole sector invalid: an obstacle at range_min
    return Resampled(nearest, valid_sectors)


def scan_frame(resampled: Resampled, layout: ObsLayout) -> np.ndarray:
    """The observation frame of a resampled scan, scaled as the sim's (ObsLayout.laser_frame)."""
    return layout.laser_frame(scan_fractions(resampled.ranges, layout.max_range))


def _compose(a: tuple[float, float, float], b: tuple[float, float, float]):
    """Pose a ∘ b (b given in a's frame)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]


def _inverse(a: tuple[float, float, float]):
    c, s = math.cos(a[2]), math.sin(a[2])
    return -c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]


class Localisation:
    """The robot's pose in the odom frame and, once AMCL speaks, in the map frame."""

    def __init__(self) -> None:
        self.odom: Odom | None = None
        self.map_from_odom: tuple[float, float, float] | None = None  # from the newest amcl_pose

    def take_odom(self, odom: Odom) -> None:
        self.odom = odom

    def take_amcl(self, amcl: Pose2D) -> None:
        """map ← odom from an AMCL pose and the odometry pose now (AMCL's stamp is close to
        the newest odometry at 25 Hz; the error is one odometry period of motion)."""
        if self.odom is None:
            return
        o = self.odom.pose
        self.map_from_odom = _compose((amcl.x, amcl.y, amcl.yaw), _inverse((o.x, o.y, o.yaw)))

    @property
    def amcl(self) -> bool:
        return self.map_from_odom is not None

    def pose(self, frame: str) -> tuple[float, float, float]:
        """(x, y, yaw) of the robot in `frame` (odom, or map: odom corrected by AMCL, or
        odom itself before AMCL has spoken)."""
        if self.odom is None:
            raise RuntimeError("no odometry yet")
        o = self.odom.pose
        if frame == "map" and self.map_from_odom is not None:
            return _compose(self.map_from_odom, (o.x, o.y, o.yaw))
        return o.x, o.y, o.yaw


def same_goal(a: Pose2D | None, b: Pose2D | None) -> bool:
    """Identical goals (frame and position; the stamp and heading do not matter)."""
    if a is None or b is None:
        return a is b
    return a.frame == b.frame and math.hypot(a.x - b.x, a.y - b.y) < SAME_GOAL_M


class ObservationBuilder:
    """The layout's observation vector for a real robot, slot for slot as the sim fills it."""

    def __init__(self, layout: ObsLayout, v_bounds: tuple[float, float], w_max: float) -> None:
        self.layout = layout
        self.v_bounds, self.w_max = v_bounds, w_max
        self.obs = np.zeros(layout.dim, dtype=np.float32)
        self.trail = Trail.of(layout)

    def _state(self, frame, v, w, goal_local, pose) -> np.ndarray:
        lay = self.layout
        s, f = lay.sensor_size, lay.frame_size
        self.obs[s - f : s] = frame
        v = min(max(v, self.v_bounds[0]), self.v_bounds[1])
        w = min(max(w, -self.w_max), self.w_max)
        self.obs[s : s + N_STATE] = (v, w, goal_local[0], goal_local[1])
        if self.trail is not None:
            self.trail.step(pose, self.obs[s + N_STATE :])
        return self.obs.copy()

    def first(
        self,
        frame: np.ndarray,
        v: float,
        w: float,
        goal_local: tuple[float, float],
        pose: tuple[float, float, float],
    ) -> np.ndarray:
        """An episode's first observation: every stacked slot holds `frame` (and every
        past position of the trail is `pose`, the robot's in the goal's frame)."""
        lay = self.layout
        self.obs[: lay.sensor_size].reshape(lay.stack, -1)[:] = frame
        if self.trail is not None:
            self.trail.reset(pose[0], pose[1])
        return self._state(frame, v, w, goal_local, pose)

    def next(
        self,
        frame: np.ndarray,
        v: float,
        w: float,
        goal_local: tuple[float, float],
        pose: tuple[float, float, float],
    ) -> np.ndarray:
        """The next observation: frames shift by one slot, `frame` is the newest."""
        lay = self.layout
        s, f = lay.sensor_size, lay.frame_size
        self.obs[: s - f] = self.obs[f:s]
        return self._state(frame, v, w, goal_local, pose)


def goal_local(pose: tuple[float, float, float], goal: Pose2D) -> tuple[float, float, float]:
    """(x, y) of `goal` in the robot frame and its distance, from the robot's `pose`."""
    return goal_in_robot_frame(pose[0], pose[1], pose[2], goal.x, goal.y)
