"""Sensors, motion and collisions of the pybullet Turtlebot (real pybullet, custom worlds)."""

from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from sguide.common.config import SimConfig
from sguide.common.sim import TurtlebotEnv, training_env
from sguide.common.sim.scene import BASE_RADIUS

# A 20 x 20 m arena (walls 10 m away: beyond the 5.6 m laser) with one bar whose near face
# is at x = 1.75 m, spanning y in [-1, 1].
ONE_BOX = """\
name = "one_box"
[arena]
size = [20.0, 20.0]
[[boxes]]
center = [2.0, 0.0]
size = [0.5, 2.0]
[start]
pose = [0.0, 0.0]
[goals]
exclude_center = 0.0
clearance = 0.25
[sensor]
kind = "{kind}"
"""
FACE_X = 1.75
GOAL_FAR = (-9.0, 9.0)


@pytest.fixture
def world_file(tmp_path):
    def make(kind: str = "laser") -> str:
        path = tmp_path / f"one_box_{kind}.toml"
        path.write_text(ONE_BOX.format(kind=kind))
        return str(path)

    return make


def _env(path: str, **cfg) -> TurtlebotEnv:
    return TurtlebotEnv(world=path, config=SimConfig(**cfg))


def _ray_to_box(x0: float, y0: float, heading: float) -> float:
    """Distance along a ray to the bar [1.75, 2.25] x [-1, 1] (slab method), inf if missed."""
    c, s = math.cos(heading), math.sin(heading)
    t_near, t_far = 0.0, math.inf
    for origin, direction, lo, hi in ((x0, c, FACE_X, FACE_X + 0.5), (y0, s, -1.0, 1.0)):
        if abs(direction) < 1e-12:
            if not lo <= origin <= hi:
                return math.inf
            continue
        t1, t2 = sorted(((lo - origin) / direction, (hi - origin) / direction))
        t_near, t_far = max(t_near, t1), min(t_far, t2)
    return t_near if t_near <= t_far else math.inf


@pytest.mark.parametrize(
    "start, yaw", [((0.0, 0.0), 0.0), ((0.0, -3.0), math.pi / 2), ((4.0, 0.5), math.pi - 0.2)]
)
def test_laser_reads_known_distances(world_file, start, yaw):
    env = _env(world_file("laser"), laser_rays=6)
    try:
        obs, info = env.reset(options={"start": start, "yaw": yaw, "goal": GOAL_FAR})
        ranges = info["ranges"]
        rays = env.config.laser_rays
        assert rays > 1  # random worlds' sector laser: several rays per beam, the nearest kept
        sectors = env.layout.sector_ray_angles(rays).reshape(40, rays)
        assert ranges.shape == (40,)
        hit = 0
        for bearings, r in zip(sectors, ranges, strict=True):
            expected = min(min(_ray_to_box(start[0], start[1], yaw + a) for a in bearings), 5.6)
            hit += expected < 5.6
            assert r == pytest.approx(expected, abs=0.01), (bearings, r, expected)
        assert 3 <= hit <= 37  # both hits and misses were checked
        # The observation's scan is the layout's encoding of d/5.6 (log by default: common/
        # obs.py, tests/test_laser_scale.py); all three stacked copies equal.
        scans = obs[:120].reshape(3, 40)
        np.testing.assert_allclose(scans[2], env.layout.laser_frame(ranges / 5.6), atol=1e-6)
        np.testing.assert_allclose(env.layout.laser_ranges(scans[2]), ranges, atol=1e-4)
        np.testing.assert_array_equal(scans[0], scans[2])
    finally:
        env.close()


def test_laser_sees_hits_and_misses(world_file):
    env = _env(world_file("laser"))
    try:
        _, info = env.reset(options={"yaw": 0.0, "goal": GOAL_FAR})
        ranges = info["ranges"]
        # A beam sees the bar when any part of its sector does (the sector's edge nearest
        # ahead inside the bar's angular half-width).
        spacing = math.radians(240.0) / 39
        nearest_edge = np.abs(env.layout.beam_angles()) - spacing / 2
        hits = nearest_edge < math.atan(1.0 / FACE_X) - 0.01
        assert hits.sum() >= 6
        assert np.all(ranges[hits] < 2.1) and np.all(ranges[~hits] == pytest.approx(5.6))
    finally:
        env.close()


def test_scan_stack_is_oldest_first(world_file):
    env = _env(world_file("laser"))
    try:
        env.reset(options={"yaw": 0.0, "goal": GOAL_FAR})
        centre = 20  # beam 20 points 3.1 degrees left of ahead: hits the face
        d0 = FACE_X / math.cos(env.layout.beam_angles()[centre])
        for _ in range(2):
            obs, *_ = env.step([0.5, 0.0])  # 0.1 m closer each step
        scans = env.layout.laser_ranges(obs[:120].reshape(3, 40))
        np.testing.assert_allclose(scans[:, centre], [d0, d0 - 0.1, d0 - 0.2], atol=0.01)
        np.testing.assert_allclose(obs[120:122], [0.5, 0.0])
    finally:
        env.close()


def test_depth_reads_box_distance_at_image_centre(world_file):
    env = _env(world_file("depth"))
    try:
        for start_x in (0.0, 0.75):
            obs, info = env.reset(options={"start": (start_x, 0.0), "yaw": 0.0, "goal": GOAL_FAR})
            lay = env.layout
            assert lay.kind == "depth" and obs.shape == (lay.dim,)
            frame = obs[lay.sensor_size - lay.frame_size : lay.sensor_size].reshape(
                lay.height, lay.width
            )
            h, w = lay.height // 2, lay.width // 2
            centre = frame[h - 1 : h + 1, w - 1 : w + 1].mean() * lay.max_range
            assert centre == pytest.approx(FACE_X - start_x, abs=0.03)
            assert 0.0 <= frame.min() and frame.max() <= 1.0
            # The image's top corners look over the box's edges at nothing: far clip.
            assert frame[0, 0] == pytest.approx(1.0, abs=1e-3)
            # info ranges: centre row as ranges, the middle ones on the face.
            assert info["ranges"][w] == pytest.approx(
                (FACE_X - start_x) / math.cos(lay.beam_angles()[w]), abs=0.03
            )
    finally:
        env.close()


def _run(env: TurtlebotEnv, v: float, w: float, k: int) -> tuple[float, float]:
    """Path length (sum of per-step chords) and total heading change over k steps."""
    length = turn = 0.0
    x, y, yaw = env.pose
    for _ in range(k):
        _, _, terminated, truncated, info = env.step([v, w])
        assert not terminated and not truncated
        nx, ny, nyaw = info["pose"]
        length += math.hypot(nx - x, ny - y)
        turn += math.atan2(math.sin(nyaw - yaw), math.cos(nyaw - yaw))
        x, y, yaw = nx, ny, nyaw
    return length, turn


COMMANDS = [(0.3, 0.0), (0.5, 0.5), (0.2, -0.8), (0.1, 1.0)]


@pytest.mark.parametrize("v, w", COMMANDS)
def test_kinematic_mode_follows_commands(world_file, v, w):
    env = _env(world_file("laser"), motion="kinematic")
    try:
        env.reset(options={"start": (-5.0, 0.0), "yaw": 0.3, "goal": GOAL_FAR})
        k = 15
        length, turn = _run(env, v, w, k)
        assert length == pytest.approx(v * 0.2 * k, rel=0.05)
        assert turn == pytest.approx(w * 0.2 * k, rel=0.05, abs=1e-9)
        # Exactly the unicycle arc, closed form.
        x, y, yaw = env.pose
        T = 0.2 * k
        if w:
            ex = -5.0 + v / w * (math.sin(0.3 + w * T) - math.sin(0.3))
            ey = -v / w * (math.cos(0.3 + w * T) - math.cos(0.3))
        else:
            ex, ey = -5.0 + v * T * math.cos(0.3), v * T * math.sin(0.3)
        assert (x, y) == pytest.approx((ex, ey), abs=1e-9)
    finally:
        env.close()


@pytest.mark.parametrize("v, w", COMMANDS)
def test_wheels_mode_follows_commands_after_the_ramp(world_file, v, w):
    """Physics: measure after 5 steps (1 s) once the 1 m/s², 3 rad/s² ramp has settled."""
    env = _env(world_file("depth"), motion="wheels")
    try:
        assert env.motion == "wheels"
        env.reset(options={"start": (-5.0, 0.0), "yaw": 0.3, "goal": GOAL_FAR})
        _run(env, v, w, 5)
        k = 15
        length, turn = _run(env, v, w, k)
        assert length == pytest.approx(v * 0.2 * k, rel=0.10)
        assert turn == pytest.approx(w * 0.2 * k, rel=0.10, abs=0.02)
        # Still upright on its wheels.
        z = p.getBasePositionAndOrientation(env.scene.robot, physicsClientId=env.client)[0][2]
        assert z == pytest.approx(0.07, abs=0.005)
    finally:
        env.close()


def test_wheels_mode_ramps_up_within_the_acceleration_limit(world_file):
    env = _env(world_file("depth"), motion="wheels")
    try:
        env.reset(options={"start": (-5.0, 0.0), "yaw": 0.0, "goal": GOAL_FAR})
        first, _ = _run(env, 0.5, 0.0, 1)
        # From rest at 1 m/s² the base covers at most a·t²/2 = 0.02 m in the first 0.2 s.
        assert first < 0.5 * 1.0 * 0.2**2 + 0.003
    finally:
        env.close()


@pytest.mark.parametrize("motion", ["kinematic", "wheels"])
def test_commands_beyond_limits_are_clipped(world_file, motion):
    env = _env(world_file("laser"), motion=motion)
    cfg = env.config
    try:
        env.reset(options={"start": (-5.0, 0.0), "yaw": 0.0, "goal": GOAL_FAR})
        *_, info = env.step([3.0, 10.0])
        assert info["velocity"] == (cfg.v_max, cfg.w_max)
        *_, info = env.step(np.array([-1.0, -10.0], dtype=np.float32))
        assert info["velocity"] == (cfg.v_min, -cfg.w_max)
        if motion == "kinematic":
            env.reset(options={"start": (-5.0, 0.0), "yaw": 0.0, "goal": GOAL_FAR})
            length, turn = _run(env, 3.0, -10.0, 3)
            assert length == pytest.approx(cfg.v_max * 0.6, rel=0.01)
            assert turn == pytest.approx(-cfg.w_max * 0.6, rel=1e-6)
        with pytest.raises(ValueError, match="finite"):
            env.step([float("nan"), 0.0])
    finally:
        env.close()


@pytest.mark.parametrize("motion", ["kinematic", "wheels"])
def test_collision_is_contact_with_an_obstacle(world_file, motion):
    env = _env(world_file("laser"), motion=motion)
    try:
        # 0.1 m of free space between the base's edge and the box face.
        start = (FACE_X - BASE_RADIUS - 0.1, 0.0)
        env.reset(options={"start": start, "yaw": 0.0, "goal": GOAL_FAR})
        _, r, terminated, _, info = env.step([0.05, 0.0])  # 1 cm closer: no contact
        assert info["event"] is None and not terminated
        for _ in range(20):
            _, r, terminated, truncated, info = env.step([0.3, 0.0])
            if terminated:
                break
        assert info["event"] == "crash" and r == -5.0
        # It crashed at the face, not before: the base edge is at the box within 2 cm.
        assert info["pose"][0] + BASE_RADIUS == pytest.approx(
            FACE_X, abs=0.02 if motion == "wheels" else 0.061
        )
    finally:
        env.close()


def test_kinematic_collision_threshold_is_the_base_radius(world_file):
    env = _env(world_file("laser"), motion="kinematic")
    try:
        env.reset(
            options={"start": (FACE_X - BASE_RADIUS - 0.015, 0.0), "yaw": 0.0, "goal": GOAL_FAR}
        )
        *_, info = env.step([0.05, 0.0])  # edge 5 mm from the face
        assert info["event"] is None
        env.reset(
            options={"start": (FACE_X - BASE_RADIUS - 0.005, 0.0), "yaw": 0.0, "goal": GOAL_FAR}
        )
        *_, info = env.step([0.05, 0.0])  # edge 5 mm into the face
        assert info["event"] == "crash"
        with pytest.raises(ValueError, match="collides"):
            env.reset(options={"start": (FACE_X - 0.1, 0.0), "goal": GOAL_FAR})
    finally:
        env.close()


@pytest.mark.parametrize("motion", ["kinematic", "wheels"])
def test_a_crash_margin_ends_the_episode_that_far_from_the_face(world_file, motion):
    # The actors' env (training_env, sim.train_crash_margin) crashes 8 cm short of the face;
    # the plain env of the same config (what evaluations build) drives on to contact.
    cfg = SimConfig(world=world_file("laser"), motion=motion, train_crash_margin=0.08)
    gap = 0.2  # between the base's edge and the face at the start
    edges = {}
    for name, env in (("training", training_env(cfg)), ("plain", TurtlebotEnv(config=cfg))):
        try:
            env.reset(
                options={"start": (FACE_X - BASE_RADIUS - gap, 0.0), "yaw": 0.0, "goal": GOAL_FAR}
            )
            for _ in range(40):
                _, r, terminated, _, info = env.step([0.1, 0.0])  # 2 cm a step
                if terminated:
                    break
            assert info["event"] == "crash" and r == -5.0, name
            edges[name] = FACE_X - (info["pose"][0] + BASE_RADIUS)  # gap left at the crash
        finally:
            env.close()
    assert edges["training"] == pytest.approx(0.08, abs=0.025)
    assert edges["plain"] == pytest.approx(0.0, abs=0.025)


@pytest.mark.parametrize("motion", ["kinematic", "wheels"])
def test_a_margin_per_speed_keeps_a_fast_robot_farther_from_the_face(world_file, motion):
    # 0.3 s x the forward speed: 15 cm at 0.5 m/s, 3 cm at 0.1 m/s (plus no fixed margin).
    cfg = SimConfig(world=world_file("laser"), motion=motion, train_margin_per_speed=0.3)
    gaps = {}
    for v in (0.5, 0.1):
        env = training_env(cfg)
        try:
            env.reset(
                options={"start": (FACE_X - BASE_RADIUS - 0.6, 0.0), "yaw": 0.0, "goal": GOAL_FAR}
            )
            for _ in range(100):
                *_, terminated, _, info = env.step([v, 0.0])
                if terminated:
                    break
            assert info["event"] == "crash", v
            gaps[v] = FACE_X - (info["pose"][0] + BASE_RADIUS)
        finally:
            env.close()
    assert 0.15 - 0.1 - 0.03 <= gaps[0.5] <= 0.15 + 0.03  # one 10 cm step of granularity
    assert gaps[0.1] == pytest.approx(0.03, abs=0.025)


def test_actors_train_with_the_margin_of_their_config():
    from sguide.common.config import load_config
    from sguide.services.sources import SimSource

    for overrides, margin in (([], 0.0), (["sim.world=random"], 0.05)):  # RANDOM_WORLD_DEFAULTS
        source = SimSource(load_config(None, overrides))
        try:
            assert source.env.crash_margin.base == margin
        finally:
            source.close()


def test_a_crash_margin_out_of_range_is_refused(world_file):
    with pytest.raises(ValueError, match="crash_margin"):
        TurtlebotEnv(
            world=world_file("laser"), config=SimConfig(train_crash_margin=-0.1), training=True
        )
    from sguide.common.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="train_crash_margin"):
        load_config(None, ["sim.train_crash_margin=1.5"])


def test_envs_in_one_process_do_not_interfere(world_file):
    path = world_file("laser")
    a, b = _env(path), _env(path)
    try:
        assert a.client != b.client
        a.reset(options={"start": (-5.0, 0.0), "yaw": 0.0, "goal": GOAL_FAR})
        b.reset(options={"start": (0.0, 0.0), "yaw": 0.0, "goal": GOAL_FAR})
        for _ in range(5):
            a.step([0.5, 0.0])
        *_, info = b.step([0.05, 0.0])
        assert info["pose"][0] == pytest.approx(0.01)
        assert info["ranges"][20] == pytest.approx(
            (FACE_X - 0.01) / math.cos(b.layout.beam_angles()[20]), abs=0.01
        )
    finally:
        a.close()
        b.close()
    assert p.getConnectionInfo(physicsClientId=a.client)["isConnected"] == 0


POST = """\
name = "one_post"
[arena]
size = [20.0, 20.0]
[[boxes]]
center = [3.0, 0.0]
size = [0.1, 0.1]
[start]
pose = [0.0, 0.0]
[goals]
exclude_center = 0.0
clearance = 0.25
[sensor]
kind = "laser"
"""


def test_sector_laser_sees_a_post_between_two_beams(tmp_path):
    """A 10 cm post 3 m dead ahead sits between beams 19 and 20 (at -3.08 and +3.08 degrees:
    40 beams over 240 degrees have none at 0). One ray per beam misses it; with several rays
    per sector the two beams whose sectors hold it read its near face, as the robot path's
    nearest-return-per-sector rule reads a real scan."""
    path = tmp_path / "post.toml"
    path.write_text(POST)
    readings = {}
    for rays in (1, 6):
        env = _env(str(path), laser_rays=rays)
        try:
            _, info = env.reset(options={"yaw": 0.0, "goal": GOAL_FAR})
            readings[rays] = info["ranges"].copy()
        finally:
            env.close()
    np.testing.assert_allclose(readings[1], 5.6)  # invisible to one ray per beam
    seen = readings[6]
    # The rays nearest ahead are at +-0.51 degrees (half of 6.15 / 6): the face at 2.95 m.
    near = 2.95 / math.cos(math.radians(240 / 39 / 12))
    assert seen[19] == pytest.approx(near, abs=0.01) and seen[20] == pytest.approx(near, abs=0.01)
    others = np.delete(seen, [19, 20])
    np.testing.assert_allclose(others, 5.6)


def test_every_box_of_a_dense_world_blocks_the_robot_and_the_laser(tmp_path):
    """pybullet keeps at most 127 links per multibody and drops the rest silently: a field
    of 300 boxes must still be 300 obstacles, to the collision check and to the laser."""
    from sguide.common.sim.world import Box, World

    boxes = tuple(Box(center=(-9.0 + 0.6 * (i % 30), -9.0 + 0.6 * (i // 30)), size=(0.1, 0.1))
                  for i in range(300))  # fmt: skip
    world = World("many", "<test>", (20.0, 20.0), boxes, (0.3, 9.5), None, 0.0, 0.25, "laser")
    env = TurtlebotEnv(world=world, config=SimConfig(realism="off"))
    try:
        last = boxes[-1].center  # the 300th box, far beyond the 127th link
        with pytest.raises(ValueError, match="collides"):
            env.reset(options={"start": (last[0] + 0.2, last[1]), "goal": GOAL_FAR})
        _, info = env.reset(options={"start": (last[0] + 0.5, last[1]), "yaw": math.pi})
        ahead = info["ranges"][19:21]  # the two beams either side of straight back at it
        np.testing.assert_allclose(ahead, 0.45, atol=0.01)
    finally:
        env.close()


def test_the_laser_casts_what_pybullet_sees_in_the_same_scene():
    """The scan plane's geometry (common/sim/raycast.py) against pybullet's own ray test
    in the scene built from the same world, over random poses in generated rooms and fields:
    each ray agrees to 2 mm, but for one that grazes a box corner (pybullet rounds corners
    by its collision margin, ~1 cm), which the test finds and names."""
    from sguide.common.sim.occupancy import occupancy
    from sguide.common.sim.raycast import cast, world_segments
    from sguide.common.sim.scene import build_scene
    from sguide.common.sim.worldgen import GenParams, generate_world

    agree = grazes = 0
    for seed, kind in ((0, "field"), (1, "rooms"), (2, "field-rooms"), (3, "boxes")):
        w = generate_world(seed, GenParams(kinds=(kind,))).world
        env = TurtlebotEnv(world=w, config=SimConfig(realism="off", laser_rays=6))
        client = p.connect(p.DIRECT)
        try:
            build_scene(client, w)  # the same world, a client of its own
            rays = env.layout.sector_ray_angles(env.config.laser_rays)
            z = env.config.laser_height
            seg = world_segments(w, z)
            corners = np.array([c for b in w.boxes for c in b.corners()])
            grid = occupancy(w)
            free = np.argwhere(grid.distance > 0.25)
            rng = np.random.default_rng(seed)
            ours = np.empty(len(rays))
            for _ in range(15):
                r, c = free[rng.integers(len(free))]
                x, y, yaw = grid.xs[c], grid.ys[r], rng.uniform(-math.pi, math.pi)
                ends = np.stack([x + 5.6 * np.cos(yaw + rays), y + 5.6 * np.sin(yaw + rays)], 1)
                starts = np.tile([x, y, z], (len(rays), 1))
                hits = p.rayTestBatch(
                    starts, np.column_stack([ends, np.full(len(rays), z)]),
                    physicsClientId=client,
                )  # fmt: skip
                theirs = np.array([h[2] for h in hits])
                cast(seg, x, y, yaw + rays[0], rays[1] - rays[0], 5.6, ours)
                for k in np.nonzero(np.abs(theirs - ours) * 5.6 > 0.002)[0]:
                    # A graze: one of the two hit points lies within 2 cm of a box corner.
                    t = min(theirs[k], ours[k]) * 5.6
                    point = (x + t * math.cos(yaw + rays[k]), y + t * math.sin(yaw + rays[k]))
                    assert np.hypot(*(corners - point).T).min() < 0.02, (kind, k)
                    grazes += 1
                agree += int(np.sum(np.abs(theirs - ours) * 5.6 <= 0.002))
        finally:
            p.disconnect(client)
            env.close()
    assert agree > 240 * 15 * 4 * 0.99 and grazes < agree / 100
