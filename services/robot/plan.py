"""The path goal vector on a real robot (sim.goal_observation = path), from a global
planner's plan (nav_msgs/Path on ``plan``: nav2's planner_server) in place of the sim's map.

`plan_goal_vector`, in the robot frame: the plan's point nearest the robot; the farthest
plan point after it, within the scanner's range, that a straight drive reaches
ROBOT_RADIUS + PATH_MARGIN clear of every laser return (or as clear as the robot is now, if
less); the vector points there and is as long as the way still to go (to the nearest plan
point, then along the plan, then to the goal), never shorter than the straight line to the
goal. The goal itself where a straight drive to it is clear and in range. That is the sim's
vector (GeodesicField.waypoint, common/sim/env.py) with the planner's path for the map's and
the scan for the map's clearance: the robot sees only what its scanner sees, so it never
heads for a point beyond the scanner's range.

`plan_for_goal`: the newest plan counts only if it ends within PLAN_GOAL_TOLERANCE_M of the
episode's goal (a plan to the previous goal is not this episode's).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from sguide.common.obs import goal_in_robot_frame, path_goal_vector
from sguide.common.sim.geodesic import PATH_MARGIN
from sguide.common.sim.world import ROBOT_RADIUS
from sguide.common.transport.ros2 import Plan, Pose2D

PLAN_GOAL_TOLERANCE_M = 0.5  # nav2's planner tolerance by default


def plan_for_goal(
    plan: Plan | None, goal: Pose2D, pose_in: Callable[[str], tuple[float, float, float]]
) -> Plan | None:
    """`plan` if it ends within PLAN_GOAL_TOLERANCE_M of `goal`, else None. `pose_in(frame)`
    is the robot's pose in a frame (plan and goal may be in different ones)."""
    if plan is None:
        return None
    end = goal_in_robot_frame(*pose_in(plan.frame), *plan.points[-1])[:2]
    target = goal_in_robot_frame(*pose_in(goal.frame), goal.x, goal.y)[:2]
    return plan if math.dist(end, target) <= PLAN_GOAL_TOLERANCE_M else None


def clear_segments(ends: np.ndarray, obstacles: np.ndarray, required: float) -> np.ndarray:
    """For each (k, 2) end: whether the segment from the origin to it passes every obstacle
    point ((m, 2)) at least `required` away."""
    length2 = (ends * ends).sum(axis=1)  # (k,)
    # Only obstacles that can come within `required` of a segment.
    near = (obstacles * obstacles).sum(axis=1) <= (
        math.sqrt(length2.max(initial=0.0)) + required
    ) ** 2
    obstacles = obstacles[near]
    if len(obstacles) == 0:
        return np.ones(len(ends), dtype=bool)
    dot = obstacles @ ends.T  # (m, k)
    t = np.clip(dot / np.maximum(length2, 1e-12), 0.0, 1.0)  # the nearest point on each
    # |P - t E|² = |P|² - 2 t P·E + t² |E|², without an (m, k, 2) array.
    gap2 = (obstacles * obstacles).sum(axis=1)[:, None] - 2 * t * dot + t * t * length2
    return gap2.min(axis=0) >= required * required


def plan_goal_vector(
    plan_local: np.ndarray, goal_local: tuple[float, float], obstacles: np.ndarray, reach: float
) -> tuple[tuple[float, float], float]:
    """The path goal vector (module docstring) and the way still to go, from the plan and
    the goal in the robot frame, the laser returns there ((m, 2)) and the scanner's range."""
    gx, gy = goal_local
    straight = math.hypot(gx, gy)
    d = np.hypot(plan_local[:, 0], plan_local[:, 1])
    near = int(np.argmin(d))
    along = np.hypot(*np.diff(plan_local[near:], axis=0).T).sum() if len(d) - near > 1 else 0.0
    to_go = float(d[near] + along + math.dist(plan_local[-1], goal_local))
    nearest = float(np.hypot(*obstacles.T).min()) if len(obstacles) else math.inf
    required = min(ROBOT_RADIUS + PATH_MARGIN, nearest)
    goal = np.array([[gx, gy]])
    if straight <= reach and clear_segments(goal, obstacles, required)[0]:
        return (gx, gy), straight  # in sight: the shortest way is the straight line
    ahead = np.arange(near + 1, len(d))
    ahead = ahead[d[ahead] <= reach]
    toward = plan_local[min(near + 1, len(d) - 1)]  # the first step if nothing is clear
    if len(ahead):
        clear = clear_segments(plan_local[ahead], obstacles, required)
        if clear.any():
            toward = plan_local[ahead[np.flatnonzero(clear)[-1]]]
    return path_goal_vector((float(toward[0]), float(toward[1])), to_go, (gx, gy)), to_go
