"""A real robot as it is built: the laser's mount (common/mount.py, tf_static through
services/robot/frames.py), the depth camera's intrinsics (services/robot/depth.py), the
liveliness tokens rmw_zenoh's parser accepts, and the safety rules that let the policy
drive in clutter (services/robot/source.py). Real pybullet scans, real Zenoh sessions on
127.0.0.1, real CDR; where a test needs a robot that misbehaves on cue, the test is the
robot."""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest
import zenoh
from helpers import wait_until
from rmw_zenoh_grammar import TokenRefused, parse_token
from test_robot_e2e import router  # noqa: F401  (the fixture)

from sguide.common.config import Config
from sguide.common.mount import LaserMount, quaternion_matrix
from sguide.common.obs import ObsLayout
from sguide.common.sim.scene import build_scene
from sguide.common.sim.sensors import DepthCamera, Laser, rep117_scan
from sguide.common.sim.world import ROBOT_RADIUS, load_world
from sguide.common.transport import bus, keys
from sguide.common.transport import ros2 as r
from sguide.services.robot.depth import CameraTooNarrow, CameraView, depth_frame
from sguide.services.robot.frames import MountResolver, StaticTransforms
from sguide.services.robot.link import LinkConfig, RosLink
from sguide.services.robot.observe import resample_scan, scan_frame
from sguide.services.robot.source import Ros2Source, StopRequested

LAYOUT = ObsLayout(kind="laser", stack=1)  # the policy's 40 beams over 240 degrees
BACKWARDS = LaserMount(0.10, 0.0, math.pi)  # an RPLidar turned round, 10 cm ahead
HANGING = LaserMount(0.10, -0.03, math.pi, upside_down=True)
LOG = logging.getLogger("test-mount")


def q_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


# ----------------------------------------------------------------------------- the mount


def test_a_mount_parses_round_trips_its_quaternion_and_mirrors_upside_down():
    assert LaserMount.parse("0.1 0 3.14159") == LaserMount(0.1, 0.0, 3.14159)
    assert LaserMount.parse("0.1,-0.02,1.5,3.14159", ",").upside_down
    for bad, problem in (("0.1 0", "3 or 4 numbers"), ("a b c", "numbers"), ("0 0 0 1.0", "roll")):
        with pytest.raises(ValueError, match=problem):
            LaserMount.parse(bad)
    for mount in (BACKWARDS, HANGING, LaserMount(-0.05, 0.04, 0.7)):
        t, q = mount.as_pose()
        back = LaserMount.from_pose(t, quaternion_matrix(q))
        assert back.upside_down == mount.upside_down
        assert (back.x, back.y) == pytest.approx((mount.x, mount.y))
        assert math.remainder(back.yaw - mount.yaw, 2 * math.pi) == pytest.approx(0, abs=1e-9)
    # A reading 1 m along the laser's own x axis, 0.5 rad to its left:
    bearing, dist = BACKWARDS.rebase(np.array([0.0, 0.5]), np.array([1.0, np.inf]))
    assert dist[0] == pytest.approx(0.9) and abs(bearing[0]) == pytest.approx(math.pi)
    assert np.isposinf(dist[1]) and bearing[1] == pytest.approx(math.pi + 0.5)
    # Upside down, the laser's left is the base's right: the scan is mirrored.
    bearing, _ = LaserMount(0, 0, 0, upside_down=True).rebase(np.array([0.5]), np.array([1.0]))
    assert bearing[0] == pytest.approx(-0.5)
    tilted = quaternion_matrix((math.sin(0.1), 0.0, 0.0, math.cos(0.1)))  # 11.5 deg of roll
    with pytest.raises(ValueError, match="tilted 11.5°"):
        LaserMount.from_pose((0, 0, 0), tilted)


@pytest.fixture(scope="module")
def stage_scene():
    import pybullet as p

    from sguide.common.sim.world import WORLDS_DIR

    client = p.connect(p.DIRECT)
    scene = build_scene(client, load_world(WORLDS_DIR / "cluttered.toml"))
    yield client, scene
    p.disconnect(physicsClientId=client)


@pytest.mark.parametrize("mount", [BACKWARDS, HANGING], ids=["backwards", "upside-down"])
def test_a_mounted_lasers_scan_becomes_what_a_centred_laser_shows_the_policy(mount):
    """The same place in a cluttered world scanned by a 360-beam laser at the base's centre
    and by one on `mount`: through the actor's resampling (the mount applied) the policy's
    40 beams agree; read as if centred (the old actor) they do not."""
    from sguide.common.sim.world import WORLDS_DIR

    world = load_world(WORLDS_DIR / "cluttered.toml")
    scanner = ObsLayout(kind="laser", stack=1, beams=360, fov_deg=359.0, max_range=5.6)
    poses = [(-1.9, -2.2, 0.3), (0.6, 2.4, -2.0), (2.3, -0.4, 1.2)]

    def scan_of(laser: Laser, x: float, y: float, yaw: float) -> r.Scan:
        ranges = rep117_scan(laser.fractions((x, y, yaw)), 5.6)
        half = math.radians(359.0) / 2
        return r.Scan(0.0, -half, 2 * half / 359, 0.05, 5.6, ranges)

    centred = Laser(world, scanner, 0.2)
    mounted = Laser(world, scanner, 0.2, mount=mount)
    right, naive = [], []
    for pose in poses:
        want = LAYOUT.laser_ranges(
            scan_frame(resample_scan(scan_of(centred, *pose), LAYOUT), LAYOUT)
        )
        got_scan = scan_of(mounted, *pose)
        got = LAYOUT.laser_ranges(scan_frame(resample_scan(got_scan, LAYOUT, mount), LAYOUT))
        old = LAYOUT.laser_ranges(scan_frame(resample_scan(got_scan, LAYOUT), LAYOUT))
        right.append(np.abs(got - want))
        naive.append(np.abs(old - want))
    right, naive = np.concatenate(right), np.concatenate(naive)
    # 1-degree beams 10 cm off centre see round corners a little differently: most beams agree
    # to a few centimetres; without the mount the room is turned round.
    assert np.median(right) < 0.02 and np.mean(right < 0.1) > 0.85, np.round(right, 3)
    assert np.median(naive) > 0.3, np.round(naive, 3)


def test_a_sector_the_offset_hides_is_interpolated_as_the_sim_does_an_invalid_beam():
    """A laser 0.3 m to the left of the centre, facing forward, 90 degrees of view: seen from
    the centre, a wall 0.2 m ahead of the laser fills the beams in front; the beams whose
    sector its rays cross but no reading lands in are interpolated, not an obstacle at
    range_min; sectors outside its view are (an uncovered sector)."""
    mount = LaserMount(0.0, 0.3, 0.0)
    angles = np.linspace(-math.pi / 4, math.pi / 4, 91)
    ranges = 0.2 / np.cos(angles)  # a wall 0.2 m ahead of the laser
    scan = r.Scan(0.0, angles[0], angles[1] - angles[0], 0.05, 5.6, ranges)
    res = resample_scan(scan, LAYOUT, mount)
    bearing, dist = mount.rebase(angles, ranges)
    landed = set(LAYOUT.beam_sectors(bearing).tolist())
    crossed = set(LAYOUT.beam_sectors(mount.ray_angles(angles)).tolist())
    hidden = sorted(crossed - landed)
    assert hidden, "the geometry should hide some sectors"
    assert np.isnan(res.ranges[hidden]).all()  # left to scan_fractions' interpolation
    uncovered = [i for i in range(LAYOUT.beams) if i not in landed | crossed]
    assert (res.ranges[uncovered] == 0.05).all()
    frame = scan_frame(res, LAYOUT)
    assert np.isfinite(frame).all()


# ----------------------------------------------------------------------------- tf_static


def tf(parent: str, child: str, xyz=(0.0, 0.0, 0.0), q=(0.0, 0.0, 0.0, 1.0)) -> r.Transform:
    return r.Transform(parent, child, xyz, q)


def message(*transforms: r.Transform) -> r.Transforms:
    return r.decode_transforms(r.encode_transforms(0.0, list(transforms)))


def test_a_chain_of_static_transforms_gives_the_lasers_mount_in_the_base():
    tree = StaticTransforms()
    assert tree.take(message(tf("base_footprint", "base_link", (0, 0, 0.01)))) == []
    tree.take(message(tf("base_link", "plate", (0.05, 0.0, 0.3), q_yaw(math.pi / 2))))
    tree.take(message(tf("plate", "laser", (0.05, 0.0, 0.02), q_yaw(math.pi / 2))))
    found = tree.lookup("laser")
    # plate at (0.05, 0) turned 90 deg; the laser 0.05 m along the plate's x = base's y.
    assert found.chain == ("base_link", "plate", "laser")
    m = found.mount
    assert (m.x, m.y) == pytest.approx((0.05, 0.05)) and not m.upside_down
    assert abs(math.remainder(m.yaw - math.pi, 2 * math.pi)) < 1e-9
    assert tree.lookup("base_link").mount == LaserMount()  # a scan already in the base frame
    assert tree.lookup("elsewhere").missing


@pytest.mark.parametrize(
    ("bad", "problem"),
    [
        (tf("base_link", "laser", (math.nan, 0, 0)), "non-finite"),
        (tf("base_link", "laser", q=(0.0, 0.0, 0.5, 0.5)), "not a unit quaternion"),
        (tf("laser_mount", "laser"), "ends at 'laser_mount', not at base_link"),
        (tf("base_link", "laser", q=(math.sin(0.2), 0, 0, math.cos(0.2))), "tilted"),
    ],
    ids=["nan", "non-unit", "no-base", "tilted"],
)
def test_an_unusable_transform_leaves_no_mount_and_says_which_frame(bad, problem, caplog):
    resolver = MountResolver(None, wait_s=0.0, log=LOG)
    assert resolver.scan_refusal("laser") is None
    problems = resolver.take(message(bad))
    assert resolver.mount is None and problem in resolver.problem, resolver.problem
    assert "'laser'" in resolver.problem or "'laser_mount'" in resolver.problem
    if problem in ("non-finite", "not a unit quaternion"):
        assert len(problems) == 1 and "'laser'" in problems[0]  # dropped, to be counted
        # A usable transform afterwards: the robot may drive.
        resolver.take(message(tf("base_link", "laser", (0.1, 0, 0.2), q_yaw(math.pi))))
        assert resolver.mount is not None and resolver.mount.x == pytest.approx(0.1)
    if problem.startswith("ends"):  # the missing link arrives
        resolver.take(message(tf("base_footprint", "laser_mount", (-0.05, 0, 0.3))))
        assert resolver.mount == LaserMount(-0.05, 0.0, 0.0)


def test_two_different_transforms_for_one_frame_stop_the_robot_the_same_one_twice_does_not():
    resolver = MountResolver(None, wait_s=0.0, log=LOG)
    resolver.scan_refusal("laser")
    good = tf("base_link", "laser", (0.1, 0, 0.2), q_yaw(math.pi))
    assert resolver.take(message(good)) == [] and resolver.mount is not None
    assert resolver.take(message(good)) == [] and resolver.mount is not None  # re-published
    other = tf("base_link", "laser", (0.1, 0, 0.2), q_yaw(0.0))
    problems = resolver.take(message(other))
    assert len(problems) == 1 and "two different transforms for frame 'laser'" in problems[0]
    assert resolver.mount is None and "two different transforms" in resolver.problem


def test_without_a_transform_one_warning_then_the_identity_the_config_overrides(caplog):
    caplog.set_level(logging.INFO, logger=LOG.name)
    resolver = MountResolver(None, wait_s=0.2, log=LOG)
    resolver.scan_refusal("laser")
    assert resolver.mount is None and "waiting for tf_static" in resolver.problem
    time.sleep(0.25)
    for _ in range(5):
        resolver.update()
    assert resolver.mount == LaserMount()
    warnings = [rec for rec in caplog.records if "no transform for the scan's frame" in rec.message]
    assert len(warnings) == 1 and "'laser'" in warnings[0].message
    # A transform that comes later is taken (and said).
    resolver.take(message(tf("base_footprint", "laser", (0.1, 0, 0), q_yaw(math.pi))))
    assert resolver.mount.x == pytest.approx(0.1)
    assert any("laser mount from tf_static (base_footprint -> laser)" in rec.message
               for rec in caplog.records)  # fmt: skip
    # The config's mount wins over tf_static.
    fixed = MountResolver(LaserMount.parse("0 0 1.0"), wait_s=5.0, log=LOG)
    fixed.scan_refusal("laser")
    fixed.take(message(tf("base_link", "laser", (0.1, 0, 0), q_yaw(math.pi))))
    assert fixed.mount == LaserMount(0.0, 0.0, 1.0)
    # A scan whose frame changes mid-run is refused, named.
    assert "changed mid-run" in resolver.scan_refusal("laser2")
    assert resolver.scan_refusal("laser") is None


# ----------------------------------------------------------------------------- the camera


def test_a_wider_camera_cropped_through_its_intrinsics_is_the_sims_own_camera(stage_scene):
    """The policy's camera (58 degrees, 80x60) and a wider one (70 degrees, 160x120) at the
    same pose in a cluttered world: the wider image, cropped and resampled through its
    camera_info, is the policy's frame; resized without its intrinsics it is not."""
    client, _scene = stage_scene
    policy = ObsLayout("depth", 1, fov_deg=58.0, max_range=5.0, height=60, width=80)
    wide = ObsLayout("depth", 1, fov_deg=70.0, max_range=5.0, height=120, width=160)
    cam_policy = DepthCamera(client, policy, 0.3, 0.05)
    cam_wide = DepthCamera(client, wide, 0.3, 0.05)
    f = 80 / math.tan(math.radians(35))
    info = r.decode_camera_info(r.encode_camera_info(0.0, "camera", 160, 120, f, f, 79.5, 59.5))
    view = CameraView.of(info, policy)
    agree, naive = [], []
    for x, y, yaw in [(-1.9, -2.2, 0.3), (0.6, 2.4, -2.0), (2.3, -0.4, 1.2)]:
        want = cam_policy.frame(x, y, yaw)
        image = cam_wide.frame(x, y, yaw).reshape(120, 160).astype(np.float64) * 5.0
        got = depth_frame(r.DepthImage(0.0, image), policy, view)
        old = depth_frame(r.DepthImage(0.0, image), policy)
        agree.append(np.abs(got - want) < 0.02)
        naive.append(np.abs(old - want) < 0.02)
    assert np.mean(agree) > 0.95, np.mean(agree)
    assert np.mean(naive) < 0.8, np.mean(naive)
    assert "cropped to the policy's 58.0° x 45.1°" in view.describe(policy)


def test_a_narrower_camera_is_refused_naming_both_fields_of_view_and_zero_focal_length():
    policy = ObsLayout("depth", 1, fov_deg=58.0, max_range=5.0, height=60, width=80)
    f = 320 / math.tan(math.radians(25))  # 50 degrees wide
    info = r.decode_camera_info(r.encode_camera_info(0.0, "cam", 640, 480, f, f, 319.5, 239.5))
    with pytest.raises(
        CameraTooNarrow, match=r"sees 50.0° x 38.6°, narrower than the policy's 58.0° x 45.1°"
    ):
        CameraView.of(info, policy)
    with pytest.raises(
        r.RosDecodeError, match="camera_info of frame 'cam_link': focal length fx 0"
    ):
        r.decode_camera_info(r.encode_camera_info(0.0, "cam_link", 640, 480, 0.0, 0.0, 320, 240))


# ----------------------------------------------------------------------------- tokens


def test_every_token_the_actor_and_robot_sim_declare_parses_under_rmw_zenohs_grammar(router):  # noqa: F811
    """The liveliness tokens of a real actor source and a real robot-sim (rmw-zenoh keys),
    read back from the router and parsed as rmw_zenoh's Entity::make does: every one is
    accepted, with the QoS the robot's own nodes use; the old QoS text was refused."""
    from sguide.services.robot.sim import RobotSim, build_parser

    _endpoint, session = router
    cfg = Config()
    cfg.actor.ros_keys = "rmw-zenoh"
    cfg.actor.ros_bumper_topic = keys.ROS_BUMPER
    source = Ros2Source(cfg, session)
    args = build_parser().parse_args(["--keys", "rmw-zenoh", "--goals", "0"])
    sim = RobotSim(args, session, LOG)
    try:
        tokens = bus.alive_keys(session, "@ros2_lv/0/**")
        entities = [parse_token(t) for t in tokens]
    finally:
        sim.close()
        source.close()
    by = {(e.node, e.kind, e.topic): e for e in entities}
    assert ("sguide_actor", "NN", None) in by and ("robot_sim", "NN", None) in by
    actor_subs = {e.topic for e in entities if e.node == "sguide_actor" and e.kind == "MS"}
    assert {"/scan", "/odom", "/goal_pose", "/tf_static", "/events/bumper"} <= actor_subs
    sensor = by[("sguide_actor", "MS", "/scan")].qos
    assert (sensor["reliability"], sensor["durability"], sensor["depth"]) == (
        "best_effort", "volatile", 5,
    )  # fmt: skip
    default = by[("sguide_actor", "MP", "/cmd_vel")].qos
    assert (default["reliability"], default["durability"], default["depth"]) == (
        "reliable", "volatile", 10,
    )  # fmt: skip
    static = by[("robot_sim", "MP", "/tf_static")].qos
    assert (static["reliability"], static["durability"]) == ("reliable", "transient_local")
    for e in entities:
        if e.kind != "NN":
            assert e.type_hash.startswith("RIHS01_") and "::msg::dds_::" in e.type_name, e
    scan_token = next(t for t in tokens if "/MS/%/%/sguide_actor/%scan/" in t)
    old = scan_token.rsplit("/", 1)[0] + "/2::,5:,:,,"  # what the actor declared before
    with pytest.raises(TokenRefused, match="invalid qos keyexpr"):
        parse_token(old)


# ----------------------------------------------------------------------------- safety


class ClutterRobot:
    """The test as a robot: a scan (frame `frame`, 360 beams, `ranges`), odom at 25 Hz, a
    goal 3 m ahead once a second (`goal_on`), tf_static with the laser's transform, bumper
    events on request, and every cmd_vel recorded."""

    def __init__(self, session: zenoh.Session) -> None:
        self.link = RosLink(session, LinkConfig("bridge", "", 0, "test_robot"), LOG)
        self.pubs = {
            t: self.link.publisher(t, m)
            for t, m in ((keys.ROS_SCAN, r.LASER_SCAN), (keys.ROS_ODOM, r.ODOMETRY),
                         (keys.ROS_GOAL_POSE, r.POSE_STAMPED), (keys.ROS_TF_STATIC, r.TF_MESSAGE),
                         (keys.ROS_BUMPER, r.BUMPER_EVENT))
        }  # fmt: skip
        self.cmd = bus.Inbox.subscribe(session, keys.ROS_CMD_VEL, capacity=4096)
        self.ranges = np.full(360, 3.0)
        self.frame = "laser"
        self.goal_on = True
        self.commands: list[tuple[float, float, float]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def transforms(self, *transforms: r.Transform) -> None:
        self.pubs[keys.ROS_TF_STATIC].put(r.encode_transforms(time.time(), list(transforms)))

    def bump(self, pressed: bool) -> None:
        self.pubs[keys.ROS_BUMPER].put(r.encode_bumper(1, pressed))

    def _run(self) -> None:
        tick = 0
        while not self._stop.wait(0.04):
            now, tick = time.time(), tick + 1
            self.pubs[keys.ROS_ODOM].put(r.encode_odometry(now, 0.0, 0.0, 0.0, 0.0, 0.0))
            if tick % 2 == 0:
                inc = 2 * math.pi / 360
                scan = r.encode_scan(now, self.frame, -math.pi, inc, 0.1, 5.6, self.ranges)
                self.pubs[keys.ROS_SCAN].put(scan)
            if tick % 25 == 1 and self.goal_on:
                self.pubs[keys.ROS_GOAL_POSE].put(r.encode_pose_stamped(now, "odom", 3.0, 0.0))
            for _key, payload in self.cmd.drain():
                t = r.decode_twist(payload)
                self.commands.append((time.monotonic(), t.v, t.w))

    def since(self, t0: float) -> list[tuple[float, float, float]]:
        return [c for c in list(self.commands) if c[0] >= t0]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.cmd.close()
        for pub in self.pubs.values():
            pub.close()
        self.link.close()


@pytest.fixture
def clutter_robot(router):  # noqa: F811
    robot = ClutterRobot(router[1])
    try:
        yield robot
    finally:
        robot.close()


def source_for(session, **actor) -> Ros2Source:
    cfg = Config()
    cfg.actor.ros_watchdog_s = 1.5
    cfg.actor.ros_frames_wait_s = 0.5
    for k, v in actor.items():
        setattr(cfg.actor, k, v)
    return Ros2Source(cfg, session, logger=LOG)


def test_nearness_caps_speed_then_turns_in_place_and_ends_nothing(router, clutter_robot):  # noqa: F811
    """A box 0.30 m ahead of the centre (0.10 m from the base's front): speed capped; 0.21 m
    ahead: blocked, the robot turns in place (never a zero command, never an episode end);
    the front is the robot's, with the laser mounted backwards 10 cm ahead."""
    robot = clutter_robot
    robot.transforms(tf("base_link", "laser", (0.1, 0.0, 0.2), q_yaw(math.pi)))
    source = source_for(router[1])
    try:
        source.reset()
        assert source.inputs.mount.yaw == pytest.approx(math.pi)
        laser_angles = -math.pi + 2 * math.pi * np.arange(360) / 360

        def box_ahead(distance: float) -> np.ndarray:
            # a wall across the base's front at `distance` from its centre, seen from the
            # laser at x = 0.1 facing backwards (its angle pi points forward)
            ahead = np.abs(np.remainder(laser_angles, 2 * math.pi) - math.pi) < math.radians(40)
            d = (distance - 0.1) / np.maximum(np.cos(laser_angles - math.pi), 1e-3)
            return np.where(ahead, d, 3.0)

        robot.ranges = box_ahead(0.30)
        time.sleep(0.3)
        full = np.array([0.5, 0.0], dtype=np.float32)
        for _ in range(5):
            _obs, _rew, terminated, truncated, info = source.step(full)
            assert not (terminated or truncated)
        v, w = source.safe_command(full)
        free = 0.30 - (ROBOT_RADIUS + 0.02)  # the wall to the corridor's front edge
        assert 0.0 < v < 0.5 and v == pytest.approx((free - 0.05) / 0.4, abs=0.03)
        robot.ranges = box_ahead(0.21)
        # Step until the source holds a scan of the nearer wall (a loaded machine may take
        # more than a step to deliver it): every command after that comes from it.
        blocked = 0.21 - (ROBOT_RADIUS + 0.02) + 0.01
        deadline = time.monotonic() + 10
        while source.free_ahead() > blocked and time.monotonic() < deadline:
            source.step(full)
        assert source.free_ahead() <= blocked, source.free_ahead()
        source.step(full)  # the last loop step's command came from the scan before it

        def turning(c: tuple[float, float, float]) -> bool:
            return c[1] == 0.0 and abs(c[2]) >= 0.5 * math.pi / 3 - 1e-6

        # Commands land in order: once this step's (a turn) has, the one before it has too.
        wait_until("the turn command", lambda: robot.commands and turning(robot.commands[-1]), 10)
        t0 = time.monotonic()
        for _ in range(10):
            _obs, _rew, terminated, truncated, _info = source.step(full)
            assert not (terminated or truncated)  # nearness ends nothing
        time.sleep(0.2)
        cmds = robot.since(t0)
        assert cmds and all(turning(c) for c in cmds)
        assert len({math.copysign(1, w) for _, _, w in cmds}) == 1  # one way, kept
        assert source.stats()["stalled_steps"] == 0 and source.estops >= 10
    finally:
        source.close()


def test_a_bumper_press_ends_the_episode_and_the_same_goal_again_starts_the_next(
    router,  # noqa: F811
    clutter_robot,
):
    robot = clutter_robot
    source = source_for(router[1], ros_bumper_topic=keys.ROS_BUMPER)
    try:
        source.reset()  # no tf_static for "laser": the centre after 0.5 s, with a warning
        assert source.inputs.mount == LaserMount()
        robot.bump(True)
        wait_until(
            "the press", lambda: source.inputs.bumper_pressed, 10, refresh=source.inputs.pump
        )
        _obs, reward, terminated, _truncated, info = source.step(np.array([0.3, 0.0]))
        assert terminated and info["event"] == "crash" and reward < 0
        robot.bump(False)
        # The same goal (3, 0), re-published once a second: after the end it starts a new one.
        obs, info = source.reset()
        assert info["goal"] == (3.0, 0.0)
        _obs, _r, terminated, truncated, info = source.step(np.array([0.3, 0.0]))
        assert not (terminated or truncated)
        assert source.episode_counts() == {"episodes": 1, "reached": 0}
        assert source.stats()["contacts"] == 1 and source.inputs.bumper_presses == 1
    finally:
        source.close()


def test_bad_transforms_keep_the_robot_stopped_a_frame_change_stops_it(router, clutter_robot):  # noqa: F811
    """NaN and non-unit quaternions on tf_static: dropped, counted, logged naming the frame;
    the robot does not move until a usable transform arrives. A scan in another frame
    mid-run: the robot stops and the actor says why."""
    robot = clutter_robot
    robot.transforms(tf("base_link", "laser", (math.nan, 0.0, 0.2)),
                     tf("base_link", "camera", q=(0.0, 0.0, 0.0, 2.0)))  # fmt: skip
    source = source_for(router[1])
    try:
        wait_until("the two bad transforms counted", lambda: source.inputs.tf_sub.dropped >= 2, 20,
                   refresh=source.inputs.pump)  # fmt: skip
        time.sleep(1.0)  # past ros_frames_wait_s: a refused transform is not a missing one
        source.inputs.pump()
        assert not source.inputs.fresh() and source.inputs.mount is None
        assert any("no usable laser mount" in m and "'laser'" in m for m in source.inputs.missing())
        assert (
            "camera" in source.inputs.tf_sub.last_error
            or "laser" in source.inputs.tf_sub.last_error
        )
        assert source.stats()["ros_rejected.tf_static"] >= 2
        robot.transforms(tf("base_link", "laser", (0.1, 0.0, 0.2), q_yaw(math.pi)))
        source.reset()  # now it has a mount: an episode starts
        assert source.inputs.mount.x == pytest.approx(0.1)
        source.step(np.array([0.3, 0.0]))
        robot.frame = "laser_2"
        t0 = time.monotonic()
        wait_until("the refused scans", lambda: source.inputs.scan_sub.dropped >= 3, 20,
                   refresh=source.inputs.pump)  # fmt: skip
        assert any("changed mid-run" in m for m in source.inputs.missing())
        stopper = threading.Thread(target=lambda: (time.sleep(3.0), source.stop.set()))
        stopper.start()
        with pytest.raises(StopRequested):  # halted by the watchdog until told to stop
            source.step(np.array([0.3, 0.0]))
        stopper.join()
        time.sleep(0.2)
        cmds = robot.since(t0)
        assert cmds and cmds[-1][1:] == (0.0, 0.0), cmds[-3:]
    finally:
        source.close()


# ----------------------------------------------------------------------------- late joiners


@pytest.mark.parametrize("key_format", ["bridge", "rmw-zenoh"])
def test_tf_static_published_before_the_actor_subscribes_reaches_it(router, key_format):  # noqa: F811
    """A TRANSIENT_LOCAL topic: robot-sim's AdvancedPublisher cache (what zenoh-bridge-ros2dds
    1.5.1 on and rmw_zenoh keep), and an older bridge's PublicationCache queryable on
    <key>/@ros2_pub_cache/<zid> (here a queryable answering as it did): both reach a
    subscriber that comes later, under the namespace."""
    _endpoint, session = router
    robot = RosLink(session, LinkConfig(key_format, "bot1", 0, "robot"), LOG)
    actor = RosLink(session, LinkConfig(key_format, "bot1", 0, "actor"), LOG)
    pub = robot.publisher(keys.ROS_TF_STATIC, r.TF_MESSAGE)
    pub.put(r.encode_transforms(1.0, [tf("base_link", "laser", (0.1, 0, 0.2), q_yaw(math.pi))]))
    time.sleep(0.3)
    sub = actor.subscriber(keys.ROS_TF_STATIC, r.TF_MESSAGE)
    got: list = []
    try:
        wait_until(
            "the cached tf_static", lambda: got, 20, refresh=lambda: got.extend(sub.poll_all())
        )
        assert got[0].valid[0].child == "laser"
    finally:
        sub.close()
        pub.close()
    if key_format == "bridge":  # an older bridge: a PublicationCache queryable
        old = session.declare_queryable(
            f"bot1/tf_static/{keys.BRIDGE_PUB_CACHE}/abc", zenoh.handlers.FifoChannel(8)
        )
        sub = actor.subscriber(keys.ROS_TF_STATIC, r.TF_MESSAGE)
        try:
            query = None

            def answered() -> bool:
                nonlocal query
                query = query or old.try_recv()
                return query is not None

            wait_until("the subscriber's query", answered, 20)
            payload = r.encode_transforms(1.0, [tf("base_footprint", "laser", (0.2, 0, 0))])
            query.reply("bot1/tf_static", payload)
            query.drop()
            got = []
            wait_until("the old cache's reply", lambda: got, 20,
                       refresh=lambda: got.extend(sub.poll_all()))  # fmt: skip
            assert got[0].valid[0].parent == "base_footprint"
        finally:
            sub.close()
            old.undeclare()
    robot.close()
    actor.close()


def test_a_camera_info_with_zero_focal_length_keeps_the_depth_robot_stopped(router):  # noqa: F811
    from sguide.services.robot.inputs import RobotInputs

    _endpoint, session = router
    depth = ObsLayout("depth", 1, fov_deg=58.0, max_range=5.0, height=60, width=80)
    link = RosLink(session, LinkConfig("bridge", "", 0, "actor"), LOG)
    inputs = RobotInputs(link, depth, 1.5, LOG, frames_wait_s=0.0)
    robot = RosLink(session, LinkConfig("bridge", "", 0, "robot"), LOG)
    info_pub = robot.publisher(keys.ROS_CAMERA_INFO, r.CAMERA_INFO)
    image_pub = robot.publisher(keys.ROS_DEPTH_IMAGE, r.IMAGE)
    image = r.encode_image(0.0, "camera", np.full((60, 80), 2.0, dtype=np.float32), "32FC1")
    f = 40 / math.tan(math.radians(29))
    try:

        def send(fx: float) -> None:
            info_pub.put(r.encode_camera_info(0.0, "camera_depth", 80, 60, fx, fx, 39.5, 29.5))
            image_pub.put(image)
            inputs.pump()

        wait_until("the bad camera_info counted", lambda: inputs.camera_sub.dropped > 0, 20,
                   refresh=lambda: send(0.0))  # fmt: skip
        send(0.0)
        assert not inputs.frame_ok and inputs.view is None
        assert (
            "'camera_depth'" in inputs.camera_problem()
            and "focal length" in inputs.camera_problem()
        )
        wait_until("a good one", lambda: inputs.frame_ok, 20, refresh=lambda: send(f))
        assert inputs.view is not None and inputs.camera_problem() is None
    finally:
        info_pub.close()
        image_pub.close()
        robot.close()
        inputs.close()
        link.close()
