"""Episodes, reward (Eq. 1), goal sampling, determinism and the Gymnasium API of the envs."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sguide.common.sim  # noqa: F401  (registers the env ids)
from sguide.common.config import SimConfig
from sguide.common.obs import ObsLayout
from sguide.common.sim import TurtlebotEnv, layout_for, resolve_world, sample_goal_set
from sguide.common.sim.scene import BASE_RADIUS, closest_points

C = SimConfig().time_penalty


@pytest.fixture
def stage():
    env = TurtlebotEnv("stage")
    yield env
    env.close()


def test_reach_gives_plus_five_and_ends(stage):
    # Start at the origin facing +x; goal 1.05 m ahead, short of the east bar (x >= 1.5).
    obs, info = stage.reset(options={"yaw": 0.0, "goal": (1.05, 0.0)})
    assert info["distance"] == pytest.approx(1.05)
    np.testing.assert_allclose(obs[-2:], [1.05, 0.0], atol=1e-6)  # goal ahead in robot frame
    rewards = []
    for _ in range(20):
        _, r, terminated, truncated, info = stage.step([0.5, 0.0])
        rewards.append(r)
        if terminated or truncated:
            break
    # d goes 1.05 -> 0.95 -> ... -> 0.35 (7 steps, shaped) -> 0.25 < 0.3 (reach).
    assert len(rewards) == 8 and terminated and not truncated
    assert info["event"] == "reach" and rewards[-1] == 5.0
    np.testing.assert_allclose(rewards[:-1], 0.1 - C, atol=1e-9)
    with pytest.raises(RuntimeError):
        stage.step([0.5, 0.0])


def test_crash_into_a_wall_gives_minus_five(stage):
    # Drive from the origin towards the north bar (y in [1.0, 1.5]).
    stage.reset(options={"yaw": math.pi / 2, "goal": (3.0, -3.0)})
    for _ in range(50):
        _, r, terminated, truncated, info = stage.step([0.5, 0.0])
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["event"] == "crash" and r == -5.0
    assert info["pose"][1] + BASE_RADIUS == pytest.approx(1.0, abs=0.11)
    # And into the outer wall.
    stage.reset(options={"start": (3.5, -3.0), "yaw": 0.0, "goal": (-3.0, 3.0)})
    for _ in range(20):
        _, r, terminated, _, info = stage.step([0.5, 0.0])
        if terminated:
            break
    assert info["event"] == "crash" and r == -5.0 and info["pose"][0] > 3.7


def test_time_out_is_truncation_not_termination(stage):
    stage.reset(options={"yaw": 0.0, "goal": (3.0, 3.0)})
    for i in range(1, 201):
        # Spin slowly on the spot: never reaches, never crashes.
        _, r, terminated, truncated, info = stage.step([0.05, stage.config.w_max])
        assert not terminated
        assert truncated == (i == 200)
        assert info["steps"] == i
    assert info["event"] == "timeout"


def test_shaped_reward_is_progress_times_cos_w_minus_c(stage):
    _, info = stage.reset(options={"yaw": 0.4, "goal": (3.0, 3.0)})
    d_prev = info["distance"]
    for action in ([0.4, 0.7], [0.3, -0.5], [0.2, 5.0]):  # the last one is clipped
        _, r, terminated, _, info = stage.step(action)
        assert not terminated
        w = info["velocity"][1]
        assert w == min(action[1], stage.config.w_max)
        gx, gy = info["goal"]
        x, y, _ = info["pose"]
        d = math.hypot(gx - x, gy - y)
        assert info["distance"] == pytest.approx(d)
        assert r == pytest.approx((d_prev - d) * math.cos(w) - C, abs=1e-12)
        d_prev = d


def test_potential_based_progress_telescopes_and_the_paper_s_difference_does_not():
    """sim.progress_gamma = gamma: driving away from the goal (cos w = 1 on every step) earns
    a discounted progress of exactly to_go_0 - gamma^T to_go_T, whatever the way; the
    paper's 1 charges the same drive (1 - gamma) x the distance after every step more."""
    gamma, goal = 0.99, (-1.0, 0.0)  # 1 m behind the robot

    def drive(progress_gamma: float) -> tuple[list[float], list[float]]:
        env = TurtlebotEnv("stage", SimConfig(progress_gamma=progress_gamma))
        try:
            _, info = env.reset(options={"yaw": 0.0, "goal": goal})
            distances, rewards = [info["distance"]], []
            for v in [0.5] * 10 + [0.05] * 2:  # away along +x with w = 0
                _, r, terminated, _, info = env.step([v, 0.0])
                assert not terminated
                rewards.append(r)
                distances.append(info["distance"])
            return distances, rewards
        finally:
            env.close()

    d, shaped = drive(gamma)
    d1, plain = drive(1.0)
    assert d == pytest.approx(d1, abs=1e-12) and d[-1] > d[0] + 0.9
    discounted = sum(gamma**t * (r + C) for t, r in enumerate(shaped))
    assert discounted == pytest.approx(d[0] - gamma ** len(shaped) * d[-1], abs=1e-9)
    for t, (r_shaped, r_plain) in enumerate(zip(shaped, plain, strict=True)):
        assert r_shaped - r_plain == pytest.approx((1 - gamma) * d[t + 1], abs=1e-12)


def test_the_trail_is_where_the_robot_was_every_k_steps_in_its_frame_now():
    env = TurtlebotEnv("stage", SimConfig(trail=3, trail_every=2))
    try:
        obs, _ = env.reset(options={"yaw": 0.0, "goal": (1.0, 1.0)})
        assert obs.shape == (130,) and env.observation_space.contains(obs)
        np.testing.assert_array_equal(env.layout.trail_local(obs), np.zeros((3, 2)))  # the start
        for _ in range(5):  # straight ahead along +x, 0.1 m a step
            obs, *_ = env.step([0.5, 0.0])
        # 2, 4 and 6 steps back (6 is before the start: the start), behind the robot.
        np.testing.assert_allclose(env.layout.trail_local(obs), [[-0.2, 0], [-0.4, 0], [-0.5, 0]],
                                   atol=1e-6)  # fmt: skip
        for _ in range(3):  # turn left, nearly on the spot (v is clipped to v_min, 0.05 m/s)
            obs, _, _, _, info = env.step([0.0, math.pi / 3])
        x, y, yaw = info["pose"]
        assert yaw > 0.5
        # 4 steps back the robot was at (0.4, 0): turned left since, it sees that point
        # behind it and to its left (x forward, y left), and back in the world it is there.
        back_x, back_y = env.layout.trail_local(obs)[1]
        c, s_ = math.cos(yaw), math.sin(yaw)
        assert back_x < -0.05 and back_y > 0.03
        world = (x + c * back_x - s_ * back_y, y + s_ * back_x + c * back_y)
        assert world == pytest.approx((0.4, 0.0), abs=1e-5)
    finally:
        env.close()


def test_info_and_spaces(stage):
    obs, info = stage.reset(seed=3)
    assert set(info) >= {"distance", "pose", "goal", "event", "ranges", "velocity"}
    assert info["event"] is None and info["velocity"] == (0.0, 0.0)
    assert obs.dtype == np.float32 and obs.shape == (124,)
    assert stage.observation_space.contains(obs)
    assert stage.layout == ObsLayout(
        "laser", stack=3, beams=40, fov_deg=240.0, max_range=5.6, laser_scale="log"
    )
    assert stage.layout == layout_for(SimConfig(), "stage")
    a = stage.action_space
    np.testing.assert_allclose(a.low, [0.05, -math.pi / 3], rtol=1e-6)
    np.testing.assert_allclose(a.high, [0.5, math.pi / 3], rtol=1e-6)
    assert a.dtype == np.float32
    assert stage.world.name == "stage" and stage.motion == "kinematic"
    with pytest.raises(ValueError, match="unknown option"):
        stage.reset(options={"gaol": (1, 1)})
    # Goal in the robot frame: x forward, y left. Facing +y, a goal at (3, 3) is ahead-right.
    obs, info = stage.reset(options={"yaw": math.pi / 2, "goal": (3.0, 3.0)})
    np.testing.assert_allclose(obs[-2:], [3.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(stage.layout.goal_local(obs), [3.0, -3.0], atol=1e-6)
    np.testing.assert_allclose(stage.layout.latest_ranges(obs), info["ranges"], atol=1e-5)


def test_layout_and_motion_follow_the_config():
    cfg = SimConfig(depth_width=40, depth_height=30, stack=2)
    lay = layout_for(cfg, "gazebo")
    assert (lay.kind, lay.width, lay.height, lay.dim) == ("depth", 40, 30, 2 * 1200 + 4)
    env = TurtlebotEnv("gazebo", config=cfg)
    try:
        assert env.layout == lay and env.motion == "wheels"
        obs, info = env.reset(seed=0)
        assert obs.shape == (lay.dim,) and info["ranges"].shape == (40,)
    finally:
        env.close()
    env = TurtlebotEnv("gazebo", config=SimConfig(motion="kinematic"))
    try:
        assert env.motion == "kinematic"
    finally:
        env.close()
    with pytest.raises(ValueError, match="sim.motion"):
        TurtlebotEnv("stage", config=SimConfig(motion="teleport"))


def _stage_bar_distance(x: float, y: float) -> float:
    """Independent geometry: distance to the four stage bars and the walls of the stage world."""
    bars = [
        (-0.5, 0.5, 1.0, 1.5),
        (-0.5, 0.5, -1.5, -1.0),
        (-2.0, -1.5, -1.0, 1.0),
        (1.5, 2.0, -1.0, 1.0),
    ]
    d = min(4.0 - abs(x), 4.0 - abs(y))
    for x0, x1, y0, y1 in bars:
        d = min(d, math.hypot(max(x0 - x, 0, x - x1), max(y0 - y, 0, y - y1)))
    return d


def test_goal_sampling_respects_exclusion_and_clearance():
    goals = sample_goal_set("stage", 3000, seed=0)
    xy = np.array([g for g, _ in goals])
    assert np.all((np.abs(xy[:, 0]) >= 2.0) | (np.abs(xy[:, 1]) >= 2.0))
    assert min(_stage_bar_distance(x, y) for x, y in xy) >= 0.25
    # Uniform over the allowed region: all four sides are used, up to the clearance edge.
    for side in (xy[:, 0] > 2, xy[:, 0] < -2, xy[:, 1] > 2, xy[:, 1] < -2):
        assert side.mean() > 0.2
    assert np.abs(xy).max() > 3.7
    yaws = np.array([yaw for _, yaw in goals])
    assert yaws.min() < -3.0 and yaws.max() > 3.0
    # Rotated boxes too (gazebo): brute-force distance to each box's outline.
    world = resolve_world("gazebo")
    for (x, y), _ in sample_goal_set(world, 500, seed=1):
        assert not (abs(x) < world.exclude_center and abs(y) < world.exclude_center)
        assert world.obstacle_distance(x, y) >= world.clearance
        for box in world.boxes:
            corners = np.array(box.corners() + box.corners()[:1])
            t = np.linspace(0, 1, 200)[:, None]
            outline = np.concatenate(
                [a + t * (b - a) for a, b in zip(corners[:-1], corners[1:], strict=True)]
            )
            assert np.min(np.hypot(outline[:, 0] - x, outline[:, 1] - y)) >= world.clearance - 1e-3


def test_goal_sets_are_deterministic_and_match_reset(stage):
    a = sample_goal_set("stage", 20, seed=7)
    assert a == sample_goal_set("stage", 20, seed=7)
    assert a != sample_goal_set("stage", 20, seed=8)
    _, info = stage.reset(seed=7)
    assert info["goal"] == a[0][0] and info["pose"][2] == pytest.approx(a[0][1])
    # Env-sampled goals obey the rule as well.
    for _ in range(200):
        _, info = stage.reset()
        gx, gy = info["goal"]
        assert (abs(gx) >= 2 or abs(gy) >= 2) and _stage_bar_distance(gx, gy) >= 0.25


@pytest.mark.parametrize("name", ["stage", "gazebo"])
def test_start_is_collision_free(name):
    env = TurtlebotEnv(name)
    try:
        for seed in range(5):
            _, info = env.reset(seed=seed)
            assert info["pose"][:2] == env.world.start
            points = closest_points(env.scene, 0.05)
            assert points == [] or min(pt[8] for pt in points) > 0
    finally:
        env.close()


def _rollout(env: gym.Env, seed: int, steps: int) -> tuple[list, list]:
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    observations, poses = [obs], [info["pose"]]
    for _ in range(steps):
        action = rng.uniform(env.action_space.low, env.action_space.high)
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        poses.append(info["pose"])
        if terminated or truncated:
            obs, info = env.reset()
            observations.append(obs)
            poses.append(info["pose"])
    return observations, poses


@pytest.mark.parametrize("env_id, steps", [("sguide/Stage-v0", 300), ("sguide/Gazebo-v0", 60)])
def test_same_seed_and_actions_give_the_same_trajectory(env_id, steps):
    a, b = gym.make(env_id), gym.make(env_id)
    try:
        # b has a history, ending near the start pose (where contact caches would survive
        # a reset): it must not leak into the next episodes.
        _rollout(b, 99, 25)
        b.reset(seed=5)
        b.step(b.action_space.low)  # 1 cm on: wheel contacts stay cached over the next reset
        obs_a, poses_a = _rollout(a, 5, steps)
        obs_b, poses_b = _rollout(b, 5, steps)
        assert poses_a == poses_b
        assert all(np.array_equal(x, y) for x, y in zip(obs_a, obs_b, strict=True))
        obs_c, _ = _rollout(a, 6, 10)
        assert not np.array_equal(obs_c[0], obs_a[0])
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("env_id", ["sguide/Stage-v0", "sguide/Gazebo-v0"])
def test_gymnasium_checker(env_id):
    env = gym.make(env_id)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # advice about unbounded goal coordinates etc.
            check_env(env.unwrapped)
    finally:
        env.close()


def test_make_accepts_world_and_config(tmp_path):
    text = resolve_world("stage").source
    custom = tmp_path / "copy.toml"
    custom.write_text(open(text).read().replace('name = "stage"', 'name = "copy"'))
    env = gym.make("sguide/Stage-v0", world=str(custom), config=SimConfig(laser_beams=20, stack=2))
    try:
        u = env.unwrapped
        assert u.world.name == "copy" and u.layout.dim == 2 * 20 + 4
        assert env.observation_space.shape == (44,)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (44,)
    finally:
        env.close()


@pytest.mark.parametrize(
    "env_id, motion, dim",
    [("sguide/Stage-v0", "kinematic", 124), ("sguide/Gazebo-v0", "wheels", 3 * 80 * 60 + 4)],
)
def test_shipped_worlds_run_a_random_episode(env_id, motion, dim):
    env = gym.make(env_id)
    try:
        assert env.unwrapped.motion == motion
        env.action_space.seed(0)
        obs, info = env.reset(seed=0)
        assert obs.shape == (dim,)
        for _ in range(200):
            obs, r, terminated, truncated, info = env.step(env.action_space.sample())
            assert np.isfinite(obs).all() and math.isfinite(r)
            if terminated or truncated:
                break
        assert terminated or truncated
        assert info["event"] in ("reach", "crash", "timeout")
    finally:
        env.close()
