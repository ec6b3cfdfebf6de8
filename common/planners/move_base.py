"""The paper's classical baselines, both of the move_base design: a global planner (A* on an
inflated grid) and a DWA local planner on the laser, at the policy's 5 Hz and action bounds.

- `oracle` ("MoveBase with map"): the global planner searches the world file's true grid.
- `movebase` ("MoveBase without map"): it searches the grid of what the laser has hit so far
  (unknown cells are free), so its first plan is the straight line to the goal; it replans
  when a newly seen obstacle blocks the plan.

Both remember the laser's hits, so the local planner still avoids an obstacle that has left
the field of view. Each is an `act(obs, info)` function for `sguide eval`: `info` gives the
pose and the goal, the observation the newest scan, `world_of()` the world file.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from sguide.common.config import SimConfig
from sguide.common.obs import ObsLayout
from sguide.common.planners import PLANNERS
from sguide.common.planners.dwa import DWA
from sguide.common.planners.global_plan import PathTracker, plan_path
from sguide.common.planners.grid import Grid, SeenMap, world_clearance
from sguide.common.sim.world import ROBOT_RADIUS, World


@dataclass(frozen=True)
class PlannerSettings:
    """The baselines' parameters (move_base's names in brackets where they have one)."""

    resolution: float = 0.1  # grid cell size, m
    clearance: float = 0.05  # kept beyond the robot radius: blocked cells (inscribed radius)
    inflation: float = 0.6  # cells nearer an obstacle than this cost more (inflation_radius)
    lookahead: float = 1.2  # the carrot: this far along the global path, m
    horizon: float = 1.6  # DWA roll-out, s (sim_time)
    safety: float = 0.08  # DWA: least gap kept between the robot's disc and an obstacle, m
    replan_distance: float = 0.5  # replan when the robot is this far off the path, m
    replan_every: int = 5  # steps between replans at most (planner_frequency 1 Hz at 5 Hz)

    @property
    def lethal(self) -> float:
        return ROBOT_RADIUS + self.clearance


def scan_points(layout: ObsLayout, obs: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """The newest scan's hits (beams that returned before their maximum range), world frame."""
    ranges = layout.latest_ranges(obs)
    angles = layout.beam_angles()
    # A depth image's centre row reads the far clip as max_range / cos(bearing).
    far = layout.max_range if layout.kind == "laser" else layout.max_range / np.cos(angles)
    hit = ranges < 0.999 * far
    x, y, yaw = pose
    r, a = ranges[hit], angles[hit] + yaw
    return np.stack([x + r * np.cos(a), y + r * np.sin(a)], axis=1)


class MoveBase:
    """One baseline controller; call it as `act(obs, info)` for every step of every episode."""

    def __init__(
        self,
        name: str,
        world_of: Callable[[], World],
        layout: ObsLayout,
        sim: SimConfig,
        settings: PlannerSettings | None = None,
    ) -> None:
        """`world_of()` is the world the env runs now: read at each episode's first step."""
        if name not in PLANNERS:
            raise ValueError(f"unknown planner {name!r}: choose {' or '.join(PLANNERS)}")
        self.name, self.world_of, self.layout = name, world_of, layout
        self.settings = s = settings or PlannerSettings()
        self.dwa = DWA(sim, s.horizon, s.safety)
        self.world: World | None = None
        self.tracker: PathTracker | None = None
        self.since_plan = 0

    def set_world(self, world: World) -> None:
        """Build the grid of `world`, and for the oracle its true clearances."""
        self.world = world
        self.grid = Grid.for_world(world, self.settings.resolution)
        self.true_clearance = world_clearance(world, self.grid) if self.name == "oracle" else None

    def planning_clearance(self) -> np.ndarray:
        """The grid the global planner searches: the true map, or what has been seen."""
        return self.true_clearance if self.true_clearance is not None else self.seen.clearance

    def plan(self, position: np.ndarray, goal: np.ndarray) -> None:
        s = self.settings
        waypoints = plan_path(
            self.grid, self.planning_clearance(), position, goal, s.lethal, s.inflation
        )
        # No way through what is known: head straight for the goal, the DWA keeps it safe.
        self.tracker = PathTracker(
            waypoints if waypoints is not None else np.stack([position, goal])
        )
        self.since_plan = 0

    def needs_plan(self, position: np.ndarray, goal: np.ndarray) -> bool:
        s = self.settings
        if self.tracker is None or not np.allclose(self.tracker.points[-1], goal):
            return True
        off_path = self.tracker.update(position) > s.replan_distance
        if self.since_plan < s.replan_every:
            return False
        blocked = self.tracker.is_blocked(self.grid, self.planning_clearance(), s.lethal)
        return off_path or blocked

    def __call__(self, obs: np.ndarray, info: dict) -> np.ndarray:
        if info.get("steps", 0) == 0:  # a new episode: forget the last one's hits and plan
            world = self.world_of()
            if world != self.world:
                self.set_world(world)
            self.seen = SeenMap(self.grid, self.settings.inflation)
            self.tracker = None
        pose = tuple(float(c) for c in info["pose"])
        position = np.array(pose[:2])
        goal = np.asarray(info["goal"], dtype=float)
        self.seen.mark(scan_points(self.layout, obs, pose))
        self.since_plan += 1
        if self.needs_plan(position, goal):
            self.plan(position, goal)
        self.tracker.update(position)
        carrot = self.tracker.carrot(position, self.settings.lookahead)
        points = self.seen.points_near(position[0], position[1], self.dwa.reach)
        return self.dwa.command(pose, points, carrot)
