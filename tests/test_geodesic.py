"""The geodesic distance to the goal (common/sim/geodesic.py) and the reward that reads it
(sim.progress_distance = geodesic): real worlds, real pybullet."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sguide.common.config import SimConfig
from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.geodesic import GeodesicField
from sguide.common.sim.occupancy import occupancy
from sguide.common.sim.world import ROBOT_RADIUS, load_world

C = SimConfig().time_penalty

# A 10 x 6 m room cut by a wall at x = 0 (0.1 m thick) with one doorway, 1 m wide, at
# y in [-3.0, -2.0] by the south wall. Start and goal face each other across the wall,
# 2 m apart; the way between them goes 3.5 m south, round the wall's end, and back.
WALL_WITH_DOOR = """\
name = "wall_with_door"
[arena]
size = [10.0, 6.0]
[[boxes]]
center = [0.0, 0.5]
size = [0.1, 5.0]
[start]
pose = [-1.0, 1.5]
[goals]
exclude_center = 0.0
clearance = 0.3
[sensor]
kind = "laser"
"""
GOAL = (1.0, 1.5)
START = (-1.0, 1.5)
# The robot's centre rounds the wall's end (y = -2) a radius away from its two corners.
WEST_CORNER, EAST_CORNER = (-0.05, -2.0 - ROBOT_RADIUS), (0.05, -2.0 - ROBOT_RADIUS)
AROUND = math.dist(START, WEST_CORNER) + 0.1 + math.dist(EAST_CORNER, GOAL)


@pytest.fixture
def door_world(tmp_path):
    path = tmp_path / "wall_with_door.toml"
    path.write_text(WALL_WITH_DOOR)
    return load_world(path)


def test_in_the_open_the_geodesic_distance_is_the_straight_line(door_world):
    field = GeodesicField(occupancy(door_world), (-2.0, -1.0))
    rng = np.random.default_rng(0)
    for x, y in rng.uniform([-4.3, -2.3], [-0.6, 2.3], size=(200, 2)):
        straight = math.hypot(x + 2.0, y + 1.0)
        # 16-connected grid paths: within 3 % (+ a cell) of the Euclidean length.
        assert straight <= field.distance(x, y) <= 1.03 * straight + 0.05


def test_behind_a_wall_it_is_the_path_through_the_door(door_world):
    field = GeodesicField(occupancy(door_world), GOAL)
    d = field.distance(*START)
    # AROUND cuts the corners a little tighter than a circle of the robot's radius would;
    # the grid path is up to ~3 % longer per leg, and rounds the corner on cell centres.
    assert 0.99 * AROUND <= d <= 1.05 * AROUND + 0.05
    assert d > 3 * math.dist(START, GOAL)
    # Inside the wall (where the robot cannot be) nothing is known.
    assert field.distance(0.0, 0.0) == math.inf
    # Through the door, the rest of the way is the straight line again.
    assert field.distance(0.5, -2.5) == pytest.approx(math.dist((0.5, -2.5), GOAL), rel=0.03)


def test_the_free_cells_are_those_the_robots_centre_can_occupy(door_world):
    grid = occupancy(door_world)
    field = GeodesicField(grid, GOAL)
    reached = np.isfinite(field.metres)
    assert not reached[grid.distance <= ROBOT_RADIUS].any()
    assert reached[grid.distance > ROBOT_RADIUS + 0.05].all()  # one connected room


def test_the_geodesic_reward_pays_the_detour_and_not_the_wall(door_world):
    def rewards(progress: str, yaw: float, steps: int) -> list[float]:
        env = TurtlebotEnv(door_world, SimConfig(progress_distance=progress))
        try:
            env.reset(options={"goal": GOAL, "yaw": yaw})
            out = [env.step([0.5, 0.0]) for _ in range(steps)]
            assert not any(terminated for _, _, terminated, _, _ in out)
            return [r for _, r, _, _, _ in out]
        finally:
            env.close()

    # Straight at the wall between robot and goal (x from -1.0 to -0.6): the straight line
    # pays 0.1 a step; the geodesic distance hardly changes (the way is 3.5 m south).
    east_e, east_g = rewards("euclidean", 0.0, 4), rewards("geodesic", 0.0, 4)
    assert east_e == pytest.approx([0.1 - C] * 4, abs=1e-6)
    assert sum(east_g) < 0.3 * sum(east_e)
    # South, towards the door (and away from the goal): punished by the straight line,
    # paid by the geodesic one at nearly the full 0.1 a step.
    south_e, south_g = rewards("euclidean", -math.pi / 2, 10), rewards("geodesic", -math.pi / 2, 10)
    assert sum(south_e) < -0.1
    assert sum(south_g) > 0.8


def test_the_env_reports_which_distance_its_reward_reads(door_world):
    env = TurtlebotEnv(door_world, SimConfig(progress_distance="geodesic"))
    try:
        _, info = env.reset(options={"goal": GOAL, "yaw": 0.0})
        assert info["distance"] == pytest.approx(2.0)  # the observation's straight line
        assert env.to_go_distance == pytest.approx(AROUND, rel=0.05)
        # A new goal builds a new field.
        env.reset(options={"goal": (-2.0, 1.5), "yaw": 0.0})
        assert env.to_go_distance == pytest.approx(1.0, rel=0.03)
    finally:
        env.close()


# sim.goal_observation = path: the goal vector points along the shortest path.


def test_in_the_open_the_waypoint_is_the_goal(door_world):
    goal = (-2.0, -1.0)
    field = GeodesicField(occupancy(door_world), goal)
    rng = np.random.default_rng(1)
    for x, y in rng.uniform([-4.3, -2.3], [-0.8, 2.3], size=(50, 2)):
        assert field.waypoint(x, y) == goal  # the straight line is clear: no grid detour
    assert field.waypoint(0.0, 0.0) is None  # inside the wall nothing is known


def test_behind_a_wall_the_waypoint_leads_to_the_door(door_world):
    field = GeodesicField(occupancy(door_world), GOAL)
    wx, wy = field.waypoint(*START)
    assert wx < -0.05 - ROBOT_RADIUS  # still on the start's side of the wall
    assert wy < -1.5  # far south, towards the door, away from the goal
    # In the doorway, past the wall's end, the goal is in sight.
    assert field.waypoint(0.3, -2.5) == GOAL


def _goal_vector_and_pid_drive(world, mode: str) -> tuple[np.ndarray, str | None]:
    from sguide.common.config import ControllerConfig
    from sguide.common.controllers import pid_action

    env = TurtlebotEnv(world, SimConfig(goal_observation=mode))
    try:
        obs, _ = env.reset(options={"goal": GOAL, "yaw": 0.0})  # facing the wall, east
        first = env.layout.goal_local(obs).copy()
        event = None
        for _ in range(env.config.max_steps):
            action = pid_action(env.layout.goal_local(obs), ControllerConfig(), env.config)
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                event = info["event"]
                break
        return first, event
    finally:
        env.close()


def test_the_path_goal_vector_is_the_paths_length_towards_the_door(door_world):
    straight, straight_event = _goal_vector_and_pid_drive(door_world, "straight")
    path, path_event = _goal_vector_and_pid_drive(door_world, "path")
    assert straight == pytest.approx([2.0, 0.0], abs=1e-4)  # the goal, straight ahead
    # Facing east, the door is to the right (south): y < 0, and the vector as long as the way.
    assert path[1] < -2.0 * abs(path[0])
    assert np.hypot(*path) == pytest.approx(AROUND, rel=0.05)
    # The P-controller reads the observation's goal vector: pointed at the goal it drives
    # into the wall; shown the path it goes through the door and arrives.
    assert straight_event == "crash"
    assert path_event == "reach"


def test_the_planned_path_runs_from_the_robot_through_the_door_to_the_goal(door_world):
    """GeodesicField.path: what `sguide robot-sim --plan` publishes as a planner's plan."""
    field = GeodesicField(occupancy(door_world), GOAL)
    path = field.path(*START)
    assert tuple(path[0]) == START and tuple(path[-1]) == GOAL
    steps = np.hypot(*np.diff(path, axis=0).T)
    assert steps.max() <= 2.3 * 0.05  # from cell to neighbouring cell (a knight move at most)
    # Round the wall's end, kept off it (inflation): longer than the shortest way, not by much.
    assert path[:, 1].min() < -2.0 - ROBOT_RADIUS
    assert AROUND <= steps.sum() <= 1.25 * AROUND
    grid = occupancy(door_world)
    clear = [grid.distance[grid.cell_of(x, y)] for x, y in path[1:-1]]
    assert min(clear) > ROBOT_RADIUS  # never through the wall
    assert field.path(0.0, 0.5) is None  # inside the wall: no way from there


def test_the_guiding_controllers_keep_the_straight_line_when_the_policy_sees_the_path(door_world):
    """sim.goal_observation = path changes what the policy sees, not the guidance: the
    actor loop's P-controller drives towards the env's straight-line guidance goal."""
    from sguide.common.config import Config
    from sguide.common.controllers import clip_action, pid_action
    from sguide.common.interfaces import DroppedExperience
    from sguide.common.policy import Policy
    from sguide.services.actor.loop import ActorLoop
    from sguide.services.learner.learner import Learner
    from sguide.services.robot_actor import NoNewWeights

    cfg = Config()
    cfg.sim.goal_observation = "path"
    env = TurtlebotEnv(door_world, cfg.sim)
    try:
        obs, info = env.reset(options={"goal": GOAL, "yaw": 0.0})
        assert info["guidance_goal"] == pytest.approx([2.0, 0.0], abs=1e-6)
        shown = env.layout.goal_local(obs)
        assert shown[1] < -2.0 * abs(shown[0])  # the observation points at the door

        seen: list[tuple[int, np.ndarray, dict]] = []
        before: list[dict] = []

        def observer(kind: str, **kw) -> None:
            if kind == "episode_start":
                before.append(kw["info"])
            elif kind == "step":
                seen.append((kw["controller"], kw["action"], before[-1]))
                before.append(kw["info"])

        policy = Policy(env.layout, cfg)
        policy.load(Learner(env.layout, cfg, seed=0).policy_weights())  # untrained
        loop = ActorLoop(env, env.layout, cfg, policy, DroppedExperience(), NoNewWeights(),
                         seed=0, observer=observer)  # fmt: skip
        for _ in range(300):
            loop.step()
        pid_steps = [(a, i) for c, a, i in seen if c == 1]
        assert len(pid_steps) > 10  # an untrained switch picks PID about a third of the time
        for action, info_then in pid_steps:
            toward = pid_action(info_then["guidance_goal"], cfg.controllers, cfg.sim)
            assert action == pytest.approx(clip_action(toward, cfg.sim), abs=1e-6)
    finally:
        env.close()
