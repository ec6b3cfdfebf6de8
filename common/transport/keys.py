"""Every Zenoh key expression of a run, who publishes on it and who subscribes.

The table below is the one docs/architecture.md ("Zenoh keys") shows: the docs build reads it
from here.

All service traffic lives under ``sg/<run-id>/``; the robot side's ROS 2 topics are
bridged by zenoh-bridge-ros2dds under their ROS names (docs/robot.md).

| key expression                         | kind        | publisher / replier          | subscribers / queriers            | message (transport/messages.py) |
|----------------------------------------|-------------|------------------------------|-----------------------------------|------------------------------|
| ``sg/<run>/transitions/<actor>``       | put (BLOCK) | actor ``<actor>``            | replay                            | TransitionChunk              |
| ``sg/<run>/episodes/<actor>``          | put (BLOCK) | actor ``<actor>``            | learner (REINFORCE, on-policy)    | EpisodeMessage               |
| ``sg/<run>/replay/sample``             | queryable   | replay (replies)             | learner (``get`` with a timeout)  | SampleRequest → SampleReply  |
| ``sg/<run>/replay/priorities``         | put (BLOCK) | learner                      | replay                            | PriorityUpdate               |
| ``sg/<run>/replay/limiter``            | put (DROP)  | replay (every ~50 ms)        | actors (newest only: pacing, durable acks) | LimiterMessage      |
| ``sg/<run>/weights``                   | put, cached | learner (latest value kept)  | actors, evaluator (late joiners get it at once) | WeightsMessage |
| ``sg/<run>/eval``                      | put, cached | evaluator (latest value kept) | anyone (tests; status reads the evaluator's stats) | EvalMessage |
| ``sg/<run>/stats/<service>/<id>``      | put (DROP)  | every service                | ``sguide status``, viz, tests; evaluator (replay's: env steps); replay, learner (the experience others announce) | StatsMessage |
| ``sg/<run>/alive/<service>/<id>``      | liveliness  | every service (token)        | ``sguide status``, learner, tests | (token, no payload)          |
| ``sg/<run>/heartbeat/<service>/<id>``  | put (DROP)  | every service (its own thread) | ``sguide status``, ``sguide up`` (stuck services) | Heartbeat              |
| ``sg/<run>/status/<service>``          | queryable   | that service (replies)       | ``sguide status``                 | StatsMessage (reply)         |
| ``[<ns>/]scan``                        | ROS 2 topic | robot (bridge)               | robot-side actor                  | sensor_msgs/LaserScan, CDR   |
| ``[<ns>/]odom``                        | ROS 2 topic | robot (bridge)               | robot-side actor                  | nav_msgs/Odometry, CDR       |
| ``[<ns>/]goal_pose``                   | ROS 2 topic | operator / RViz (bridge)     | robot-side actor                  | geometry_msgs/PoseStamped    |
| ``[<ns>/]cmd_vel``                     | ROS 2 topic | robot-side actor             | robot (bridge)                    | geometry_msgs/Twist, CDR     |
| ``[<ns>/]amcl_pose``                   | ROS 2 topic | robot (AMCL, optional)       | robot-side actor                  | geometry_msgs/PoseWithCovarianceStamped |
| ``[<ns>/]camera/depth/image_raw``      | ROS 2 topic | robot (depth camera)         | robot-side actor (depth policies) | sensor_msgs/Image, CDR       |
| ``[<ns>/]camera/depth/camera_info``    | ROS 2 topic | robot (depth camera)         | robot-side actor (depth policies) | sensor_msgs/CameraInfo, CDR  |
| ``[<ns>/]tf_static``                   | ROS 2 topic, TRANSIENT_LOCAL | robot (robot_state_publisher) | robot-side actor (the laser's mount) | tf2_msgs/TFMessage |
| ``[<ns>/]events/bumper``               | ROS 2 topic | robot (Kobuki base; actor.ros_bumper_topic) | robot-side actor       | kobuki_ros_interfaces/BumperEvent |

The ROS 2 topics have two key formats (``--keys``): ``bridge`` (above: zenoh-bridge-ros2dds) and
``rmw-zenoh`` (ROS 2's native Zenoh middleware): ``<domain>/<name>/<dds type>/<RIHS01 hash>``
(`rmw_zenoh_topic`), plus a liveliness token per publisher / subscriber under ``@ros2_lv/``
(`rmw_zenoh_liveliness`), as ros2/rmw_zenoh's docs/design.md and
rmw_zenoh_cpp/src/detail/liveliness_utils.cpp lay them out; the QoS chunk of a token is
`rmw_zenoh_qos`'s.

``tf_static`` is TRANSIENT_LOCAL: the robot's publisher keeps its messages for subscribers
that join later. zenoh-bridge-ros2dds (since 1.5.1) and rmw_zenoh serve them from a zenoh-ext
AdvancedPublisher cache, which an AdvancedSubscriber with history reaches; older bridges
from a PublicationCache queryable on ``<key>/@ros2_pub_cache/<zid>``, older rmw_zenoh from
one on ``<zid>/<key>`` (`ros_cache_queries`).

``<run>``, ``<actor>``, ``<service>`` and ``<id>`` are single key chunks: letters, digits,
``_``, ``-`` and ``.`` only (no ``*``, ``$``, ``#``, ``?``, ``/``, spaces...). Passing
``None`` for a trailing id gives the wildcard that subscribes to all of them.
"""

from __future__ import annotations

import re

PREFIX = "sg"
_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")
MAX_CHUNK_LEN = 64
_RIHS01 = re.compile(r"RIHS01_[0-9a-f]{64}")

ROS_SCAN = "scan"
ROS_ODOM = "odom"
ROS_GOAL_POSE = "goal_pose"
ROS_CMD_VEL = "cmd_vel"
ROS_AMCL_POSE = "amcl_pose"
ROS_DEPTH_IMAGE = "camera/depth/image_raw"
ROS_PLAN = "plan"  # nav_msgs/Path: a global planner's path (nav2's planner_server publishes it)
ROS_CAMERA_INFO = "camera/depth/camera_info"  # the depth camera's intrinsics
ROS_TF_STATIC = "tf_static"  # the laser's (and camera's) mount on the base, TRANSIENT_LOCAL
ROS_BUMPER = "events/bumper"  # the Kobuki base's bumper events (kobuki_node's topic)
ROS_TOPICS = (
    ROS_SCAN, ROS_ODOM, ROS_GOAL_POSE, ROS_CMD_VEL, ROS_AMCL_POSE, ROS_DEPTH_IMAGE, ROS_PLAN,
    ROS_CAMERA_INFO, ROS_TF_STATIC, ROS_BUMPER,
)  # fmt: skip
# Bridges before 1.5.1 answer late joiners of a TRANSIENT_LOCAL topic from a PublicationCache
# queryable under this chunk (eclipse-zenoh/zenoh-plugin-ros2dds, lib.rs KE_PREFIX_PUB_CACHE).
BRIDGE_PUB_CACHE = "@ros2_pub_cache"
ROS_KEY_FORMATS = ("bridge", "rmw-zenoh")
RMW_ZENOH_ADMIN = "@ros2_lv"  # rmw_zenoh's liveliness admin space


class KeyExprError(ValueError):
    """A run id, service name or id that cannot be a Zenoh key chunk."""


def check_chunk(value: str | int, what: str) -> str:
    """`value` as one key chunk, or KeyExprError naming `what` and the bad characters."""
    if isinstance(value, bool) or not isinstance(value, (str, int)):
        raise KeyExprError(f"{what} must be a string or an integer, got {type(value).__name__}")
    text = str(value)
    if not text:
        raise KeyExprError(f"{what} must not be empty")
    if len(text) > MAX_CHUNK_LEN:
        raise KeyExprError(f"{what} {text[:20]!r}... is longer than {MAX_CHUNK_LEN} characters")
    if not _CHUNK.fullmatch(text) or text in (".", ".."):
        bad = sorted({c for c in text if not _CHUNK.fullmatch(c)})
        raise KeyExprError(
            f"{what} {text!r} is not a valid key chunk: use letters, digits, '_', '-', '.' "
            f"(offending characters: {''.join(bad) or text!r})"
        )
    return text


def _opt(value: str | int | None, what: str, wildcard: str = "*") -> str:
    return wildcard if value is None else check_chunk(value, what)


def prefix(run_id: str) -> str:
    """``sg/<run>``: everything of one run."""
    return f"{PREFIX}/{check_chunk(run_id, 'run id')}"


def transitions(run_id: str, actor: str | int | None = None) -> str:
    """Transition chunks of one actor (``None``: of all actors)."""
    return f"{prefix(run_id)}/transitions/{_opt(actor, 'actor id')}"


def episodes(run_id: str, actor: str | int | None = None) -> str:
    """Switch episodes of one actor (``None``: of all actors)."""
    return f"{prefix(run_id)}/episodes/{_opt(actor, 'actor id')}"


def replay_sample(run_id: str) -> str:
    """The replay's queryable: a SampleRequest in, a SampleReply out."""
    return f"{prefix(run_id)}/replay/sample"


def replay_priorities(run_id: str) -> str:
    """Priority updates from the learner to the replay."""
    return f"{prefix(run_id)}/replay/priorities"


def replay_limiter(run_id: str) -> str:
    """The replay's rate-limiter state, which actors pace their inserts by."""
    return f"{prefix(run_id)}/replay/limiter"


def weights(run_id: str) -> str:
    """The learner's latest weights (cached for late joiners)."""
    return f"{prefix(run_id)}/weights"


def eval_result(run_id: str) -> str:
    """The evaluator's DDPG-alone evaluation results (the newest cached for late joiners)."""
    return f"{prefix(run_id)}/eval"


def stats(run_id: str, service: str | None = None, id: str | int | None = None) -> str:
    """Stats of one service instance; ``None`` parts become wildcards."""
    if service is None:
        return f"{prefix(run_id)}/stats/**"
    return f"{prefix(run_id)}/stats/{check_chunk(service, 'service')}/{_opt(id, 'id')}"


def heartbeat(run_id: str, service: str | None = None, id: str | int | None = None) -> str:
    """Heartbeats of one service instance; ``None`` parts become wildcards."""
    if service is None:
        return f"{prefix(run_id)}/heartbeat/**"
    return f"{prefix(run_id)}/heartbeat/{check_chunk(service, 'service')}/{_opt(id, 'id')}"


def alive(run_id: str, service: str | None = None, id: str | int | None = None) -> str:
    """Liveliness token of one service instance; ``None`` parts become wildcards."""
    if service is None:
        return f"{prefix(run_id)}/alive/**"
    return f"{prefix(run_id)}/alive/{check_chunk(service, 'service')}/{_opt(id, 'id')}"


def status(run_id: str, service: str | None = None) -> str:
    """A service's status queryable (``None``: all services)."""
    return f"{prefix(run_id)}/status/{_opt(service, 'service')}"


def last_chunk(key: str) -> str:
    """The final chunk of a concrete key, e.g. the actor id of a transitions key."""
    return str(key).rsplit("/", 1)[-1]


def service_and_id(key: str) -> tuple[str, str]:
    """``(service, id)`` of a concrete stats / heartbeat / alive key."""
    parts = str(key).split("/")
    if len(parts) < 5 or parts[0] != PREFIX:
        raise KeyExprError(f"key {key!r} is not sg/<run>/<topic>/<service>/<id>")
    return parts[-2], parts[-1]


def ros_topic(name: str, namespace: str = "") -> str:
    """The bridge's key for a ROS 2 topic: ``/scan`` → ``scan``, namespace ``bot1`` → ``bot1/scan``."""
    topic = name.strip("/")
    ns = namespace.strip("/")
    parts = [p for p in ns.split("/") if p] + topic.split("/")
    for part in parts:
        check_chunk(part, f"ROS name part of {namespace!r}/{name!r}")
    return "/".join(parts)


def ros_name(name: str, namespace: str = "") -> str:
    """The fully qualified ROS name: ``scan`` in namespace ``bot1`` → ``/bot1/scan``."""
    return "/" + ros_topic(name, namespace)


def _mangle(name: str) -> str:
    """rmw_zenoh's mangling of a ROS name into one key chunk: ``/`` → ``%``."""
    return name.replace("/", "%") or "%"


def rmw_zenoh_topic(
    domain_id: int, name: str, namespace: str, dds_type: str, type_hash: str | None
) -> str:
    """rmw_zenoh's key of a topic: ``<domain>/<name without slashes>/<dds type>/<hash>``, e.g.
    ``0/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_…``; ``type_hash`` None is the
    wildcard a subscriber uses (any distribution's hash of the type)."""
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not 0 <= domain_id <= 232:
        raise KeyExprError(f"ROS domain id must be an integer in 0..232, got {domain_id!r}")
    if not dds_type or any(c in dds_type for c in "/*$#? "):
        raise KeyExprError(f"DDS type name {dds_type!r} is not a single key chunk")
    if type_hash is not None and not _RIHS01.fullmatch(type_hash):
        raise KeyExprError(f"type hash {type_hash!r} is not RIHS01_ and 64 hex digits")
    return f"{domain_id}/{ros_topic(name, namespace)}/{dds_type}/{type_hash or '*'}"


def rmw_zenoh_liveliness(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node: str,
    topic: tuple[str, str, str, str] | None = None,
) -> str:
    """rmw_zenoh's liveliness token of a node (``kind`` NN) or of a publisher / subscription
    (MP / MS, with ``topic`` = (ROS name, DDS type, type hash, QoS text)):
    ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>
    [/<topic>/<type>/<hash>/<qos>]``, every name mangled (``/`` → ``%``, empty → ``%``)."""
    if kind not in ("NN", "MP", "MS"):
        raise KeyExprError(f"rmw_zenoh entity kind {kind!r} is not one of NN, MP, MS")
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    parts = [RMW_ZENOH_ADMIN, str(domain_id), check_chunk(zid, "zenoh id")]
    parts += [str(int(node_id)), str(int(entity_id)), kind, "%", _mangle(ns), _mangle(node)]
    if topic is not None:
        name, dds_type, type_hash, qos = topic
        parts += [_mangle(ros_name(name, namespace)), dds_type, type_hash, qos]
    return "/".join(parts)


def rmw_zenoh_qos(reliable: bool, transient_local: bool, depth: int) -> str:
    """The QoS chunk of an rmw_zenoh liveliness token: ``<reliability>:<durability>:
    <history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``,
    six ``:``-separated parts, as ros2/rmw_zenoh's rmw_zenoh_cpp/src/detail/
    liveliness_utils.cpp writes it (`qos_to_keyexpr`) and parses it (`keyexpr_to_qos`:
    fewer than six parts, or a part with too few ``,`` fields, and the whole token is
    refused as "invalid qos keyexpr"). An empty field is rmw_zenoh's default
    (rmw_zenoh_cpp/src/detail/qos.cpp); the reliability (1 reliable, 2 best effort),
    durability (1 transient local, 2 volatile) and history (1 keep last) are written out,
    because qos.cpp's default durability changed (transient local, then volatile) and an
    explicit value reads the same under either. Deadline, lifespan and lease: infinite, the
    default in every version (empty fields)."""
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
        raise KeyExprError(f"QoS history depth must be a positive integer, got {depth!r}")
    reliability = 1 if reliable else 2
    durability = 1 if transient_local else 2
    return f"{reliability}:{durability}:1,{depth}:,:,:,,"


def ros_cache_queries(key: str, key_format: str) -> list[str]:
    """Selectors that reach the PublicationCache of an older publisher of a TRANSIENT_LOCAL
    topic whose subscriber key is `key` (module docstring): zenoh-bridge-ros2dds before
    1.5.1, ``<key>/@ros2_pub_cache/*`` (route_publisher.rs declares the cache's queryable
    on ``<key>/@ros2_pub_cache/<zid>``, route_subscriber.rs queries ``.../*``); rmw_zenoh
    before its AdvancedPublisher, ``*/<key>`` (rmw_publisher_data.cpp: queryable prefix =
    the session's zid; rmw_subscription_data.cpp queries ``*/<topic key>``)."""
    if key_format not in ROS_KEY_FORMATS:
        raise KeyExprError(f"key format {key_format!r} is not one of {ROS_KEY_FORMATS}")
    if key_format == "bridge":
        return [f"{key}/{BRIDGE_PUB_CACHE}/*"]
    return [f"*/{key}"]
