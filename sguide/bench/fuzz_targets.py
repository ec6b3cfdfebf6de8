"""What `sguide bench fuzz` (sguide/bench/fuzz.py) sends mutations to: each key a service
subscribes to or answers, and each ROS 2 topic of a robot actor, as a `Target` with a valid
message of its kind, the project's decoder for it, and who counts its rejects.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sguide.bench.mutate import CdrMutator
from sguide.common.transport import keys
from sguide.common.transport import messages as m
from sguide.common.transport import ros2 as r
from sguide.services.actor.transport import LIMITER_RING
from sguide.services.robot.inputs import refusal
from sguide.services.robot.link import SUBSCRIBER_RING, decode_checked
from sguide.services.weights import WEIGHTS_RING

FUZZ_ACTOR = 9999  # an actor id no real actor of the stack has
KEY_NAMES = ("transitions", "episodes", "priorities", "sample", "weights", "limiter")
# The robot actor's subscriptions (services/robot/inputs.py): the depth image too, which a
# laser actor watches to tell a wrong sensor apart.
ROS_TOPICS = {
    "ros_scan": (keys.ROS_SCAN, r.LASER_SCAN),
    "ros_odom": (keys.ROS_ODOM, r.ODOMETRY),
    "ros_goal_pose": (keys.ROS_GOAL_POSE, r.POSE_STAMPED),
    "ros_amcl_pose": (keys.ROS_AMCL_POSE, r.POSE_COV_STAMPED),
    "ros_depth_image": (keys.ROS_DEPTH_IMAGE, r.IMAGE),
}
ROS_KEY_NAMES = tuple(ROS_TOPICS)
# ... to a robot actor's subscription (latest-only, services/robot/link.py): a quarter of
# its ring, as robot-sim keeps publishing on every key (odom at 25 Hz: 24 slots are ~1 s).
WINDOW_ROS = SUBSCRIBER_RING // 4
WINDOW_QUEUED = 256  # uncounted messages in flight to a FIFO subscriber / queryable
# ... to a latest-only one: half its ring (real messages arrive there too).
WINDOW_WEIGHTS = WEIGHTS_RING // 2
WINDOW_LIMITER = LIMITER_RING // 2


@dataclass
class Target:
    """One key: a valid message, the project's decoder for it, and who counts its rejects:
    (service, counter) -- every live instance of that service must count each one."""

    name: str
    key: str
    valid: bytes
    decode: Callable[[bytes], Any]
    counters: list[tuple[str, str]]
    window: int
    latest_only: bool = False  # its receivers keep only the newest few (a ring)
    query: bool = False  # a `get` with the payload instead of a put
    robot: bool = False  # counted by the robot actor alone (the others: by all but it)
    mutator: Callable[[int], Any] | None = None  # seed -> a mutator (default: `Mutator`)
    invalid: tuple[type[Exception], ...] = (m.MessageError,)  # what `decode` raises: rejected


def targets(run_id: str, obs_dim: int) -> list[Target]:
    """The keys services subscribe to or answer, each with a valid message of its kind."""
    rng = np.random.default_rng(0)
    n = 8
    f32 = np.float32
    batch = m.TransitionBatch(
        rng.standard_normal((n, obs_dim)).astype(f32),
        rng.uniform(-1, 1, (n, 2)).astype(f32),
        rng.standard_normal(n).astype(f32),
        rng.standard_normal((n, obs_dim)).astype(f32),
        np.zeros(n, f32),
        np.full(n, 0.97, f32),
        rng.integers(0, 3, n).astype(np.int8),
    )
    chunk = m.TransitionChunk(FUZZ_ACTOR, 0, 0, 0, batch, np.ones(n, f32), incarnation=1)
    episode = m.EpisodeMessage(
        FUZZ_ACTOR,
        0,
        0,
        m.SwitchEpisode(
            rng.standard_normal((4, obs_dim)).astype(f32),
            np.array([0, 1, 2, 0], np.int8),
            np.ones(4, f32),
            1.0,
            "reach",
        ),
    )
    idx = np.arange(n, dtype=np.int64)
    # Two updates' priorities in one message, a query for two batches: the mutations reach
    # the batching fields too (`updates`, `batches`).
    prio = m.PriorityUpdate(idx, idx.copy(), np.ones(n, f32), step=1, updates=2)
    weights = m.WeightsMessage(1, 1, time.time(), {"w": np.ones((2, 3), f32)}, generation=0)
    limiter = m.LimiterMessage(
        1, time.time(), 100, 10.0, 1.0, 100.0, 50, 1, 10.0, {"0": 10}, 1, {"0-1": 1}
    )
    actor = [("actor", "weights_rejected")]
    return [
        Target(
            "transitions",
            keys.transitions(run_id, FUZZ_ACTOR),
            m.encode(chunk),
            lambda p: m.decode_transition_chunk(p, obs_dim=obs_dim),
            [("replay", "rejected")],
            WINDOW_QUEUED,
        ),
        Target(
            "episodes",
            keys.episodes(run_id, FUZZ_ACTOR),
            m.encode(episode),
            lambda p: m.decode_episode(p, obs_dim=obs_dim),
            [("learner", "rejected")],
            WINDOW_QUEUED,
        ),
        Target(
            "priorities",
            keys.replay_priorities(run_id),
            m.encode(prio),
            m.decode_priority_update,
            [("replay", "rejected")],
            WINDOW_QUEUED,
        ),
        Target(
            "sample",
            keys.replay_sample(run_id),
            m.encode(m.SampleRequest(32, 1, batches=2)),
            m.decode_sample_request,
            [("replay", "rejected")],
            32,
            query=True,
        ),
        Target(
            "weights",
            keys.weights(run_id),
            m.encode(weights),
            m.decode_weights,
            [*actor, ("evaluator", "weights_rejected")],
            WINDOW_WEIGHTS,
            latest_only=True,
        ),
        Target(
            "limiter",
            keys.replay_limiter(run_id),
            m.encode(limiter),
            m.decode_limiter,
            [("actor", "limiter_rejected")],
            WINDOW_LIMITER,
            latest_only=True,
        ),
    ]


def ros_targets() -> list[Target]:
    """The robot actor's ROS 2 subscriptions (bridge keys, no namespace: robot-sim's), each
    with a valid CDR message of its type, made by the project's encoders; the mutations
    add another type's valid message and the type's own bad cases. Valid is what the actor
    takes: it decodes (common/transport/ros2.py) and passes its `refusal` checks."""
    t, f32 = time.time(), np.float32
    inc = 2 * math.pi / 360
    valid = {
        keys.ROS_SCAN: r.encode_scan(t, "laser", -math.pi, inc, 0.12, 3.5, np.full(360, 2.0)),
        keys.ROS_ODOM: r.encode_odometry(t, 1.0, 2.0, 0.3, 0.1, 0.2),
        keys.ROS_GOAL_POSE: r.encode_pose_stamped(t, "odom", 1.5, 0.5),
        keys.ROS_AMCL_POSE: r.encode_pose_cov_stamped(t, "map", 1.0, 1.0, 0.2),
        keys.ROS_DEPTH_IMAGE: r.encode_image(t, "camera", np.ones((6, 8), f32), "32FC1"),
    }
    nan, inf = float("nan"), float("inf")
    bad_fields = {
        keys.ROS_SCAN: [
            r.encode_scan(t, "laser", -math.pi, 0.0, 0.12, 3.5, np.full(360, 2.0)),
            r.encode_scan(t, "laser", -math.pi, inc, 3.5, 0.12, np.full(360, 2.0)),
            r.encode_scan(t, "laser", nan, inc, 0.12, 3.5, np.full(360, 2.0)),
            r.encode_scan(t, "laser", -math.pi, inc, 0.12, inf, np.full(360, 2.0)),
            r.encode_scan(t, "laser", -math.pi, inc, 0.12, 3.5, np.zeros(0)),
        ],
        keys.ROS_ODOM: [
            r.encode_odometry(t, nan, 2.0, 0.3, 0.1, 0.2),
            r.encode_odometry(t, 1.0, 2.0, nan, 0.1, 0.2),
            r.encode_odometry(t, 1.0, 2.0, 0.3, inf, 0.2),
            r.encode_odometry(t, 1.0, 2.0, 0.3, 0.1, -inf),
        ],
        keys.ROS_GOAL_POSE: [
            r.encode_pose_stamped(t, "base_link", 1.5, 0.5),
            r.encode_pose_stamped(t, "", 1.5, 0.5),
            r.encode_pose_stamped(t, "odom", nan, 0.5),
            r.encode_pose_stamped(t, "map", 1.5, inf),
        ],
        keys.ROS_AMCL_POSE: [
            r.encode_pose_cov_stamped(t, "odom", 1.0, 1.0, 0.2),
            r.encode_pose_cov_stamped(t, "map", inf, 1.0, 0.2),
            r.encode_pose_cov_stamped(t, "map", 1.0, 1.0, nan),
        ],
        keys.ROS_DEPTH_IMAGE: [
            r.encode_image(t, "camera", np.ones((0, 8), f32), "32FC1"),
            r.encode_image(t, "camera", np.ones((6, 0), f32), "32FC1"),
        ],
    }
    twist = r.encode_twist(0.1, 0.2)  # the actor's own output type, on one of its inputs

    def check(topic: str, msgtype: str) -> Callable[[bytes], Any]:
        return lambda payload: decode_checked(payload, msgtype, lambda msg: refusal(topic, msg))

    def mutator(topic: str) -> Callable[[int], CdrMutator]:
        others = [v for k, v in valid.items() if k != topic] + [twist]
        return lambda seed: CdrMutator(valid[topic], seed, others, bad_fields[topic])

    return [
        Target(
            name,
            keys.ros_topic(topic),
            valid[topic],
            check(topic, msgtype),
            [("actor", m.ros_rejected_stat(topic))],
            WINDOW_ROS,
            latest_only=True,
            robot=True,
            mutator=mutator(topic),
            invalid=(r.RosDecodeError,),
        )
        for name, (topic, msgtype) in ROS_TOPICS.items()
    ]
