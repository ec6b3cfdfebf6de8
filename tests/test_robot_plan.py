"""A path policy on a robot (sim.goal_observation = path): the global planner's plan on
``plan`` (nav_msgs/Path) in place of the sim's map. The codec, the goal vector from a plan
and a scan (services/robot/plan.py), and end to end: `sguide robot-sim --plan` (the planner)
and `sguide actor --robot ros2` with a path policy, over a real Zenoh router on 127.0.0.1."""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest
from test_robot_e2e import DATA, LENIENT, actor_args, procs, router  # noqa: F401 (fixtures)

from sguide.common.obs import to_robot_frame
from sguide.common.sim.geodesic import PATH_MARGIN
from sguide.common.sim.world import ROBOT_RADIUS
from sguide.common.transport import ros2 as r
from sguide.services.robot.inputs import scan_points
from sguide.services.robot.plan import (
    PLAN_GOAL_TOLERANCE_M,
    clear_segments,
    plan_for_goal,
    plan_goal_vector,
)

DOOR = str(DATA / "door.toml")  # tests/test_geodesic.py's wall with a door
# The final policy of `sguide train --world random --steps 300000 --seed 1 --set
# sim.goal_observation=path --set sim.progress_distance=geodesic` (RESULTS.md, "With a map";
# results/worlds-random/path-s1/): held-out generated worlds 0.995, office 1.00.
PATH_POLICY = DATA / "robot_path_policy.safetensors"


def polyline(*corners: tuple[float, float], step: float = 0.05) -> np.ndarray:
    """Points every `step` along the corners, as a grid planner's path comes."""
    out = [np.array(corners[0], dtype=float)]
    for a, b in zip(corners, corners[1:], strict=False):
        n = max(1, math.ceil(math.dist(a, b) / step))
        out += [np.array(a) + (np.array(b) - np.array(a)) * i / n for i in range(1, n + 1)]
    return np.array(out)


# A wall across x = 1 from y = -3 to 3 with a doorway at y in [1.5, 2.5]; the robot at the
# origin facing +x, the goal behind the wall at (3, 0); the plan goes through the door.
WALL = np.array([(1.0, y) for y in np.arange(-3.0, 3.0, 0.02) if not 1.5 < y < 2.5])
GOAL = (3.0, 0.0)
PLAN = polyline((0.0, 0.0), (0.6, 2.0), (1.4, 2.0), GOAL)


def length(points: np.ndarray) -> float:
    return float(np.hypot(*np.diff(points, axis=0).T).sum())


# ----------------------------------------------------------------------------- codec


def test_a_path_round_trips_and_bad_paths_are_refused_with_the_problem_named():
    points = np.array([[0.0, 0.0], [0.5, 0.25], [1.0, 1.0]])
    plan = r.decode_path(r.encode_path(7.5, "/map", points))
    assert plan.frame == "map" and plan.stamp == 7.5
    assert plan.points.tolist() == points.tolist()
    with pytest.raises(r.RosDecodeError, match="path has no poses"):
        r.decode_path(r.encode_path(0.0, "map", np.zeros((0, 2))))
    with pytest.raises(r.RosDecodeError, match="path pose 1 has a non-finite position"):
        r.decode_path(r.encode_path(0.0, "map", np.array([[0.0, 0.0], [math.nan, 1.0]])))
    with pytest.raises(r.RosDecodeError, match="expected nav_msgs/msg/Path, got geometry_msgs"):
        r.decode_path(r.encode_twist(0.1, 0.0))
    mixed = r.STORE.types[r.PATH](
        header=r._header(0.0, "map"),
        poses=[r.STORE.types[r.POSE_STAMPED](header=r._header(0.0, "odom"),
                                             pose=r._pose(1.0, 2.0, 0.0))],
    )  # fmt: skip
    with pytest.raises(r.RosDecodeError, match="path pose 0 is in frame 'odom', the path in 'map'"):
        r.decode_path(r._serialize(mixed, r.PATH))


# ----------------------------------------------------------------------------- the goal vector


def test_behind_a_wall_the_vector_points_along_the_plan_and_is_as_long_as_it():
    (gx, gy), to_go = plan_goal_vector(PLAN, GOAL, WALL, reach=5.6)
    assert to_go == pytest.approx(length(PLAN), abs=1e-9)
    assert math.hypot(gx, gy) == pytest.approx(length(PLAN))
    # Towards the door (left), not the goal (ahead): steeper than the plan's first leg's
    # start, short of the wall, and a straight drive there is clear of it.
    bearing = math.atan2(gy, gx)
    assert math.radians(50) < bearing < math.radians(80)
    assert clear_segments(np.array([[gx, gy]]) * 0.3, WALL, ROBOT_RADIUS + PATH_MARGIN)[0]
    # The same scene without the wall: the goal is in sight, the vector is the straight line.
    (gx, gy), to_go = plan_goal_vector(PLAN, GOAL, np.zeros((0, 2)), reach=5.6)
    assert (gx, gy) == GOAL and to_go == pytest.approx(3.0)


def test_it_never_heads_beyond_the_scanners_range_and_counts_the_way_from_the_nearest_point():
    # 10 m of straight plan in the open, the robot 0.3 m beside its start: the goal is out of
    # range, so the vector points at a plan point within range; its length is the way left.
    plan = polyline((0.0, 0.0), (10.0, 0.0))
    robot = (2.0, 0.3, 0.0)
    local = to_robot_frame(robot, plan)
    goal_local = to_robot_frame(robot, np.array([[10.0, 0.0]]))[0]
    (gx, gy), to_go = plan_goal_vector(local, tuple(goal_local), np.zeros((0, 2)), reach=5.6)
    assert to_go == pytest.approx(0.3 + 8.0, abs=1e-6)  # to the plan, then along it
    assert math.hypot(gx, gy) == pytest.approx(max(to_go, math.hypot(*goal_local)))
    toward = np.array([gx, gy]) / math.hypot(gx, gy)
    farthest = np.array([5.6 * math.cos(math.asin(0.3 / 5.6)), -0.3])  # on the plan, in range
    assert toward == pytest.approx(farthest / np.linalg.norm(farthest), abs=0.01)


def test_clear_segments_is_the_distance_from_each_obstacle_to_each_segment():
    rng = np.random.default_rng(4)
    ends = rng.uniform(-4, 4, size=(60, 2))
    obstacles = rng.uniform(-6, 6, size=(30, 2))
    # Brute force: the closest point of each segment, sampled every millimetre or so.
    t = np.linspace(0, 1, 8001)
    nearest = np.array([
        np.min(np.hypot(*(obstacles[:, None, :] - t[None, :, None] * e).transpose(2, 0, 1)))
        for e in ends
    ])  # fmt: skip
    for required in (0.1, 0.28, 0.6):
        got = clear_segments(ends, obstacles, required)
        sure = np.abs(nearest - required) > 1e-3  # away from the boundary
        assert (got[sure] == (nearest[sure] >= required)).all()
        assert 0 < got.sum() < len(ends)  # both outcomes occur
    assert clear_segments(ends, np.zeros((0, 2)), 0.28).all()


def test_a_plan_counts_only_for_its_goal_whatever_the_frames():
    plan = r.Plan(0.0, "map", polyline((0.0, 0.0), (2.0, 1.0)))
    here = {"map": (0.0, 0.0, 0.0), "odom": (5.0, 5.0, math.pi / 2)}  # map = odom rotated
    # The same goal given in odom: map (2, 1) is odom (5 - 1, 5 + 2).
    goal_odom = r.Pose2D(0.0, "odom", 4.0, 7.0, 0.0)
    assert plan_for_goal(plan, goal_odom, here.__getitem__) is plan
    moved = r.Pose2D(0.0, "map", 2.0, 1.0 + 1.5 * PLAN_GOAL_TOLERANCE_M, 0.0)
    assert plan_for_goal(plan, moved, here.__getitem__) is None  # a plan to another goal
    assert plan_for_goal(None, goal_odom, here.__getitem__) is None


def test_scan_points_are_the_returns_within_the_scanners_limits():
    ranges = np.array([1.0, np.inf, np.nan, -np.inf, 0.05, 9.0])
    scan = r.Scan(0.0, -math.pi / 2, math.pi / 5, 0.1, 5.6, ranges)
    pts = scan_points(scan)
    # beam 0 at -90° (1 m: a return), beam 3 at +18° (-inf: too close, at range_min);
    # no return, NaN, below range_min and beyond range_max are not obstacles.
    assert pts == pytest.approx(np.array([[0.0, -1.0], [0.1 * math.cos(0.1 * math.pi),
                                                        0.1 * math.sin(0.1 * math.pi)]]))  # fmt: skip


# ----------------------------------------------------------------------------- end to end


def sim_args(endpoint: str, *extra: str) -> list[str]:
    return ["robot-sim", "--connect", endpoint, "--world", DOOR, *extra]


@pytest.mark.slow
@pytest.mark.skipif(not PATH_POLICY.is_file(), reason="the shipped path policy file is missing")
def test_a_path_policy_drives_through_the_door_on_the_planners_plan(router, procs):  # noqa: F811
    endpoint, _ = router
    # robot-sim --seed 7 draws the goal (1.18, 2.14): 2.2 m from the start, straight across
    # the wall; the way round its end is ~8 m. The straight-goal policies time out there
    # every time. The sim runs in real time, so a stall of this shared machine can make the
    # policy act on a late scan and crash (seen twice in ~6 full suites, never alone): a
    # second try from a fresh sim is allowed; a policy that cannot use the plan fails both.
    policy = ["--policy", str(PATH_POLICY), "--set", f"sim.world={DOOR}"]
    tries = []
    for attempt in (1, 2):
        sim = procs(f"sim{attempt}", *sim_args(endpoint, "--goals", "1", "--seed", "7", "--plan",
                                               "--goal-timeout", "80"))  # fmt: skip
        actor = procs(
            f"actor{attempt}", *actor_args(endpoint, *policy, "--episodes", "1", *LENIENT)
        )
        assert actor.wait(120) == 0, actor.text()[-3000:]
        result = actor.last_json()
        sim.p.send_signal(signal.SIGTERM)
        sim.wait(20)
        tries.append(actor.text()[-1500:])
        assert result["ros_rejected.plan"] == 0
        if result["reached"] == 1:
            break
    assert result["reached"] == 1, "\n---\n".join(tries)
    assert sim.last_json()["reached"] == 1 and sim.last_json()["bumps"] == 0


@pytest.mark.skipif(not PATH_POLICY.is_file(), reason="the shipped path policy file is missing")
@pytest.mark.slow
def test_without_a_plan_a_path_policy_waits_and_says_for_what(router, procs):  # noqa: F811
    endpoint, _ = router
    sim = procs("sim", *sim_args(endpoint, "--goals", "1", "--seed", "7"))  # no --plan
    policy = ["--policy", str(PATH_POLICY), "--set", f"sim.world={DOOR}"]
    actor = procs("actor", *actor_args(endpoint, *policy, "--episodes", "1", *LENIENT))
    from helpers import wait_until

    wait_until("the actor's report", lambda: "no plan to this goal on plan" in actor.text(), 60)
    assert "episode start" not in actor.text()
    actor.p.send_signal(signal.SIGTERM)
    assert actor.wait(20) == 0
    assert actor.last_json()["commands"] <= 1  # at most the zero Twist at exit
    sim.p.send_signal(signal.SIGTERM)
    assert sim.wait(20) == 0
    assert sim.last_json()["reached"] == 0 and sim.last_json()["commands"] <= 1


# ----------------------------------------------------------------------------- the source


class PlanningRobot:
    """The test as a robot with a planner: a 360-beam scan at 10 Hz (a wall 1 m away across
    ±60° ahead), odom at 25 Hz at `pose`, the goal (3, 0) and a plan round the wall once a
    second, all in the odom frame."""

    PLAN = polyline((0.0, 0.0), (0.0, 2.0), (3.0, 2.0), (3.0, 0.0))

    def __init__(self, session) -> None:
        import logging
        import threading

        from sguide.common.transport import keys
        from sguide.services.robot.link import LinkConfig, RosLink

        self.link = RosLink(
            session, LinkConfig("bridge", "", 0, "test_robot"), logging.getLogger("robot")
        )
        self.pubs = {
            topic: self.link.publisher(topic, msgtype)
            for topic, msgtype in (
                (keys.ROS_SCAN, r.LASER_SCAN),
                (keys.ROS_ODOM, r.ODOMETRY),
                (keys.ROS_GOAL_POSE, r.POSE_STAMPED),
                (keys.ROS_PLAN, r.PATH),
            )
        }
        self.keys = keys
        bearings = -math.pi + 2 * math.pi * np.arange(360) / 360
        self.ranges = np.where(np.abs(bearings) < math.radians(60), 1.0, 5.0)
        self.pose = (0.0, 0.0, 0.0)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import time

        k, tick = self.keys, 0
        while not self._stop.wait(0.04):
            now, tick = time.time(), tick + 1
            self.pubs[k.ROS_ODOM].put(r.encode_odometry(now, *self.pose, 0.0, 0.0))
            if tick % 2 == 0:
                scan = r.encode_scan(now, "laser", -math.pi, math.pi / 180, 0.1, 5.6, self.ranges)
                self.pubs[k.ROS_SCAN].put(scan)
            if tick % 25 == 1:
                self.pubs[k.ROS_GOAL_POSE].put(r.encode_pose_stamped(now, "odom", 3.0, 0.0))
                self.pubs[k.ROS_PLAN].put(r.encode_path(now, "odom", self.PLAN))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for pub in self.pubs.values():
            pub.close()
        self.link.close()


@pytest.mark.parametrize("progress", ["euclidean", "geodesic"])
def test_the_source_shows_a_path_policy_the_plan_and_rewards_progress_along_it(
    router,  # noqa: F811
    progress,
):
    from sguide.common.config import Config
    from sguide.services.robot.source import Ros2Source

    _endpoint, session = router
    robot = PlanningRobot(session)
    cfg = Config()
    cfg.sim.goal_observation = "path"
    cfg.sim.progress_distance = progress
    cfg.actor.ros_watchdog_s = 1.5
    source = Ros2Source(cfg, session)
    try:
        obs, info = source.reset()
        gx, gy = source.layout.goal_local(obs)
        # Not the goal straight ahead behind the wall: left, along the plan, as long as it.
        assert gy > 2 * abs(gx) and math.hypot(gx, gy) == pytest.approx(7.0, abs=0.05)
        assert info["guidance_goal"] == pytest.approx([3.0, 0.0], abs=1e-6)  # the controllers'
        # The robot moves 0.2 m along the plan's first leg (away from the goal's straight line).
        robot.pose = (0.0, 0.2, 0.0)
        obs, reward, terminated, truncated, info = source.step(np.zeros(2))
        assert not (terminated or truncated)
        c = cfg.sim.time_penalty
        if progress == "geodesic":  # the way left along the plan fell by 0.2 m
            assert reward == pytest.approx(0.2 - c, abs=0.01)
        else:  # the straight line to the goal grew a little
            assert reward == pytest.approx(3.0 - math.hypot(3.0, 0.2) - c, abs=0.01)
        gx, gy = source.layout.goal_local(obs)
        assert math.hypot(gx, gy) == pytest.approx(6.8, abs=0.05)
    finally:
        source.close()
        robot.close()
