"""Layout of the flat observation vector, shared by the env, the controllers and the nets
(docs/architecture.md, "The observation layout").

Laser worlds:  [scan_{t-k+1} .. scan_t (each `beams`, scaled to [-0.5, 0.5]), v, w, gx, gy,
                trail]
Depth worlds:  [frame_{t-k+1} .. frame_t (each H*W, row-major, scaled d/range in [0, 1]), v, w, gx, gy]
Oldest first. (gx, gy) is the goal in the robot frame (x forward, y left), metres. `trail`
(sim.trail, laser only, none by default) is where the robot was `every`, 2 x `every`, ...
env steps ago, each (x, y) in its frame now, metres (`Trail`): odometry, a short memory.
Beam i points at angle -fov/2 + i*fov/(beams-1) (right to left, as a ROS LaserScan).
A laser range d is scaled by `laser_scale` (`laser_frame`): "linear" d/range - 0.5 (the
paper's); "log" log(d/LOG_NEAR) / log(range/LOG_NEAR) - 0.5, d clipped to [LOG_NEAR, range],
which spreads the near ranges, where clearance is decided, over more of the input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

# The choice lists live with their config fields (importing the config stays light).
from sguide.common.config.method import BEAM_SPACINGS, LASER_SCALES

N_STATE = 4  # v, w, gx, gy


def authors_gap_angles(beams: int, fov_deg: float, samples: int) -> np.ndarray:
    """The bearings (radians, right to left) of the authors' subsampled scan
    (StageWorld.py:135-153): from a `samples`-sample scan over `fov_deg`, beams/2 samples
    from the right end inward every samples/beams, then beams/2 from the left end inward,
    indices truncated as their int() does; the gap between the halves is around 0."""
    step = samples / beams
    right = [int(k * step) for k in range(beams // 2)]
    left = [int(samples - 1.0 - k * step) for k in range(beams // 2)]
    index = np.array(right + left[::-1], dtype=np.float64)
    fov = math.radians(fov_deg)
    return -fov / 2 + index * fov / (samples - 1)


LOG_NEAR = 0.1  # m: "log" reads every range below this as this (the base's radius is 0.18)


@dataclass(frozen=True)
class ObsLayout:
    kind: str  # "laser" | "depth"
    stack: int
    beams: int = 40
    fov_deg: float = 240.0
    max_range: float = 5.6
    height: int = 60
    width: int = 80
    laser_scale: str = "linear"  # LASER_SCALES: how a laser frame encodes a range
    trail: int = 0  # past positions after the goal (laser only; `Trail`)
    trail_every: int = 10  # env steps between two of them
    beam_spacing: str = "even"  # laser: "even" | "authors_gap" (sim.laser_spacing)
    raw_samples: int = 660  # authors_gap: the samples of the scan it subsamples

    def __post_init__(self) -> None:
        if self.laser_scale not in LASER_SCALES:
            raise ValueError(f"laser_scale {self.laser_scale!r}: choose {', '.join(LASER_SCALES)}")
        if self.trail and self.kind != "laser":
            raise ValueError(f"trail {self.trail}: a trail is for laser layouts, not {self.kind}")
        if self.beam_spacing not in BEAM_SPACINGS:
            raise ValueError(
                f"beam_spacing {self.beam_spacing!r}: choose {', '.join(BEAM_SPACINGS)}"
            )
        if self.beam_spacing == "authors_gap" and (self.beams % 2 or self.raw_samples < self.beams):
            raise ValueError(
                f"beam_spacing authors_gap takes an even number of beams of at most "
                f"raw_samples ({self.raw_samples}), got {self.beams}"
            )

    @property
    def frame_size(self) -> int:
        return self.beams if self.kind == "laser" else self.height * self.width

    @property
    def sensor_size(self) -> int:
        return self.stack * self.frame_size

    @property
    def dim(self) -> int:
        return self.sensor_size + N_STATE + 2 * self.trail

    def beam_angles(self) -> np.ndarray:
        """Bearing of each range in `latest_ranges`, radians, left positive."""
        half = math.radians(self.fov_deg) / 2
        if self.kind == "laser" and self.beam_spacing == "authors_gap":
            return authors_gap_angles(self.beams, self.fov_deg, self.raw_samples)
        if self.kind == "laser":
            return np.linspace(-half, half, self.beams, dtype=np.float64)
        # Depth: image columns run left to right, i.e. from +half to -half.
        f = (self.width / 2) / math.tan(half)
        u = np.arange(self.width) + 0.5 - self.width / 2
        return -np.arctan(u / f)

    def beam_sectors(self, bearings: np.ndarray) -> np.ndarray:
        """The laser beam whose sector holds each bearing (radians, wrapped to (-pi, pi]), or
        -1 outside every sector. Beam i owns the bearings nearer to its angle than to any
        other beam's: [angle_i - spacing/2, angle_i + spacing/2). A beam's range is the
        nearest return in its sector: the sim's rays per beam (sim.laser_rays) and a real
        scan's samples (services/robot/observe.py) are both reduced by this one rule."""
        half = math.radians(self.fov_deg) / 2
        spacing = 2 * half / (self.beams - 1)
        wrapped = np.angle(np.exp(1j * np.asarray(bearings, dtype=np.float64)))
        if self.beam_spacing == "even":
            sector = np.floor((wrapped + half) / spacing + 0.5).astype(np.int64)
        else:  # uneven beams: the sector edges halfway between neighbours
            sector = np.searchsorted(self._sector_edges(), wrapped, side="right") - 1
        return np.where((sector >= 0) & (sector < self.beams), sector, -1)

    def _sector_edges(self) -> np.ndarray:
        """The beams' sector edges (beams + 1, radians): halfway between neighbouring beams,
        the outer ones half a neighbour's spacing beyond the first and the last beam."""
        a = self.beam_angles()
        inner = (a[:-1] + a[1:]) / 2
        return np.concatenate([[a[0] - (a[1] - a[0]) / 2], inner, [a[-1] + (a[-1] - a[-2]) / 2]])

    def sector_ray_angles(self, rays: int) -> np.ndarray:
        """`rays` bearings per beam, evenly spread over its sector (`beam_sectors`), beam by
        beam: shape (beams * rays,); with rays = 1 the beam angles themselves."""
        spacing = math.radians(self.fov_deg) / (self.beams - 1)
        offsets = ((np.arange(rays) + 0.5) / rays - 0.5) * spacing
        return (self.beam_angles()[:, None] + offsets[None, :]).reshape(-1)

    def laser_frame(self, fractions: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The observation frame of a laser scan given as range / max_range in [0, 1]
        (`out`, if given, C-contiguous: written in place and returned)."""
        f = np.ascontiguousarray(fractions, dtype=np.float64)
        if self.laser_scale == "linear":
            return np.subtract(f, 0.5, out=out)
        if out is None:
            out = np.empty_like(f)
        elif not out.flags.c_contiguous or out.shape != f.shape:
            raise ValueError(f"laser_frame: out must be C-contiguous of shape {f.shape}")
        # Compiled: the env encodes every scan, and numpy's per-call cost (five ufuncs on
        # 40 values) was most of the encoding's time.
        if f.ndim == 1:
            _log_frame(f, LOG_NEAR / self.max_range, out)
        else:
            _log_frame(f.reshape(-1), LOG_NEAR / self.max_range, out.reshape(-1))
        return out

    def laser_ranges(self, frame: np.ndarray) -> np.ndarray:
        """Ranges in metres of laser frame values: the inverse of `laser_frame` (a "log"
        range below LOG_NEAR reads LOG_NEAR)."""
        x = np.asarray(frame, dtype=np.float64) + 0.5
        if self.laser_scale == "linear":
            return x * self.max_range
        return LOG_NEAR * (self.max_range / LOG_NEAR) ** x

    def latest_ranges(self, obs: np.ndarray) -> np.ndarray:
        """The newest scan in metres (for depth: the centre image row, as ranges)."""
        last = obs[..., self.sensor_size - self.frame_size : self.sensor_size]
        if self.kind == "laser":
            return self.laser_ranges(last)
        row = np.asarray(last, dtype=np.float64).reshape(*obs.shape[:-1], self.height, self.width)[
            ..., self.height // 2, :
        ]
        return row * self.max_range / np.cos(self.beam_angles())

    def velocity(self, obs: np.ndarray) -> np.ndarray:
        return obs[..., self.sensor_size : self.sensor_size + 2]

    def goal_local(self, obs: np.ndarray) -> np.ndarray:
        return obs[..., self.sensor_size + 2 : self.sensor_size + 4]

    def trail_local(self, obs: np.ndarray) -> np.ndarray:
        """The trail's (x, y) points, newest first: shape (..., trail, 2)."""
        start = self.sensor_size + N_STATE
        return obs[..., start : start + 2 * self.trail].reshape(*obs.shape[:-1], self.trail, 2)


class Trail:
    """Where the robot was: `count` positions, `every`, 2 x `every`, ... steps back, seen
    from its pose now (sim.trail). A memoryless policy that sees its own recent way can tell
    a loop from progress. At an episode's start every past position is the start. The sim
    (TurtlebotEnv) and the robot (ObservationBuilder) both fill the observation with it."""

    def __init__(self, count: int, every: int) -> None:
        self.count, self.every = count, every
        self._xy = np.zeros((count * every + 1, 2))  # a ring of the last positions
        self._at = 0

    @classmethod
    def of(cls, layout: ObsLayout) -> Trail | None:
        """The layout's trail, None where it has none."""
        return cls(layout.trail, layout.trail_every) if layout.trail else None

    def reset(self, x: float, y: float) -> None:
        self._xy[:] = (x, y)
        self._at = 0

    def step(self, pose: tuple[float, float, float], out: np.ndarray) -> None:
        """Record `pose` as the newest position and write the past ones into `out`, in the
        frame of `pose`, flat (x0, y0, x1, y1, ...), newest first."""
        self._at = (self._at + 1) % len(self._xy)
        self._xy[self._at] = pose[:2]
        back = (self._at - self.every * np.arange(1, self.count + 1)) % len(self._xy)
        out[:] = to_robot_frame(pose, self._xy[back]).reshape(-1)


def goal_in_robot_frame(
    x: float, y: float, yaw: float, goal_x: float, goal_y: float
) -> tuple[float, float, float]:
    """(x forward, y left) of the goal seen from a robot at (x, y, yaw), and its distance."""
    dx, dy = goal_x - x, goal_y - y
    c, s = math.cos(yaw), math.sin(yaw)
    return c * dx + s * dy, -s * dx + c * dy, math.hypot(dx, dy)


def to_robot_frame(pose: tuple[float, float, float], points: np.ndarray) -> np.ndarray:
    """`goal_in_robot_frame` for many points: (n, 2) points of the pose's frame seen from a
    robot at `pose` (x forward, y left)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, dtype=np.float64).reshape(-1, 2) - (x, y)
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def path_goal_vector(
    toward: tuple[float, float], path_length: float, straight: tuple[float, float]
) -> tuple[float, float]:
    """The goal vector of sim.goal_observation = path, in the robot frame: pointing at
    `toward` (the path's farthest point a straight drive reaches) and as long as the path
    still to go, never shorter than the straight line to the goal (`straight`, the goal in
    the robot frame, which is also what it falls back to where `toward` is the robot)."""
    to_point = math.hypot(*toward)
    if to_point <= 1e-6:
        return float(straight[0]), float(straight[1])
    length = max(path_length, math.hypot(*straight))
    return toward[0] * length / to_point, toward[1] * length / to_point


@njit(cache=True)
def _log_frame(fractions: np.ndarray, near: float, out: np.ndarray) -> None:
    """out[i] = log(f / near) / log(1 / near) - 0.5, f = fractions[i] clipped to [near, 1]:
    `ObsLayout.laser_frame`'s "log" scale."""
    scale = 1.0 / math.log(1.0 / near)
    for i in range(fractions.size):
        f = fractions[i]
        if math.isnan(f):  # stays NaN, as numpy's maximum keeps it, for the checks downstream
            out[i] = math.nan
            continue
        f = min(max(f, near), 1.0)
        out[i] = math.log(f / near) * scale - 0.5
