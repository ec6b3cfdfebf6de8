"""ROS 2 messages on Zenoh: CDR (de)serialisation of the robot's message types, validated.

The `rosbags` package (pure Python, no ROS install) holds the ROS 2 message definitions and
their CDR codec; payloads carry the 4-byte encapsulation header ``00 01 00 00``.
Types are those of ROS 2 Jazzy (`rosbags.typesys.Stores.ROS2_JAZZY`); their RIHS01 hashes
name the types in rmw_zenoh's keys (common/transport/keys.py `rmw_zenoh_topic`). The Kobuki
base's kobuki_ros_interfaces/msg/BumperEvent is not among them: it is registered here from
its message definition (`BUMPER_EVENT_MSG`). tests/test_ros2_interop.py checks the codec
and the hashes against the real ROS 2 Jazzy packages (rclpy) where they are installed.

Every payload from the network is decoded by `decode` into a plain, checked record (the
numbers the actor uses, finite where they must be) or a `RosDecodeError` naming the
problem: too short, the wrong type (a CDR size that fits another of our types), NaN in a pose,
inconsistent scan angles, an image whose size does not match its data. Nothing is eval'd.

rmw_zenoh attachments (per ros2/rmw_zenoh docs/design.md and
rmw_zenoh_cpp/src/detail/attachment_helpers.cpp): a zenoh-ext serialization of
``sequence_number`` (int64), ``source_timestamp`` (int64, ns) and ``source_gid``
(16 bytes, length-prefixed), in that order. An entity's gid is the XXH3-128 hash of its
liveliness key, low 64 bits first, each half in host (little-endian) byte order
(rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, `Entity::Entity`: ``simplified_XXH3_128bits``,
the portable reference XXH3 of simplified_xxhash3.cpp, then two memcpy's): `entity_gid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import xxhash
import zenoh
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from zenoh import ext

STORE = get_typestore(Stores.ROS2_JAZZY)
_T = STORE.types

LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
TWIST = "geometry_msgs/msg/Twist"
IMAGE = "sensor_msgs/msg/Image"
PATH = "nav_msgs/msg/Path"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
BUMPER_EVENT = "kobuki_ros_interfaces/msg/BumperEvent"
# kobuki_ros_interfaces/msg/BumperEvent.msg (kobuki-base/kobuki_ros_interfaces), field for field
BUMPER_EVENT_MSG = """uint8 LEFT   = 0
uint8 CENTER = 1
uint8 RIGHT  = 2

uint8 RELEASED = 0
uint8 PRESSED  = 1

uint8 bumper
uint8 state
"""
STORE.register(get_types_from_msg(BUMPER_EVENT_MSG, BUMPER_EVENT))
MSG_TYPES = (
    LASER_SCAN, ODOMETRY, POSE_STAMPED, POSE_COV_STAMPED, TWIST, IMAGE, PATH, CAMERA_INFO,
    TF_MESSAGE, BUMPER_EVENT,
)  # fmt: skip
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE in Jazzy
MAX_PAYLOAD = 16 << 20  # a 16 MB message from the robot is not one of ours
IMAGE_ENCODINGS = {"32FC1": np.float32, "16UC1": np.uint16}


class RosDecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""


def dds_type_name(msgtype: str) -> str:
    """The DDS name of a ROS type: ``geometry_msgs/msg/Twist`` → ``geometry_msgs::msg::dds_::Twist_``."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    """The RIHS01 type hash of `msgtype` (ROS 2 Jazzy's definition)."""
    return STORE.hash_rihs01(msgtype)


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Scan:
    """A LaserScan as the actor uses it: ranges (REP-117 values kept) and their bearings."""

    stamp: float
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray  # float64, inf / -inf / nan as the driver sent them
    frame: str = ""  # header.frame_id, no leading slash: the laser's frame (tf_static)

    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges))


@dataclass(frozen=True)
class Pose2D:
    """A planar pose (from Odometry, PoseStamped or PoseWithCovarianceStamped)."""

    stamp: float
    frame: str
    x: float
    y: float
    yaw: float


@dataclass(frozen=True)
class Odom:
    pose: Pose2D
    v: float  # forward speed, m/s (twist.linear.x)
    w: float  # yaw rate, rad/s (twist.angular.z)


@dataclass(frozen=True)
class Velocity:
    v: float
    w: float


@dataclass(frozen=True)
class Plan:
    """A planned path (nav_msgs/Path, e.g. nav2's ``plan``): its frame and its points."""

    stamp: float
    frame: str
    points: np.ndarray  # (n, 2) float64: x, y of each pose in `frame`, start first


@dataclass(frozen=True)
class DepthImage:
    stamp: float
    depth_m: np.ndarray  # (height, width) float64 metres; 0 / nan where there is no return
    frame: str = ""


@dataclass(frozen=True)
class CameraIntrinsics:
    """A CameraInfo as the actor uses it: the image size and the pinhole of K (pixels; ROS's
    convention: integer coordinates at pixel centres, so a centred camera has cx = (w-1)/2)."""

    stamp: float
    frame: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass(frozen=True)
class Transform:
    """One transform of a TFMessage: `child` in `parent`, translation (m) and unit quaternion."""

    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # x, y, z, w


@dataclass(frozen=True)
class Transforms:
    """A decoded TFMessage: its valid transforms and, for each refused one, its child frame
    and why (naming the frame): one bad transform does not cost the others."""

    valid: tuple[Transform, ...]
    refused: tuple[tuple[str, str], ...]  # (child frame, problem)


@dataclass(frozen=True)
class Bumper:
    """A Kobuki bumper event: which bumper (0 left, 1 centre, 2 right) and whether pressed."""

    bumper: int
    pressed: bool


# ----------------------------------------------------------------------------- encode


def _stamp(t: float) -> object:
    sec = math.floor(t)
    return _T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int((t - sec) * 1e9))


def _header(t: float, frame: str) -> object:
    return _T["std_msgs/msg/Header"](stamp=_stamp(t), frame_id=frame)


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> object:
    return _T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _pose(x: float, y: float, yaw: float) -> object:
    point = _T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0)
    q = _T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    return _T["geometry_msgs/msg/Pose"](position=point, orientation=q)


def _serialize(msg: object, msgtype: str) -> bytes:
    return bytes(STORE.serialize_cdr(msg, msgtype))  # a memoryview: Zenoh wants bytes


def encode_twist(v: float, w: float) -> bytes:
    return _serialize(_T[TWIST](linear=_vec(v), angular=_vec(z=w)), TWIST)


def encode_scan(
    t: float,
    frame: str,
    angle_min: float,
    angle_increment: float,
    range_min: float,
    range_max: float,
    ranges: np.ndarray,
) -> bytes:
    ranges = np.asarray(ranges, dtype=np.float32)
    msg = _T[LASER_SCAN](
        header=_header(t, frame),
        angle_min=float(angle_min),
        angle_max=float(angle_min + angle_increment * (len(ranges) - 1)),
        angle_increment=float(angle_increment),
        time_increment=0.0,
        scan_time=0.1,
        range_min=float(range_min),
        range_max=float(range_max),
        ranges=ranges,
        intensities=np.zeros(0, dtype=np.float32),
    )
    return _serialize(msg, LASER_SCAN)


def encode_odometry(t: float, x: float, y: float, yaw: float, v: float, w: float) -> bytes:
    cov = np.zeros(36, dtype=np.float64)
    msg = _T[ODOMETRY](
        header=_header(t, "odom"),
        child_frame_id="base_footprint",
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(x, y, yaw), covariance=cov),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](
            twist=_T[TWIST](linear=_vec(v), angular=_vec(z=w)), covariance=cov.copy()
        ),
    )
    return _serialize(msg, ODOMETRY)


def encode_pose_stamped(t: float, frame: str, x: float, y: float, yaw: float = 0.0) -> bytes:
    return _serialize(
        _T[POSE_STAMPED](header=_header(t, frame), pose=_pose(x, y, yaw)), POSE_STAMPED
    )


def encode_pose_cov_stamped(t: float, frame: str, x: float, y: float, yaw: float) -> bytes:
    pose = _T["geometry_msgs/msg/PoseWithCovariance"](
        pose=_pose(x, y, yaw), covariance=np.zeros(36, dtype=np.float64)
    )
    msg = _T[POSE_COV_STAMPED](header=_header(t, frame), pose=pose)
    return _serialize(msg, POSE_COV_STAMPED)


def encode_image(t: float, frame: str, image: np.ndarray, encoding: str) -> bytes:
    """A depth image: ``32FC1`` (metres, float32) or ``16UC1`` (millimetres, uint16)."""
    dtype = IMAGE_ENCODINGS[encoding]
    data = np.ascontiguousarray(image, dtype=dtype)
    height, width = data.shape
    msg = _T[IMAGE](
        header=_header(t, frame),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * data.itemsize,
        data=np.frombuffer(data.tobytes(), dtype=np.uint8),
    )
    return _serialize(msg, IMAGE)


def encode_camera_info(
    t: float, frame: str, width: int, height: int, fx: float, fy: float, cx: float, cy: float
) -> bytes:
    """A pinhole CameraInfo (plumb_bob, no distortion: a rectified depth image)."""
    msg = _T[CAMERA_INFO](
        header=_header(t, frame),
        height=int(height),
        width=int(width),
        distortion_model="plumb_bob",
        d=np.zeros(5, dtype=np.float64),
        k=np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0], dtype=np.float64),
        r=np.eye(3).reshape(-1),
        p=np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=np.float64),
        binning_x=0,
        binning_y=0,
        roi=_T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )
    return _serialize(msg, CAMERA_INFO)


def encode_transforms(t: float, transforms: list[Transform]) -> bytes:
    """A tf2_msgs/TFMessage of `transforms` (as robot_state_publisher sends on tf_static)."""
    items = [
        _T["geometry_msgs/msg/TransformStamped"](
            header=_header(t, tf.parent),
            child_frame_id=tf.child,
            transform=_T["geometry_msgs/msg/Transform"](
                translation=_vec(*tf.translation),
                rotation=_T["geometry_msgs/msg/Quaternion"](
                    x=float(tf.rotation[0]),
                    y=float(tf.rotation[1]),
                    z=float(tf.rotation[2]),
                    w=float(tf.rotation[3]),
                ),
            ),
        )
        for tf in transforms
    ]
    return _serialize(_T[TF_MESSAGE](transforms=items), TF_MESSAGE)


def encode_bumper(bumper: int, pressed: bool) -> bytes:
    return _serialize(_T[BUMPER_EVENT](bumper=int(bumper), state=int(bool(pressed))), BUMPER_EVENT)


def encode_path(t: float, frame: str, points: np.ndarray) -> bytes:
    """A nav_msgs/Path through `points` ((n, 2) x, y in `frame`), each pose facing the next."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    steps = np.diff(pts, axis=0)
    yaws = [math.atan2(dy, dx) for dx, dy in steps] or [0.0]
    yaws.append(yaws[-1])  # the last pose faces as the step into it
    poses = [
        _T[POSE_STAMPED](header=_header(t, frame), pose=_pose(x, y, yaw))
        for (x, y), yaw in zip(pts, yaws, strict=False)
    ]
    return _serialize(_T[PATH](header=_header(t, frame), poses=poses), PATH)


# ----------------------------------------------------------------------------- decode


def _deserialize(payload: bytes, msgtype: str) -> object:
    if len(payload) > MAX_PAYLOAD:
        raise RosDecodeError(f"{len(payload)} bytes is over the {MAX_PAYLOAD}-byte limit")
    if len(payload) < 4 or payload[:2] not in (b"\x00\x01", b"\x00\x00"):
        raise RosDecodeError(f"not CDR (header {payload[:4].hex() or 'missing'})")
    try:
        return STORE.deserialize_cdr(payload, msgtype)
    except (SerdeError, ValueError, IndexError, UnicodeDecodeError, TypeError) as e:
        other = fitting_type(payload, exclude=msgtype)
        if other is not None:
            raise RosDecodeError(f"wrong message type: expected {msgtype}, got {other}") from None
        raise RosDecodeError(f"not a valid {msgtype}: {e}") from None


def fitting_type(payload: bytes, exclude: str = "") -> str | None:
    """The first of our message types that `payload` decodes as exactly (for error text)."""
    for msgtype in MSG_TYPES:
        if msgtype == exclude:
            continue
        try:
            STORE.deserialize_cdr(payload, msgtype)
        except Exception:  # any failure means: not this type
            continue
        return msgtype
    return None


def _time(stamp: object) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def _finite(what: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise RosDecodeError(f"non-finite {what}: {values}")


def _pose2d(header: object, pose: object) -> Pose2D:
    p, q = pose.position, pose.orientation
    _finite("pose", p.x, p.y, q.x, q.y, q.z, q.w)
    norm = math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w)
    if norm < 1e-6:
        raise RosDecodeError("pose orientation is a zero quaternion")
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
    return Pose2D(_time(header.stamp), header.frame_id.strip("/"), p.x, p.y, yaw)


def decode_scan(payload: bytes) -> Scan:
    msg = _deserialize(payload, LASER_SCAN)
    ranges = np.asarray(msg.ranges, dtype=np.float64)
    _finite(
        "scan angles / limits", msg.angle_min, msg.angle_increment, msg.range_min, msg.range_max
    )
    if len(ranges) == 0:
        raise RosDecodeError("scan has no ranges")
    if msg.angle_increment == 0 or not 0 <= msg.range_min < msg.range_max:
        raise RosDecodeError(
            f"scan has angle_increment {msg.angle_increment} and range_min/max "
            f"{msg.range_min}/{msg.range_max}"
        )
    return Scan(
        _time(msg.header.stamp),
        msg.angle_min,
        msg.angle_increment,
        msg.range_min,
        msg.range_max,
        ranges,
        msg.header.frame_id.strip("/"),
    )


def decode_odometry(payload: bytes) -> Odom:
    msg = _deserialize(payload, ODOMETRY)
    t = msg.twist.twist
    _finite("odometry twist", t.linear.x, t.angular.z)
    return Odom(_pose2d(msg.header, msg.pose.pose), t.linear.x, t.angular.z)


def decode_pose_stamped(payload: bytes) -> Pose2D:
    msg = _deserialize(payload, POSE_STAMPED)
    return _pose2d(msg.header, msg.pose)


def decode_pose_cov_stamped(payload: bytes) -> Pose2D:
    msg = _deserialize(payload, POSE_COV_STAMPED)
    return _pose2d(msg.header, msg.pose.pose)


def decode_twist(payload: bytes) -> Velocity:
    msg = _deserialize(payload, TWIST)
    _finite("twist", msg.linear.x, msg.angular.z)
    return Velocity(msg.linear.x, msg.angular.z)


def decode_image(payload: bytes) -> DepthImage:
    """A depth image in metres (16UC1 millimetres are scaled); other encodings are refused."""
    msg = _deserialize(payload, IMAGE)
    dtype = IMAGE_ENCODINGS.get(msg.encoding)
    if dtype is None:
        raise RosDecodeError(f"depth image encoding {msg.encoding!r} is not one of 32FC1, 16UC1")
    item = np.dtype(dtype).itemsize
    h, w = msg.height, msg.width
    if h == 0 or w == 0 or msg.step < w * item or len(msg.data) < h * msg.step:
        raise RosDecodeError(f"image {w}x{h}, step {msg.step}: {len(msg.data)} bytes of data")
    order = ">" if msg.is_bigendian else "<"
    rows = np.asarray(msg.data, dtype=np.uint8)[: h * msg.step].reshape(h, msg.step)
    pixels = rows[:, : w * item].copy().view(np.dtype(dtype).newbyteorder(order))
    depth = pixels.astype(np.float64)
    if msg.encoding == "16UC1":
        depth /= 1000.0
    return DepthImage(_time(msg.header.stamp), depth, msg.header.frame_id.strip("/"))


UNIT_QUATERNION_TOLERANCE = 1e-3  # |q| within this of 1 (float32 round trips stay inside)


def decode_camera_info(payload: bytes) -> CameraIntrinsics:
    """The camera's image size and pinhole; a zero or non-finite focal length, a principal
    point that is not finite or an empty image size is refused naming the frame."""
    msg = _deserialize(payload, CAMERA_INFO)
    frame = msg.header.frame_id.strip("/")
    k = np.asarray(msg.k, dtype=np.float64)
    fx, fy, cx, cy = float(k[0]), float(k[4]), float(k[2]), float(k[5])
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise RosDecodeError(
            f"camera_info of frame {frame!r}: focal length fx {fx}, fy {fy} and principal "
            f"point ({cx}, {cy}) must be finite, the focal lengths > 0"
        )
    if msg.width == 0 or msg.height == 0:
        raise RosDecodeError(f"camera_info of frame {frame!r}: image {msg.width}x{msg.height}")
    return CameraIntrinsics(
        _time(msg.header.stamp), frame, int(msg.width), int(msg.height), fx, fy, cx, cy
    )


def transform_problem(tf: Transform) -> str | None:
    """Why a transform is unusable (a NaN, a quaternion that is not a unit one, a frame
    that is its own parent), naming its frames; None if it is usable."""
    name = f"{tf.parent!r} -> {tf.child!r}"
    if not tf.child or not tf.parent:
        return f"transform {name}: an empty frame id"
    if tf.child == tf.parent:
        return f"transform {name}: a frame is its own parent"
    if not all(math.isfinite(v) for v in (*tf.translation, *tf.rotation)):
        return f"transform {name}: non-finite values {tf.translation} {tf.rotation}"
    norm = math.sqrt(sum(v * v for v in tf.rotation))
    if abs(norm - 1.0) > UNIT_QUATERNION_TOLERANCE:
        return f"transform {name}: rotation {tf.rotation} is not a unit quaternion (|q| {norm:.4g})"
    return None


def decode_transforms(payload: bytes) -> Transforms:
    """A TFMessage: each transform checked by `transform_problem`; the bad ones named in
    `refused`, the rest kept. A message with no transform at all is refused."""
    msg = _deserialize(payload, TF_MESSAGE)
    if not msg.transforms:
        raise RosDecodeError("TFMessage has no transforms")
    valid, refused = [], []
    for ts in msg.transforms:
        t, q = ts.transform.translation, ts.transform.rotation
        tf = Transform(
            ts.header.frame_id.strip("/"),
            ts.child_frame_id.strip("/"),
            (t.x, t.y, t.z),
            (q.x, q.y, q.z, q.w),
        )
        problem = transform_problem(tf)
        if problem is None:
            valid.append(tf)
        else:
            refused.append((tf.child, problem))
    return Transforms(tuple(valid), tuple(refused))


def decode_bumper(payload: bytes) -> Bumper:
    msg = _deserialize(payload, BUMPER_EVENT)
    if msg.bumper > 2 or msg.state > 1:
        raise RosDecodeError(f"bumper event bumper {msg.bumper}, state {msg.state}: not Kobuki's")
    return Bumper(int(msg.bumper), msg.state == 1)


def decode_path(payload: bytes) -> Plan:
    """A planned path: at least one pose, finite positions, every pose in the path's frame
    (a pose with an empty frame_id is taken as in it, as nav2's consumers do)."""
    msg = _deserialize(payload, PATH)
    frame = msg.header.frame_id.strip("/")
    if not msg.poses:
        raise RosDecodeError("path has no poses")
    points = np.array([(ps.pose.position.x, ps.pose.position.y) for ps in msg.poses])
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise RosDecodeError(f"path pose {bad} has a non-finite position: {points[bad].tolist()}")
    for i, ps in enumerate(msg.poses):
        own = ps.header.frame_id.strip("/")
        if own and own != frame:
            raise RosDecodeError(f"path pose {i} is in frame {own!r}, the path in {frame!r}")
    return Plan(_time(msg.header.stamp), frame, points)


DECODERS = {
    LASER_SCAN: decode_scan,
    ODOMETRY: decode_odometry,
    POSE_STAMPED: decode_pose_stamped,
    POSE_COV_STAMPED: decode_pose_cov_stamped,
    TWIST: decode_twist,
    IMAGE: decode_image,
    PATH: decode_path,
    CAMERA_INFO: decode_camera_info,
    TF_MESSAGE: decode_transforms,
    BUMPER_EVENT: decode_bumper,
}


def decode(payload: bytes, msgtype: str) -> object:
    """The checked record of `payload` as a `msgtype` message, or RosDecodeError."""
    return DECODERS[msgtype](payload)


# ----------------------------------------------------------------------------- attachments


def entity_gid(liveliness_key: str) -> bytes:
    """The 16-byte gid rmw_zenoh derives from an entity's liveliness key (module docstring)."""
    digest = xxhash.xxh3_128_intdigest(liveliness_key.encode())  # high64 << 64 | low64
    return digest.to_bytes(GID_SIZE, "little")  # low64 little-endian, then high64


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-sample attachment (see the module docstring)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"source gid must be {GID_SIZE} bytes, got {len(gid)}")
    body = (ext.Int64(sequence_number), ext.Int64(source_timestamp_ns), bytes(gid))
    return ext.z_serialize(body).to_bytes()


def decode_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, source gid) of an rmw_zenoh attachment."""
    try:
        seq, stamp, gid = ext.z_deserialize(
            tuple[ext.Int64, ext.Int64, bytes], zenoh.ZBytes(bytes(data))
        )
    except (ext.ZDeserializeError, TypeError, ValueError) as e:
        raise RosDecodeError(f"not an rmw_zenoh attachment: {e}") from None
    if len(gid) != GID_SIZE:
        raise RosDecodeError(f"attachment gid has {len(gid)} bytes, not {GID_SIZE}")
    return int(seq), int(stamp), bytes(gid)
