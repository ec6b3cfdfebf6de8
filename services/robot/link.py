"""ROS 2 topics on a Zenoh session, in either key format (common/transport/keys.py).

- ``bridge`` (zenoh-bridge-ros2dds): the key is the ROS name without its leading slash,
  under the namespace (``bot1/scan``); a plain put of the CDR payload.
- ``rmw-zenoh`` (ROS 2 Jazzy's native middleware; ros2/rmw_zenoh docs/design.md and
  rmw_zenoh_cpp/src/detail/liveliness_utils.cpp, attachment_helpers.cpp): the key is
  ``<domain>/<name>/<dds type>/<RIHS01 hash>``; every sample carries the attachment
  (sequence number, source timestamp, source gid: common/transport/ros2.py); the node and
  each publisher / subscription hold a liveliness token under ``@ros2_lv/<domain>/…``, so
  ``ros2 node list`` / ``ros2 topic echo`` on the robot see this process. Subscribers take
  any hash of the type (a wildcard: another distribution's hash of the same message) and
  listen on every type of the name, so a topic of the wrong type is told apart by its key.
  The entity gid is rmw_zenoh's: XXH3-128 of the entity's liveliness key (`r.entity_gid`).
  Each token's QoS chunk is the one the robot's own nodes use on that topic (`TOPIC_QOS`,
  written by keys.rmw_zenoh_qos in the grammar rmw_zenoh's parser accepts).

TRANSIENT_LOCAL topics (``tf_static``): published through a zenoh-ext AdvancedPublisher
with a cache and publisher detection, as zenoh-bridge-ros2dds (1.5.1 on,
zenoh-plugin-ros2dds/src/route_publisher.rs) and rmw_zenoh (rmw_publisher_data.cpp) do;
received through an AdvancedSubscriber with history and late-publisher detection (the
bridge's route_subscriber.rs), plus one query of the older PublicationCache queryables
(keys.ros_cache_queries) at subscription and on `requery`, so a late joiner gets what an
older bridge or rmw_zenoh cached.

Receiving never raises: a payload that does not decode (common.transport.ros2.decode),
arrives on a key of another type or fails the receiver's own check is dropped, counted by
reason and logged with its key (messages.Rejects); the last such error is kept for the
start-up report.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import zenoh
from zenoh import ext

from sguide.common.transport import bus, keys
from sguide.common.transport import ros2 as r
from sguide.common.transport.messages import Rejects

NODE_ID = 0
# (reliable, transient local, history depth) of each topic as the robot's own nodes declare
# it: sensors rclcpp's SensorDataQoS (best effort, volatile, keep last 5); tf_static tf2's
# StaticListenerQoS / StaticBroadcasterQoS (reliable, transient local, keep last 100);
# commands, goals and the rest rclcpp's default (reliable, volatile, keep last 10).
SENSOR_QOS = (False, False, 5)
DEFAULT_QOS = (True, False, 10)
TOPIC_QOS = {
    keys.ROS_SCAN: SENSOR_QOS,
    keys.ROS_ODOM: SENSOR_QOS,
    keys.ROS_DEPTH_IMAGE: SENSOR_QOS,
    keys.ROS_CAMERA_INFO: SENSOR_QOS,
    keys.ROS_TF_STATIC: (True, True, 100),
}
TRANSIENT_LOCAL_TOPICS = tuple(t for t, q in TOPIC_QOS.items() if q[1])
# Samples a subscription keeps, newest only. The actor drains them every few ms (a poll
# takes the newest valid one), so the size costs nothing in steady state; it bounds a burst
# of bad messages that are each seen and counted rather than overwritten unseen. `sguide
# bench fuzz` sends windows of a quarter of it: at 8 (2 per round trip of its stats), its
# 10,000 per topic would take about four times as long.
SUBSCRIBER_RING = 32


@dataclass
class LinkConfig:
    key_format: str = "bridge"  # bridge | rmw-zenoh
    namespace: str = ""
    domain_id: int = 0
    node: str = "sguide_actor"

    def check(self) -> None:
        if self.key_format not in keys.ROS_KEY_FORMATS:
            raise ValueError(
                f"--keys {self.key_format!r} is not one of {', '.join(keys.ROS_KEY_FORMATS)}"
            )
        keys.ros_topic("x", self.namespace)  # a bad namespace is refused by name


class RosLink:
    """Publishers and subscribers of ROS 2 topics on one session."""

    def __init__(self, session: zenoh.Session, cfg: LinkConfig, logger: logging.Logger) -> None:
        cfg.check()
        self.session, self.cfg, self.logger = session, cfg, logger
        self.rejects = Rejects("ros2", logger=logger)
        self._ids = itertools.count(1)
        self._tokens: list = []
        self.zid = str(session.info.zid())
        if self.rmw:
            node = keys.rmw_zenoh_liveliness(
                cfg.domain_id, self.zid, NODE_ID, NODE_ID, "NN", cfg.namespace, cfg.node
            )
            self._tokens.append(bus.declare_token(session, node))

    @property
    def rmw(self) -> bool:
        return self.cfg.key_format == "rmw-zenoh"

    def key(self, topic: str, msgtype: str, any_type: bool = False) -> str:
        """The key of `topic` (a subscriber's: any hash, with `any_type` any type too)."""
        c = self.cfg
        if not self.rmw:
            return keys.ros_topic(topic, c.namespace)
        if any_type:
            return f"{c.domain_id}/{keys.ros_topic(topic, c.namespace)}/*/*"
        return keys.rmw_zenoh_topic(
            c.domain_id, topic, c.namespace, r.dds_type_name(msgtype), r.type_hash(msgtype)
        )

    def _token(self, kind: str, topic: str, msgtype: str) -> bytes:
        """Declare the entity's liveliness token (rmw-zenoh); its gid."""
        c = self.cfg
        qos = keys.rmw_zenoh_qos(*TOPIC_QOS.get(topic, DEFAULT_QOS))
        token = keys.rmw_zenoh_liveliness(
            c.domain_id,
            self.zid,
            NODE_ID,
            next(self._ids),
            kind,
            c.namespace,
            c.node,
            (topic, r.dds_type_name(msgtype), r.type_hash(msgtype), qos),
        )
        self._tokens.append(bus.declare_token(self.session, token))
        return r.entity_gid(token)

    def publisher(self, topic: str, msgtype: str) -> RosPublisher:
        """A publisher of `topic`; a TRANSIENT_LOCAL topic's keeps its last messages for
        late joiners (module docstring)."""
        gid = self._token("MP", topic, msgtype) if self.rmw else b""
        key = self.key(topic, msgtype)
        if topic in TRANSIENT_LOCAL_TOPICS:
            pub = ext.declare_advanced_publisher(
                self.session,
                key,
                cache=ext.CacheConfig(TOPIC_QOS[topic][2]),
                publisher_detection=True,
            )
        else:
            pub = bus.declare_publisher(self.session, key, block=False, express=True)
        return RosPublisher(key, pub, gid)

    def subscriber(
        self,
        topic: str,
        msgtype: str,
        capacity: int = SUBSCRIBER_RING,
        check: Callable[[object], str | None] | None = None,
    ) -> RosSubscriber:
        """Its newest messages, decoded; `check(msg)`: why a decoded one is refused, or None."""
        if self.rmw:
            self._token("MS", topic, msgtype)
        key = self.key(topic, msgtype, any_type=True)
        if topic in TRANSIENT_LOCAL_TOPICS:
            inbox = bus.Inbox.history(self.session, key, capacity=capacity)
        else:
            inbox = bus.Inbox.subscribe(self.session, key, capacity=capacity, latest_only=True)
        expected = r.dds_type_name(msgtype) if self.rmw else None
        sub = RosSubscriber(key, msgtype, inbox, self.rejects, expected, check)
        if topic in TRANSIENT_LOCAL_TOPICS:
            sub.cache_queries = keys.ros_cache_queries(key, self.cfg.key_format)
            sub.session = self.session
            sub.requery()
        return sub

    def close(self) -> None:
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()


@dataclass
class RosPublisher:
    key: str
    _pub: zenoh.Publisher
    gid: bytes  # empty: no attachments (bridge keys)
    sent: int = 0

    def put(self, payload: bytes) -> None:
        self.sent += 1
        if self.gid:
            attachment = r.encode_attachment(self.sent, time.time_ns(), self.gid)
            self._pub.put(payload, attachment=attachment)
        else:
            self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()


def decode_checked(
    payload: bytes, msgtype: str, check: Callable[[object], str | None] | None
) -> object:
    """A subscription's message: decoded (common.transport.ros2.decode) and passed by the
    receiver's `check`; RosDecodeError naming the problem otherwise (`sguide bench fuzz`
    tells valid mutations by it too)."""
    msg = r.decode(payload, msgtype)
    problem = check(msg) if check is not None else None
    if problem:
        raise r.RosDecodeError(problem)
    return msg


@dataclass
class RosSubscriber:
    """Decoded messages of one topic; `poll` returns the newest valid one (or None). Every
    message that does not decode or fails `check` is rejected (counted), in whatever batch."""

    key: str
    msgtype: str
    inbox: bus.Inbox
    rejects: Rejects
    dds_type: str | None  # rmw-zenoh: the type chunk a sample's key must carry
    # the receiver's own checks of a decoded message (each one, not just a poll's newest)
    check: Callable[[object], str | None] | None = None
    received: int = 0
    dropped: int = 0
    wrong_type: str = ""  # the last wrong message type seen (for a clear error)
    last_error: str = ""
    cache_queries: list[str] = field(default_factory=list)  # TRANSIENT_LOCAL: older caches
    session: zenoh.Session | None = None

    def _decode(self, key: str, payload: bytes) -> object | None:
        if self.dds_type is not None:
            parts = key.split("/")
            if len(parts) < 3 or parts[-2] != self.dds_type:
                got = parts[-2] if len(parts) >= 3 else "?"
                return self.reject(key, f"wrong message type: expected {self.msgtype}, got {got}")
        try:
            return decode_checked(payload, self.msgtype, self.check)
        except r.RosDecodeError as e:
            return self.reject(key, str(e))

    def reject(self, key: str, problem: str) -> None:
        self.dropped += 1
        self.last_error = problem
        if problem.startswith("wrong message type"):
            self.wrong_type = problem
        self.rejects.add(problem.split(":")[0], sender=key, detail=problem)
        return None

    def poll(self) -> object | None:
        """The newest valid message since the last poll (None: none)."""
        every = self.poll_all()
        return every[-1] if every else None

    def poll_all(self) -> list:
        """Every valid message since the last poll, oldest first (tf_static: each matters)."""
        taken = []
        for key, payload in self.inbox.drain():
            msg = self._decode(key, payload)
            if msg is not None:
                self.received += 1
                taken.append(msg)
        return taken

    def requery(self) -> None:
        """Ask the older PublicationCache queryables again (a TRANSIENT_LOCAL topic whose
        publisher came later); their replies arrive with the subscription's samples."""
        for selector in self.cache_queries:
            self.inbox.query_into(self.session, selector)

    def close(self) -> None:
        self.inbox.close()
