"""The robot side's pure parts: ROS 2 CDR codec, key formats, scan resampling, localisation,
goals, the observation and depth frames (real rosbags CDR, real sim scan code)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sguide.common.config import SimConfig
from sguide.common.obs import ObsLayout
from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.sensors import scan_fractions
from sguide.common.transport import keys
from sguide.common.transport import ros2 as r
from sguide.services.robot.depth import depth_frame, resize_nearest
from sguide.services.robot.observe import (
    Localisation,
    ObservationBuilder,
    goal_local,
    resample_scan,
    same_goal,
    scan_frame,
)

LASER = ObsLayout(kind="laser", stack=3)  # 40 beams over 240 degrees, 5.6 m


def scan(ranges, angle_min=-math.pi, increment=None, range_min=0.1, range_max=5.6) -> r.Scan:
    ranges = np.asarray(ranges, dtype=np.float64)
    if increment is None:
        increment = 2 * math.pi / len(ranges)
    return r.decode_scan(
        r.encode_scan(0.0, "laser", angle_min, increment, range_min, range_max, ranges)
    )


# ----------------------------------------------------------------------------- codec


def test_each_message_type_round_trips_through_real_cdr():
    ranges = np.array([1.0, np.inf, np.nan, -np.inf], dtype=np.float32)
    payload = r.encode_scan(12.25, "laser", -1.0, 0.5, 0.1, 5.6, ranges)
    assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation
    s = r.decode_scan(payload)
    assert s.stamp == 12.25 and s.angle_min == -1.0 and len(s.ranges) == 4
    assert s.ranges[0] == 1.0 and np.isposinf(s.ranges[1]) and np.isnan(s.ranges[2])
    assert np.isneginf(s.ranges[3])
    odom = r.decode_odometry(r.encode_odometry(3.0, 1.5, -2.0, 2.5, 0.3, -0.4))
    assert (odom.pose.frame, odom.pose.x, odom.pose.y) == ("odom", 1.5, -2.0)
    assert odom.pose.yaw == pytest.approx(2.5) and (odom.v, odom.w) == (0.3, -0.4)
    goal = r.decode_pose_stamped(r.encode_pose_stamped(1.0, "/map", 4.0, 5.0, -3.0))
    assert goal.frame == "map" and (goal.x, goal.y) == (4.0, 5.0)  # leading slash dropped
    assert goal.yaw == pytest.approx(-3.0)
    amcl = r.decode_pose_cov_stamped(r.encode_pose_cov_stamped(1.0, "map", -1.0, 2.0, 0.7))
    assert (amcl.x, amcl.y) == (-1.0, 2.0) and amcl.yaw == pytest.approx(0.7)
    assert r.decode_twist(r.encode_twist(0.25, -0.5)) == r.Velocity(0.25, -0.5)
    mm = np.array([[0, 1500, 2500]], dtype=np.uint16)
    assert r.decode_image(r.encode_image(0.0, "cam", mm, "16UC1")).depth_m.tolist() == [
        [0.0, 1.5, 2.5]
    ]
    metres = np.array([[np.nan, 0.5], [1.25, 7.0]], dtype=np.float32)
    got = r.decode_image(r.encode_image(0.0, "cam", metres, "32FC1")).depth_m
    assert np.isnan(got[0, 0]) and got[1].tolist() == [1.25, 7.0]


def test_bad_payloads_are_refused_with_the_problem_named():
    with pytest.raises(r.RosDecodeError, match="expected sensor_msgs/msg/LaserScan, got geometry"):
        r.decode_scan(r.encode_twist(0.1, 0.2))
    with pytest.raises(r.RosDecodeError, match="not CDR"):
        r.decode_odometry(b"\xff\xff")
    with pytest.raises(r.RosDecodeError, match="not a valid nav_msgs/msg/Odometry"):
        r.decode_odometry(b"\x00\x01\x00\x00" + bytes(9))
    with pytest.raises(r.RosDecodeError, match="non-finite pose"):
        r.decode_pose_stamped(r.encode_pose_stamped(0.0, "map", math.nan, 0.0))
    with pytest.raises(r.RosDecodeError, match="zero quaternion"):
        bad = r.STORE.types[r.POSE_STAMPED](
            header=r._header(0.0, "map"),
            pose=r.STORE.types["geometry_msgs/msg/Pose"](
                position=r.STORE.types["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                orientation=r.STORE.types["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=0.0, w=0.0
                ),
            ),
        )
        r.decode_pose_stamped(r._serialize(bad, r.POSE_STAMPED))
    with pytest.raises(r.RosDecodeError, match="no ranges"):
        r.decode_scan(r.encode_scan(0.0, "laser", 0.0, 0.1, 0.1, 5.6, np.zeros(0)))
    rgb = r.STORE.types[r.IMAGE](
        header=r._header(0.0, "cam"), height=1, width=1, encoding="rgb8", is_bigendian=0,
        step=3, data=np.zeros(3, dtype=np.uint8),
    )  # fmt: skip
    with pytest.raises(r.RosDecodeError, match="encoding 'rgb8'"):
        r.decode_image(r._serialize(rgb, r.IMAGE))


def test_rmw_zenoh_attachment_is_zenoh_ext_serialized_seq_stamp_and_16_byte_gid():
    gid = bytes(range(16))
    data = r.encode_attachment(7, 1_700_000_000_123_456_789, gid)
    # int64 LE, int64 LE, then the gid as a length-prefixed sequence (VarInt 16 = 0x10)
    assert data[:8] == (7).to_bytes(8, "little")
    assert data[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert data[16] == 0x10 and data[17:] == gid
    assert r.decode_attachment(data) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(r.RosDecodeError):
        r.decode_attachment(data[:10])
    with pytest.raises(ValueError, match="16 bytes"):
        r.encode_attachment(1, 1, b"short")


def test_rmw_zenoh_entity_gid_is_xxh3_128_of_the_key_low_half_first():
    # xxHash's reference values for XXH3_128bits (Cyan4973/xxHash sanity tests):
    # "" -> high 0x99AA06D3014798D8, low 0x6001C324468D497F;
    # "abc" -> high 0x06B05AB6733A6185, low 0x78AF5F94892F3950.
    for text, high, low in (
        ("", 0x99AA06D3014798D8, 0x6001C324468D497F),
        ("abc", 0x06B05AB6733A6185, 0x78AF5F94892F3950),
    ):
        # rmw_zenoh memcpy's low64 then high64, each in the host's (little-endian) order
        assert r.entity_gid(text) == low.to_bytes(8, "little") + high.to_bytes(8, "little")
    key = "@ros2_lv/0/aabb/0/1/MP/%/%/sguide_actor/%cmd_vel/geometry_msgs::msg::dds_::Twist_"
    assert len(r.entity_gid(key)) == r.GID_SIZE
    assert r.entity_gid(key) != r.entity_gid(key + "x")


def test_type_names_and_hashes_are_those_of_ros2_jazzy():
    assert r.dds_type_name(r.TWIST) == "geometry_msgs::msg::dds_::Twist_"
    # The published Jazzy hash of geometry_msgs/msg/Twist (`ros2 topic info -v /cmd_vel`).
    assert r.type_hash(r.TWIST) == (
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    )


# ----------------------------------------------------------------------------- keys


def test_bridge_and_rmw_zenoh_keys():
    assert keys.ros_topic("/scan") == "scan"
    assert keys.ros_topic("scan", "/bot1/") == "bot1/scan"
    h = r.type_hash(r.TWIST)
    twist = r.dds_type_name(r.TWIST)
    assert keys.rmw_zenoh_topic(0, "cmd_vel", "", twist, h) == f"0/cmd_vel/{twist}/{h}"
    assert keys.rmw_zenoh_topic(7, "cmd_vel", "bot1", twist, None) == f"7/bot1/cmd_vel/{twist}/*"
    qos = keys.rmw_zenoh_qos(reliable=True, transient_local=False, depth=10)
    assert qos == "1:2:1,10:,:,:,,"  # six ':' parts (tests/rmw_zenoh_grammar.py)
    assert keys.rmw_zenoh_qos(False, True, 5) == "2:1:1,5:,:,:,,"
    token = keys.rmw_zenoh_liveliness(
        0, "abc123", 0, 4, "MP", "bot1", "sguide_actor", ("cmd_vel", twist, h, qos)
    )
    assert token == f"@ros2_lv/0/abc123/0/4/MP/%/%bot1/sguide_actor/%bot1%cmd_vel/{twist}/{h}/{qos}"
    with pytest.raises(keys.KeyExprError, match="depth"):
        keys.rmw_zenoh_qos(True, False, 0)
    node = keys.rmw_zenoh_liveliness(0, "abc123", 0, 0, "NN", "", "sguide_actor")
    assert node == "@ros2_lv/0/abc123/0/0/NN/%/%/sguide_actor"
    with pytest.raises(keys.KeyExprError, match="domain id"):
        keys.rmw_zenoh_topic(300, "scan", "", twist, None)
    with pytest.raises(keys.KeyExprError, match="type hash"):
        keys.rmw_zenoh_topic(0, "scan", "", twist, "RIHS01_xyz")
    with pytest.raises(keys.KeyExprError):
        keys.ros_topic("scan", "bot 1")


# ----------------------------------------------------------------------------- scans


def test_resampling_takes_the_nearest_obstacle_per_sector_of_any_scan():
    n = 720  # a 0.5-degree 360-degree scanner
    ranges = np.full(n, 4.0)
    angles = -math.pi + np.arange(n) * 2 * math.pi / n
    ranges[np.argmin(np.abs(angles - 0.0))] = 0.9  # one close reading straight ahead
    ranges[np.argmin(np.abs(angles - math.radians(100)))] = 2.0  # left, inside the FOV
    ranges[np.argmin(np.abs(angles - math.radians(170)))] = 0.3  # behind: outside 240 degrees
    out = resample_scan(scan(ranges), LASER)
    assert out.valid_sectors == 40 and out.enough()
    bearings = LASER.beam_angles()
    assert out.ranges[np.argmin(np.abs(bearings))] == pytest.approx(0.9)  # not a sample beside it
    assert out.ranges[np.argmin(np.abs(bearings - math.radians(100)))] == pytest.approx(2.0)
    assert np.sum(out.ranges < 3.9) == 2  # the reading behind the robot is not seen


def test_rep117_values_and_invalid_sectors():
    ranges = np.full(40, 3.0)
    ranges[0] = np.inf  # no return: max range
    ranges[1] = -np.inf  # too close: 0
    ranges[2] = np.nan  # invalid, alone in its sector: an obstacle at range_min
    ranges[3] = 9.0  # beyond range_max: invalid too
    fov = math.radians(240)
    s = scan(ranges, angle_min=-fov / 2, increment=fov / 39, range_min=0.15, range_max=5.0)
    out = resample_scan(s, LASER)
    assert np.isposinf(out.ranges[0]) and out.ranges[1] == 0.0
    assert out.ranges[2] == pytest.approx(0.15) and out.ranges[3] == pytest.approx(0.15)
    assert out.valid_sectors == 38
    frame = scan_frame(out, LASER)
    assert frame[0] == pytest.approx(0.5) and frame[1] == pytest.approx(-0.5)
    # Half the sectors NaN: still enough; one more: the robot must stop.
    half = ranges.copy()
    half[:20] = np.nan
    assert resample_scan(scan(half, -fov / 2, fov / 39), LASER).enough()
    half[20] = np.nan
    assert not resample_scan(scan(half, -fov / 2, fov / 39), LASER).enough()


def test_a_narrow_scanner_leaves_its_uncovered_sectors_as_obstacles():
    fov = math.radians(180)  # e.g. a front-only scanner
    out = resample_scan(scan(np.full(181, 2.0), -fov / 2, fov / 180), LASER)
    covered = np.abs(LASER.beam_angles()) <= fov / 2 + 1e-9
    assert np.all(out.ranges[covered] == pytest.approx(2.0))
    assert np.all(out.ranges[~covered] == pytest.approx(0.1))
    assert out.valid_sectors == covered.sum()


@pytest.mark.parametrize("trail", [0, 3])
def test_the_sims_own_scan_resampled_is_the_sims_observation(trail):
    """Step for step, the robot's builder makes the sim's observation out of the sim's own
    scan, pose and goal, its trail of past positions (sim.trail) included."""
    env = TurtlebotEnv(world="stage", config=SimConfig(trail=trail, trail_every=2))
    try:
        obs, info = env.reset(seed=3)
        lay = env.layout
        assert lay.dim == 124 + 2 * trail
        fov = math.radians(lay.fov_deg)
        assert lay.trail_every == 2  # from the config, and so the builder's
        builder = ObservationBuilder(lay, (0.0, 0.5), math.pi / 3)
        goal = r.Pose2D(0.0, "odom", *info["goal"], 0.0)
        for step in range(8):
            s = scan(info["scan"], -fov / 2, fov / (lay.beams - 1), 0.0, lay.max_range)
            frame = scan_frame(resample_scan(s, lay), lay)
            newest = obs[lay.sensor_size - lay.frame_size : lay.sensor_size]
            np.testing.assert_allclose(frame, newest, atol=1e-6)
            pose = tuple(info["pose"])
            gx, gy, d = goal_local(pose, goal)
            assert d == pytest.approx(info["distance"])
            v, w = info["velocity"]
            build = builder.first if step == 0 else builder.next
            np.testing.assert_allclose(build(frame, v, w, (gx, gy), pose), obs, atol=1e-5)
            obs, _, terminated, _, info = env.step([0.3, 0.4])
            assert not terminated
        if trail:  # 7 steps of 0.06 m on an arc: the trail is not the start any more
            assert np.abs(lay.trail_local(obs)).max() > 0.2
    finally:
        env.close()


def test_scan_fractions_is_what_both_paths_use():
    assert scan_fractions(np.array([np.inf, -np.inf, 2.8]), 5.6).tolist() == [1.0, 0.0, 0.5]


# ----------------------------------------------------------------------------- goals, poses


def test_observation_stacks_frames_oldest_first_and_clips_velocity():
    lay = ObsLayout(kind="laser", stack=3, beams=4)
    b = ObservationBuilder(lay, (0.0, 0.5), 1.0)
    f = [np.full(4, k, dtype=np.float32) for k in (0.1, 0.2, 0.3)]
    pose = (0.0, 0.0, 0.0)
    first = b.first(f[0], 0.2, 0.1, (1.0, 2.0), pose)
    assert first[:12].tolist() == pytest.approx([0.1] * 12)
    b.next(f[1], 0.3, 0.0, (1.0, 2.0), pose)
    obs = b.next(f[2], 9.0, -5.0, (0.5, -0.5), pose)
    assert obs[:12].tolist() == pytest.approx([0.1] * 4 + [0.2] * 4 + [0.3] * 4)
    assert obs[12:].tolist() == pytest.approx([0.5, -1.0, 0.5, -0.5])


def test_re_published_goals_are_the_same_goal():
    a = r.Pose2D(1.0, "map", 2.0, 3.0, 0.0)
    assert same_goal(a, r.Pose2D(9.0, "map", 2.0, 3.0, 1.0))  # new stamp, heading: same
    assert not same_goal(a, r.Pose2D(1.0, "odom", 2.0, 3.0, 0.0))
    assert not same_goal(a, r.Pose2D(1.0, "map", 2.1, 3.0, 0.0))
    assert not same_goal(a, None)


def test_amcl_corrects_odometry_into_the_map_frame():
    loc = Localisation()
    odom = r.Odom(r.Pose2D(0.0, "odom", 1.0, 0.0, 0.0), 0.0, 0.0)
    loc.take_odom(odom)
    assert loc.pose("map") == (1.0, 0.0, 0.0)  # before AMCL: map = odom
    # AMCL: the robot is really at (3, 1) facing +y in the map.
    loc.take_amcl(r.Pose2D(0.0, "map", 3.0, 1.0, math.pi / 2))
    assert loc.pose("map") == pytest.approx((3.0, 1.0, math.pi / 2))
    # It drives 1 m forward by odometry: +x in odom is +y in the map.
    loc.take_odom(r.Odom(r.Pose2D(0.0, "odom", 2.0, 0.0, 0.0), 0.0, 0.0))
    assert loc.pose("map") == pytest.approx((3.0, 2.0, math.pi / 2))
    assert loc.pose("odom") == (2.0, 0.0, 0.0)
    gx, gy, d = goal_local(loc.pose("map"), r.Pose2D(0.0, "map", 3.0, 4.0, 0.0))
    assert (gx, gy, d) == pytest.approx((2.0, 0.0, 2.0))  # straight ahead, 2 m


# ----------------------------------------------------------------------------- depth


def test_depth_images_of_any_size_become_the_sims_frame():
    lay = ObsLayout(kind="depth", stack=3, fov_deg=58.0, max_range=5.0, height=2, width=3)
    image = np.array([[1.0, 2.0, 0.0], [np.nan, 2.5, 10.0]])
    frame = depth_frame(r.DepthImage(0.0, image), lay)
    assert frame.tolist() == pytest.approx([0.2, 0.4, 1.0, 1.0, 0.5, 1.0])
    big = np.kron(image, np.ones((4, 4)))  # the same scene at 4x the resolution
    assert depth_frame(r.DepthImage(0.0, big), lay).tolist() == pytest.approx(frame.tolist())
    assert resize_nearest(np.arange(12.0).reshape(3, 4), 3, 2).tolist() == [
        [1, 3], [5, 7], [9, 11],
    ]  # fmt: skip
