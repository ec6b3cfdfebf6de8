"""The project's CDR against real ROS 2 code: rclpy's serializer and the ROS 2 Jazzy message
packages (the `ros` extra: ros-jazzy-rclpy with fastrtps, ros-jazzy-geometry-msgs,
-sensor-msgs, -nav-msgs, -std-msgs). Each message the robot path uses is serialized by
rclpy and decoded by common/transport/ros2.py, and the other way round, and the two byte
strings compared; the RIHS01 type hashes come from the installed type descriptions
(share/<package>/msg/<Type>.json) and are checked against the keys the project builds.
tf2_msgs has no Jazzy wheel: its TFMessage is checked through rosbags' own types (a
message built without the project's encoder) and its TransformStamped elements against
rclpy. Skipped, with the reason, where the wheels are absent."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

serialization = pytest.importorskip(
    "rclpy.serialization",
    reason="the ROS 2 Jazzy wheels are not installed (pip install -e '.[ros]')",
)
from geometry_msgs.msg import (  # noqa: E402
    PoseStamped,
    PoseWithCovarianceStamped,
    TransformStamped,
    Twist,
)
from nav_msgs.msg import Odometry  # noqa: E402
from nav_msgs.msg import Path as PathMsg  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, LaserScan  # noqa: E402

from sguide.common.transport import keys  # noqa: E402
from sguide.common.transport import ros2 as r  # noqa: E402

serialize, deserialize = serialization.serialize_message, serialization.deserialize_message
SHARE = Path(sys.prefix) / "share"


def stamp(msg, t: float, frame: str) -> None:
    msg.header.stamp.sec = int(math.floor(t))
    msg.header.stamp.nanosec = int(round((t - math.floor(t)) * 1e9))
    msg.header.frame_id = frame


def same_but_padding(ours: bytes, theirs: bytes, msgtype: str) -> bool:
    """Bit for bit, padding aside: the same length; where the bytes differ, ours is zero in
    runs shorter than an alignment (fastcdr leaves its padding bytes as the buffer held
    them); and rclpy's bytes read back by the project's codec serialize to ours."""
    if len(ours) != len(theirs):
        return False
    diff = np.flatnonzero(np.frombuffer(ours, np.uint8) != np.frombuffer(theirs, np.uint8))
    if len(diff) and (np.frombuffer(ours, np.uint8)[diff].any()):
        return False
    runs = np.split(diff, np.flatnonzero(np.diff(diff) != 1) + 1) if len(diff) else []
    if any(len(run) >= 8 for run in runs):
        return False
    again = bytes(r.STORE.serialize_cdr(r.STORE.deserialize_cdr(theirs, msgtype), msgtype))
    return again == ours


def same_floats(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


@pytest.mark.parametrize("beams", [1, 360, 1081])
def test_laser_scans_of_any_beam_count_with_inf_and_nan_both_ways(beams):
    rng = np.random.default_rng(beams)
    ranges = rng.uniform(0.1, 5.0, beams).astype(np.float32)
    ranges[:: max(1, beams // 7)] = np.inf
    ranges[1 :: max(2, beams // 5)] = np.nan
    ranges[2 :: max(3, beams // 3)] = -np.inf
    inc = 2 * math.pi / beams
    msg = LaserScan()
    stamp(msg, 12.25, "laser")
    msg.angle_min, msg.angle_increment = -math.pi, inc
    msg.angle_max = -math.pi + inc * (beams - 1)
    msg.range_min, msg.range_max, msg.scan_time = 0.1, 5.6, 0.1
    msg.ranges = ranges.tolist()
    theirs = serialize(msg)
    ours = r.encode_scan(12.25, "laser", -math.pi, inc, 0.1, 5.6, ranges)
    assert same_but_padding(ours, theirs, r.LASER_SCAN)
    scan = r.decode_scan(theirs)
    assert scan.frame == "laser" and len(scan.ranges) == beams and scan.stamp == 12.25
    assert same_floats(scan.ranges, ranges)
    back = deserialize(ours, LaserScan)
    assert same_floats(back.ranges, ranges) and back.angle_increment == pytest.approx(inc)


def test_odometry_poses_twist_and_path_both_ways():
    odom = Odometry()
    stamp(odom, 3.0, "odom")
    odom.child_frame_id = "base_footprint"
    odom.pose.pose.position.x, odom.pose.pose.position.y = 1.5, -2.0
    odom.pose.pose.orientation.z, odom.pose.pose.orientation.w = math.sin(1.25), math.cos(1.25)
    odom.twist.twist.linear.x, odom.twist.twist.angular.z = 0.3, -0.4
    ours = r.encode_odometry(3.0, 1.5, -2.0, 2.5, 0.3, -0.4)
    assert same_but_padding(ours, serialize(odom), r.ODOMETRY)
    o = r.decode_odometry(serialize(odom))
    assert (o.pose.x, o.pose.y, o.v, o.w) == (1.5, -2.0, 0.3, -0.4)
    assert o.pose.yaw == pytest.approx(2.5)

    goal = PoseStamped()
    stamp(goal, 1.0, "map")
    goal.pose.position.x, goal.pose.position.y = 4.0, 5.0
    goal.pose.orientation.z, goal.pose.orientation.w = math.sin(-1.5), math.cos(-1.5)
    assert same_but_padding(
        r.encode_pose_stamped(1.0, "map", 4.0, 5.0, -3.0), serialize(goal), r.POSE_STAMPED
    )
    g = r.decode_pose_stamped(serialize(goal))
    assert (g.frame, g.x, g.y) == ("map", 4.0, 5.0) and g.yaw == pytest.approx(-3.0)

    amcl = PoseWithCovarianceStamped()
    stamp(amcl, 1.0, "map")
    amcl.pose.pose.position.x, amcl.pose.pose.position.y = -1.0, 2.0
    amcl.pose.pose.orientation.z, amcl.pose.pose.orientation.w = math.sin(0.35), math.cos(0.35)
    assert same_but_padding(
        r.encode_pose_cov_stamped(1.0, "map", -1.0, 2.0, 0.7), serialize(amcl), r.POSE_COV_STAMPED
    )
    a = r.decode_pose_cov_stamped(serialize(amcl))
    assert (a.x, a.y) == (-1.0, 2.0) and a.yaw == pytest.approx(0.7)

    twist = Twist()
    twist.linear.x, twist.angular.z = 0.25, -0.5
    assert same_but_padding(r.encode_twist(0.25, -0.5), serialize(twist), r.TWIST)
    assert r.decode_twist(serialize(twist)) == r.Velocity(0.25, -0.5)
    back = deserialize(r.encode_twist(0.25, -0.5), Twist)
    assert (back.linear.x, back.angular.z) == (0.25, -0.5)

    points = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 2.0]])
    ours = r.encode_path(2.0, "map", points)
    path = deserialize(ours, PathMsg)
    assert [[p.pose.position.x, p.pose.position.y] for p in path.poses] == points.tolist()
    assert path.header.frame_id == "map" and same_but_padding(ours, serialize(path), r.PATH)
    assert r.decode_path(serialize(path)).points.tolist() == points.tolist()


@pytest.mark.parametrize("encoding", ["32FC1", "16UC1"])
def test_depth_images_both_ways_and_with_row_padding(encoding):
    dtype = r.IMAGE_ENCODINGS[encoding]
    data = (np.arange(6 * 8).reshape(6, 8) * (7 if encoding == "16UC1" else 0.01)).astype(dtype)
    ours = r.encode_image(0.5, "camera", data, encoding)
    img = deserialize(ours, Image)
    assert (img.height, img.width, img.encoding, img.step) == (6, 8, encoding, 8 * data.itemsize)
    assert same_but_padding(ours, serialize(img), r.IMAGE)
    # A driver that pads each row (step > width * bytes per pixel): the padding is skipped.
    padded = Image()
    stamp(padded, 0.5, "camera")
    padded.height, padded.width, padded.encoding, padded.is_bigendian = 6, 8, encoding, 0
    padded.step = 8 * data.itemsize + 6
    rows = np.zeros((6, padded.step), dtype=np.uint8)
    rows[:, : 8 * data.itemsize] = data.view(np.uint8).reshape(6, -1)
    rows[:, 8 * data.itemsize :] = 0xEE
    padded.data = rows.tobytes()
    got = r.decode_image(serialize(padded))
    scale = 1000.0 if encoding == "16UC1" else 1.0
    assert np.allclose(got.depth_m * scale, data.astype(np.float64)) and got.frame == "camera"


def test_camera_info_both_ways():
    ours = r.encode_camera_info(0.5, "camera", 640, 480, 554.25, 554.25, 319.5, 239.5)
    info = deserialize(ours, CameraInfo)
    assert (info.width, info.height, info.distortion_model) == (640, 480, "plumb_bob")
    assert list(info.k) == [554.25, 0.0, 319.5, 0.0, 554.25, 239.5, 0.0, 0.0, 1.0]
    assert same_but_padding(ours, serialize(info), r.CAMERA_INFO)
    theirs = CameraInfo()
    stamp(theirs, 1.0, "camera_depth_optical_frame")
    theirs.width, theirs.height = 320, 240
    theirs.k = [300.0, 0.0, 160.0, 0.0, 301.0, 120.0, 0.0, 0.0, 1.0]
    c = r.decode_camera_info(serialize(theirs))
    assert (c.frame, c.width, c.height, c.fx, c.fy, c.cx, c.cy) == (
        "camera_depth_optical_frame", 320, 240, 300.0, 301.0, 160.0, 120.0,
    )  # fmt: skip


def test_tf_messages_through_rosbags_types_and_their_elements_through_rclpy():
    store, T = r.STORE, r.STORE.types
    # A TFMessage built from rosbags' own types (no wheel holds tf2_msgs): two transforms.
    items = []
    for child, x, qz in (("base_link", 0.0, 0.0), ("laser", 0.1, 1.0)):
        items.append(
            T["geometry_msgs/msg/TransformStamped"](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=5, nanosec=0),
                    frame_id="base_footprint" if child == "base_link" else "base_link",
                ),
                child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.2),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=qz, w=1.0 - qz),
                ),
            )
        )
    payload = bytes(store.serialize_cdr(T[r.TF_MESSAGE](transforms=items), r.TF_MESSAGE))
    got = r.decode_transforms(payload)
    assert [(t.parent, t.child, t.translation[0]) for t in got.valid] == [
        ("base_footprint", "base_link", 0.0), ("base_link", "laser", 0.1),
    ]  # fmt: skip
    assert payload == r.encode_transforms(5.0, list(got.valid))
    # Each element is a geometry_msgs/TransformStamped: the project's layout is rclpy's.
    ts = TransformStamped()
    stamp(ts, 5.0, "base_link")
    ts.child_frame_id = "laser"
    ts.transform.translation.x, ts.transform.translation.z = 0.1, 0.2
    ts.transform.rotation.z, ts.transform.rotation.w = 1.0, 0.0
    element = bytes(store.serialize_cdr(items[1], "geometry_msgs/msg/TransformStamped"))
    assert same_but_padding(element, serialize(ts), "geometry_msgs/msg/TransformStamped")


def installed_hash(msgtype: str) -> str:
    package, _, name = msgtype.split("/")
    described = json.loads((SHARE / package / "msg" / f"{name}.json").read_text())
    return next(h["hash_string"] for h in described["type_hashes"] if h["type_name"] == msgtype)


@pytest.mark.parametrize(
    "msgtype",
    [r.LASER_SCAN, r.ODOMETRY, r.POSE_STAMPED, r.POSE_COV_STAMPED, r.TWIST, r.IMAGE, r.PATH,
     r.CAMERA_INFO, "geometry_msgs/msg/TransformStamped"],
)  # fmt: skip
def test_type_hashes_are_the_installed_type_descriptions(msgtype):
    if not (SHARE / msgtype.split("/")[0]).is_dir():
        pytest.skip(f"no installed type description of {msgtype} under {SHARE}")
    expected = installed_hash(msgtype)
    assert r.type_hash(msgtype) == expected
    if msgtype.startswith("geometry_msgs/msg/TransformStamped"):
        return
    key = keys.rmw_zenoh_topic(0, "x", "", r.dds_type_name(msgtype), r.type_hash(msgtype))
    assert key.endswith(f"/{expected}")
