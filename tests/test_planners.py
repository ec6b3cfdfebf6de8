"""The planner baselines (common/planners): grids from world files, A*, the DWA, and the
MoveBase / Oracle controllers driving the real pybullet env."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sguide.common.config import SimConfig, load_config
from sguide.common.evaluate import run_episodes
from sguide.common.planners.dwa import DWA, rollout
from sguide.common.planners.global_plan import PathTracker, plan_path
from sguide.common.planners.grid import Grid, SeenMap, world_clearance
from sguide.common.planners.move_base import MoveBase, PlannerSettings
from sguide.common.sim import TurtlebotEnv, sample_goal_set
from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.world import ROBOT_RADIUS, load_world

LETHAL = PlannerSettings().lethal
SIM = SimConfig()

# A corridor toward the goal, closed at its far end, out of the laser's range from its mouth:
# without a map the straight line leads in; with the map the plan goes round it.
DEAD_END = """
name = "deadend"
[arena]
size = [14.0, 6.0]
[[boxes]]
center = [0.5, 0.8]
size = [9.0, 0.2]
[[boxes]]
center = [0.5, -0.8]
size = [9.0, 0.2]
[[boxes]]
center = [5.0, 0.0]
size = [0.2, 1.8]
[start]
pose = [-6.0, 0.0]
yaw = 0.0
[goals]
exclude_center = 1.0
clearance = 0.3
[sensor]
kind = "laser"
"""


def write_world(tmp_path, text: str, name: str = "w.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_grid_of_a_world_file_holds_each_cells_distance_to_boxes_and_walls(tmp_path):
    world = load_world(
        write_world(
            tmp_path,
            'name = "one"\n[arena]\nsize = [4.0, 2.0]\n[[boxes]]\ncenter = [1.0, 0.0]\n'
            "size = [0.4, 0.4]\nyaw = 0.7853981633974483\n[start]\npose = [-1.0, 0.0]\n"
            '[goals]\nexclude_center = 0.5\nclearance = 0.2\n[sensor]\nkind = "laser"\n',
        )
    )
    grid = Grid.for_world(world, 0.1)
    assert grid.shape == (20, 40)
    clearance = world_clearance(world, grid)
    assert clearance[grid.cell(1.0, 0.0)] == 0.0  # inside the box
    # The box is turned 45°: its corner points along +x, at 1 + 0.2·√2, nearest to this cell.
    x_corner = 1.0 + 0.2 * math.sqrt(2)
    cx, cy = grid.center(*grid.cell(1.5, 0.0))
    assert clearance[grid.cell(1.5, 0.0)] == pytest.approx(
        min(math.hypot(cx - x_corner, cy), 2.0 - cx, 1.0 - cy)
    )
    cx, cy = grid.center(*grid.cell(-1.0, 0.0))
    assert clearance[grid.cell(-1.0, 0.0)] == pytest.approx(min(cx + 2.0, 1.0 - abs(cy)))


def test_inflation_blocks_cells_within_the_robot_radius_plus_clearance_of_stage_bars():
    world = resolve_world("stage")
    grid = Grid.for_world(world, 0.1)
    blocked = world_clearance(world, grid) < LETHAL
    assert blocked[grid.cell(0.0, 1.25)]  # in the north bar
    assert blocked[grid.cell(0.05, 0.85)]  # 0.15 m from its face at y = 1
    assert not blocked[grid.cell(0.05, 0.65)]  # 0.35 m from it
    assert blocked[grid.cell(3.85, 0.05)] and not blocked[grid.cell(3.55, 0.05)]  # east wall
    free = (~blocked).mean()
    assert 0.6 < free < 0.9  # the bars and the wall margin, not the whole arena


def test_seen_map_remembers_hits_and_inflates_around_them():
    grid = Grid.for_world(resolve_world("stage"), 0.1)
    seen = SeenMap(grid, reach=0.6)
    assert seen.mark(np.array([[1.03, 1.04], [1.07, 1.06], [-2.0, 0.55]])) == 2  # two cells
    assert seen.mark(np.array([[1.04, 1.04]])) == 0  # a cell already known
    assert seen.occupied.sum() == 2
    assert seen.clearance[grid.cell(1.05, 1.05)] < 0.05
    assert seen.clearance[grid.cell(1.35, 1.05)] == pytest.approx(math.hypot(1.35 - 1.07, 0.01))
    assert np.isinf(seen.clearance[grid.cell(0.0, -2.0)])  # nothing known there
    near = seen.points_near(1.0, 1.0, 0.5)
    assert near.tolist() == [[1.04, 1.04]]  # the latest hit of that cell; not the far one


def test_astar_path_goes_round_the_bars_and_keeps_clear_of_them():
    world = resolve_world("stage")
    grid = Grid.for_world(world, 0.1)
    clearance = world_clearance(world, grid)
    start, goal = np.array([0.0, 0.0]), np.array([0.0, -3.5])  # the south bar is in between
    path = plan_path(grid, clearance, start, goal, LETHAL, 0.6)
    assert path is not None and len(path) > 2
    assert np.allclose(path[0], start) and np.allclose(path[-1], goal)
    for a, b in zip(path[:-1], path[1:], strict=True):
        for t in np.linspace(0, 1, 5):
            x, y = a + t * (b - a)
            assert world.obstacle_distance(x, y) > ROBOT_RADIUS
    assert min(world.obstacle_distance(*p) for p in path[1:-1]) >= LETHAL - 0.08
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    assert 3.5 < length < 6.0  # a detour round the bar, not a wander


def test_no_path_into_a_closed_box_and_straight_line_when_nothing_is_known(tmp_path):
    world = load_world(
        write_world(
            tmp_path,
            'name = "walled"\n[arena]\nsize = [8.0, 6.0]\n'
            + "".join(
                f"[[boxes]]\ncenter = [{cx}, {cy}]\nsize = [{sx}, {sy}]\n"
                for cx, cy, sx, sy in (
                    (2, 1, 2, 0.2),
                    (2, -1, 2, 0.2),
                    (1, 0, 0.2, 2),
                    (3, 0, 0.2, 2),
                )
            )
            + "[start]\npose = [-2.0, 0.0]\n[goals]\nexclude_center = 0.5\nclearance = 0.2\n"
            '[sensor]\nkind = "laser"\n',
        )
    )
    grid = Grid.for_world(world, 0.1)
    start, inside = np.array([-2.0, 0.0]), np.array([2.0, 0.0])
    assert plan_path(grid, world_clearance(world, grid), start, inside, LETHAL, 0.6) is None
    unknown = SeenMap(grid, 0.6).clearance
    assert plan_path(grid, unknown, start, inside, LETHAL, 0.6).tolist() == [[-2, 0], [2, 0]]


def test_path_tracker_carrot_runs_ahead_along_the_path():
    tracker = PathTracker(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]))
    assert tracker.update(np.array([0.5, 0.1])) == pytest.approx(0.1)
    assert tracker.carrot(np.array([0.5, 0.1]), 1.0).tolist() == pytest.approx([1.5, 0.0])
    assert tracker.carrot(np.array([1.5, 0.0]), 1.0).tolist() == pytest.approx([2.0, 0.5])
    tracker.update(np.array([2.1, 1.0]))
    assert tracker.segment == 1
    assert tracker.carrot(np.array([2.1, 1.0]), 5.0).tolist() == [2.0, 2.0]  # the end


@settings(max_examples=40, deadline=None)
@given(
    pose=st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-math.pi, math.pi)),
    points=st.lists(st.tuples(st.floats(-4, 4), st.floats(-4, 4)), max_size=30),
    carrot=st.tuples(st.floats(-4, 4), st.floats(-4, 4)),
)
def test_dwa_commands_stay_within_the_action_bounds(pose, points, carrot):
    dwa = DWA(SIM, horizon=1.6, safety=0.08)
    v, w = dwa.command(pose, np.array(points, dtype=float).reshape(-1, 2), np.array(carrot))
    assert SIM.v_min <= v <= SIM.v_max
    assert -SIM.w_max <= w <= SIM.w_max


def test_dwa_before_a_wall_slows_to_its_least_speed_then_turns_keeping_its_gap():
    """v_min > 0: the robot cannot stop, so "stopping" is creeping at v_min, then turning."""
    dwa = DWA(SIM, horizon=1.6, safety=0.08)
    carrot = np.array([3.0, 0.0])  # straight ahead, behind the wall
    # In open space: full speed straight at the carrot.
    v, w = dwa.command((0.0, 0.0, 0.0), np.empty((0, 2)), carrot)
    assert (v, w) == (pytest.approx(SIM.v_max), pytest.approx(0.0))
    for wall_x, must_turn in ((0.6, False), (0.33, True)):  # gaps of 0.42 m and 0.15 m
        wall = np.stack([np.full(81, wall_x), np.linspace(-2, 2, 81)], axis=1)
        v, w = dwa.command((0.0, 0.0, 0.0), wall, carrot)
        assert v == pytest.approx(SIM.v_min)
        assert (abs(w) > 0.3) == must_turn
        xs, ys, _ = rollout(0.0, 0.0, 0.0, np.array([v]), np.array([w]), dwa.times)
        assert dwa.clearances(xs, ys, wall)[0] > 0.08


def test_dwa_with_no_admissible_arc_takes_the_slowest_clearest_turn():
    dwa = DWA(SIM, horizon=1.6, safety=0.08)
    angles = np.linspace(-math.pi, math.pi, 60, endpoint=False)
    ring = 0.2 * np.stack([np.cos(angles), np.sin(angles)], axis=1)  # 2.4 cm round the disc
    v, _ = dwa.command((0.0, 0.0, 0.0), ring, np.array([3.0, 0.0]))
    assert v == pytest.approx(SIM.v_min)


def test_dwa_driving_the_real_robot_at_a_wall_never_hits_it(tmp_path):
    world = write_world(
        tmp_path,
        'name = "wall"\n[arena]\nsize = [6.0, 6.0]\n[[boxes]]\ncenter = [1.5, 0.0]\n'
        "size = [0.3, 5.9]\n[start]\npose = [-1.0, 0.0]\nyaw = 0.0\n[goals]\n"
        'exclude_center = 0.5\nclearance = 0.2\n[sensor]\nkind = "laser"\n',
    )
    env = TurtlebotEnv(world=world)
    dwa = DWA(env.config, horizon=1.6, safety=0.08)
    seen = SeenMap(Grid.for_world(env.world, 0.1), 0.6)
    from sguide.common.planners.move_base import scan_points

    try:
        obs, info = env.reset(options={"goal": (2.5, 0.0)})  # unreachable behind the wall
        for _ in range(120):
            seen.mark(scan_points(env.layout, obs, info["pose"]))
            x, y, _ = info["pose"]
            action = dwa.command(info["pose"], seen.points_near(x, y, dwa.reach), (2.5, 0.0))
            obs, _, terminated, truncated, info = env.step(action)
            assert info["event"] != "crash", info["pose"]
            assert env.world.obstacle_distance(*info["pose"][:2]) > ROBOT_RADIUS
            if truncated:
                obs, info = env.reset(options={"goal": (2.5, 0.0)})
    finally:
        env.close()


@pytest.mark.parametrize("name", ["oracle", "movebase"])
def test_both_planners_in_stage_command_only_actions_within_the_bounds(name):
    cfg = load_config(None, ["sim.world=stage"])
    env = TurtlebotEnv(config=cfg.sim)
    planner = MoveBase(name, lambda: env.world, env.layout, cfg.sim)
    actions = []

    def act(obs, info):
        actions.append(planner(obs, info))
        return actions[-1]

    try:
        result = run_episodes(env, act, sample_goal_set(env.world, 6, 7))
    finally:
        env.close()
    a = np.array(actions)
    assert len(a) == result.mean_steps * 6
    assert (a[:, 0] >= cfg.sim.v_min).all() and (a[:, 0] <= cfg.sim.v_max).all()
    assert (np.abs(a[:, 1]) <= cfg.sim.w_max + 1e-6).all()
    assert result.success_rate >= 5 / 6


@pytest.mark.slow
def test_oracle_alone_reaches_the_stage_goals_through_sguide_eval():
    r = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "eval", "--controller", "oracle"]
        + ["--world", "stage", "--episodes", "20", "--seed", "5"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 20
    assert result["success_rate"] >= 0.95  # PID alone reaches under half of these
    assert result["crash_rate"] == 0.0
    assert "ORACLE alone in world stage" in r.stdout


@pytest.mark.slow
def test_movebase_without_a_map_falls_behind_the_oracle_in_a_dead_end(tmp_path):
    cfg = load_config(None, [f"sim.world={write_world(tmp_path, DEAD_END)}"])
    env = TurtlebotEnv(config=cfg.sim)
    goals = [((6.0, y), 0.0) for y in (-0.3, 0.0, 0.3)]  # behind the corridor's closed end
    results = {}
    try:
        for name in ("oracle", "movebase"):
            planner = MoveBase(name, lambda: env.world, env.layout, cfg.sim)
            results[name] = run_episodes(env, planner, goals)
    finally:
        env.close()
    oracle, movebase = results["oracle"], results["movebase"]
    assert oracle.success_rate == 1.0
    assert movebase.crash_rate == 0.0
    # Without the map it drives into the corridor and must come back out: slower or late.
    assert movebase.success_rate < 1.0 or movebase.mean_steps > 1.3 * oracle.mean_steps
