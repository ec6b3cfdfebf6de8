"""The services' sections: how a service opens its Zenoh session (bus), the router, the
replay and learner services, the actor (the sim or a robot over ROS 2), the evaluator,
`sguide up`'s watch over the stack, and the Rerun view (viz).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from sguide.common.config.fields import at_least, in_range, non_negative, one_of, positive
from sguide.common.config.fields import config_field as _f
from sguide.common.transport.keys import ROS_KEY_FORMATS


def device_name(value: Any) -> str | None:
    """A torch device name the learner accepts (learner.device); whether it exists is
    checked when the learner starts (services/learner/learner.py `resolve_device`)."""
    if value in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:[0-9]+", value):
        return None
    return "must be auto, cpu, cuda or cuda:N"


def laser_mount_problem(value: Any) -> str | None:
    """actor.ros_laser_mount: empty, or what common/mount.py `LaserMount.parse` takes."""
    from sguide.common.mount import LaserMount  # numpy only; the config module stays light

    if not isinstance(value, str):
        return 'must be a string "x y yaw [roll]"'
    try:
        LaserMount.parse(value) if value.strip() else None
    except ValueError as e:
        return f'must be "x y yaw [roll]" ({e})'
    return None


@dataclass
class BusConfig:
    """How a service opens its Zenoh session."""

    run_id: str = _f("default", "Run id: every key lives under sg/<run-id>/.")
    mode: str = _f(
        "client",
        "Zenoh mode of services: client | peer | router.",
        check=one_of("client", "peer", "router"),
    )
    connect: list = _f(["tcp/127.0.0.1:7447"], "Endpoints to connect to.")
    listen: list = _f([], "Endpoints to listen on.")
    multicast_scouting: bool = _f(False, "Zenoh multicast scouting (off: explicit endpoints only).")
    connect_timeout_ms: int = _f(-1, "Zenoh connect/timeout_ms (-1 waits for the router).")
    shared_memory: bool = _f(True, "Use Zenoh shared memory on one machine.")
    credentials: str = _f(
        "",
        "Zenoh client config file (JSON5) with this role's user and password, as `sguide up "
        "--secure` writes to runs/<run-id>/secrets/<role>.json5 (empty: none).",
    )


@dataclass
class RouterConfig:
    """`sguide router`."""

    listen: list = _f(["tcp/127.0.0.1:7447"], "Endpoints the router listens on.")
    connect: list = _f([], "Other routers to mesh with (each retried in the background until up).")
    multicast_scouting: bool = _f(False, "Zenoh multicast scouting (off: explicit endpoints only).")
    connect_timeout_ms: int = _f(
        1000,
        "How long start-up waits for the `connect` routers before going on; must be > 0.",
        check=positive,
        why="zenoh 1.10 retries unreachable routers in the background only when it is > 0.",
    )


@dataclass
class ReplayServiceConfig:
    """`sguide replay`."""

    samples_per_insert: float = _f(
        1.0,
        "Rate limit R, in learner updates (sampled batches of ddpg.batch_size transitions) per "
        "inserted transition; 1.0 = the paper's one update per env step. Sampling is allowed "
        "while updates sampled + request <= R*(inserted - replay.min_size) + error_buffer. "
        "Inserts are never refused; actors with actor.throttle pace themselves so that "
        "R*(inserted - replay.min_size) - sampled stays <= error_buffer.",
        check=positive,
        why="The limiter is Reverb's SampleToInsertRatio. Refusing no insert loses nothing; "
        "the actors' pacing keeps the data from outrunning the learner.",
    )
    error_buffer: float = _f(
        200.0,
        "Slack of the rate limiter, in updates (>= 1), on both sides: the learner may run this "
        "far ahead of the data, and throttled actors keep the data within this far ahead of "
        "the learner. Keep 2*error_buffer >= R * actors * actor.chunk.",
        check=at_least(1),
        why="Below that the learner keeps waiting on the actors' partial chunks: 200 suits up "
        "to 8 actors of the default chunk of 50.",
    )
    limiter_every_s: float = _f(
        0.05,
        "Seconds between publications of the limiter state on sg/<run>/replay/limiter (the "
        "actors pace themselves by it).",
        check=positive,
    )
    checkpoint_every_s: float = _f(
        60.0, "Seconds between replay checkpoints (0: only on shutdown).", check=non_negative
    )
    log_sync_s: float = _f(
        0.2,
        "Seconds between fsyncs of the chunk log (<run dir>/replay/log-*.bin, every accepted "
        "chunk since the last checkpoint); a chunk is acknowledged to its actor as durable once "
        "synced, and replayed from the log after a crash.",
        check=positive,
    )
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)
    inbox: int = _f(
        1024,
        "Transition chunks zenoh queues for the replay before back-pressure reaches actors.",
        check=positive,
    )


@dataclass
class LearnerServiceConfig:
    """`sguide learner`."""

    broadcast_every: int = _f(
        100, "Updates between weight broadcasts (version = learner step).", check=positive
    )
    prefetch: int = _f(
        4, "Sample requests kept in flight to the replay (and batches queued).", check=positive
    )
    batches_per_request: int = _f(
        4,
        "Batches asked for in one sample request; the replay sends up to that many in one "
        "reply (fewer if its rate limiter allows fewer now), fed to the updates one by one. "
        "1: one batch per request. At most messages.MAX_SAMPLE_BATCHES (64; checked when the "
        "learner starts); fewer where a reply would pass the message limits (rows, bytes).",
        check=positive,
    )
    priority_batches: int = _f(
        4,
        "Updates whose new priorities go to the replay in one message (always sent before "
        "a checkpoint, while no batch is waiting, and at shutdown). 1: one message per "
        "update. Fewer where a message would pass the message limits (rows, bytes).",
        check=positive,
    )
    checkpoint_every: int = _f(
        5000, "Updates between learner checkpoints (also written on shutdown).", check=positive
    )
    policy_every: int = _f(
        1000, "Updates between writes of <run dir>/policy.safetensors.", check=positive
    )
    sample_timeout_s: float = _f(
        2.0, "Timeout of one sample request to the replay, seconds.", check=positive
    )
    backoff_s: float = _f(
        0.02,
        "Pause before asking again after a not-ready or rate-limited reply "
        "(doubling while refused, up to 16x).",
        check=positive,
    )
    recent_episodes: int = _f(
        100, "Actor episodes in mean_return / success_rate / weight_lag_mean.", check=positive
    )
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)
    device: str = _f(
        "auto",
        "Where the learner's nets, optimiser state and batches live (sguide learner and "
        "sguide train): auto (cuda if torch sees a GPU and ddpg.batch_size >= 256, else cpu) "
        "| cpu | cuda | cuda:N. The fused engine is CPU-only, so on cuda ddpg.impl = auto "
        "means plain. Weights, checkpoints and priorities are CPU data on either.",
        check=device_name,
        why="At small batches the fused one-core engine is faster than a GPU.",
    )


@dataclass
class ActorServiceConfig:
    """`sguide actor`."""

    id: int = _f(0, "Actor id, unique in a run (--id overrides).", check=non_negative)
    chunk: int = _f(50, "Transitions per published chunk.", check=positive)
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)
    source: str = _f(
        "sim", "sim | ros2: where observations come from.", check=one_of("sim", "ros2")
    )
    ros_namespace: str = _f("", "ROS 2 bridge namespace prefix (e.g. bot1).")
    ros_keys: str = _f(
        "bridge",
        "ROS 2 key format: bridge (zenoh-bridge-ros2dds) | rmw-zenoh (ROS 2's Zenoh middleware).",
        check=one_of(*ROS_KEY_FORMATS),
    )
    ros_domain_id: int = _f(0, "ROS_DOMAIN_ID of the robot (rmw-zenoh keys).", check=non_negative)
    ros_watchdog_s: float = _f(
        0.3, "No scan or no odometry for this long: the robot is stopped.", check=positive
    )
    ros_estop_m: float = _f(
        0.05,
        "Emergency stop (the robot-side actor): the gap, metres, kept free ahead of the base's "
        "front edge along its path (a corridor as wide as the base, from the scan in the base "
        "frame). Forward speed is capped at (free way - this) / (2 control periods); below "
        "sim.v_min it is 0 and the robot turns in place toward the open side until the way "
        "ahead is free.",
        check=non_negative,
        why="The cap lets the base stop before the gap closes, and turning never moves a round "
        "base closer: nearness never stalls the robot and never ends an episode.",
    )
    ros_contact_margin_m: float = _f(
        0.0,
        "Contact (ends an episode as a crash, the robot stops): a scan return within the "
        "base's radius + this, metres, from its centre (0: touching, the sim's crash rule). "
        "Not used when actor.ros_bumper_topic is set: the bumper tells contact then.",
        check=in_range(0.0, 0.2),
    )
    ros_bumper_topic: str = _f(
        "",
        "The base's bumper events (kobuki_ros_interfaces/BumperEvent), e.g. events/bumper "
        "(a Kobuki's kobuki_node; sguide robot-sim publishes it): a press is a contact. Empty: "
        "contact from the scan (actor.ros_contact_margin_m).",
    )
    ros_laser_mount: str = _f(
        "",
        'The laser\'s pose on the base, "x y yaw [roll]" (metres, radians; roll 0 upright, '
        "pi upside down): overrides tf_static. Empty: from tf_static (base_link or "
        "base_footprint -> the scan's frame_id), the identity (one warning) where it has none.",
        check=laser_mount_problem,
    )
    ros_frames_wait_s: float = _f(
        2.0,
        "At start, seconds to wait for tf_static's transform of the scan's frame (and a depth "
        "camera's camera_info) before taking the laser at the centre (the camera at the "
        "policy's field of view), with a warning.",
        check=non_negative,
    )
    ros_bump_margin_m: float = _f(
        0.05,
        "--live only (training on the robot): a range below robot radius + this margin, "
        "metres, is a bump that ends the episode as a crash (the training signal).",
        check=non_negative,
    )
    weights_wait_s: float = _f(
        2.0,
        "At start, seconds to wait for the learner's weights before acting with locally "
        "initialised ones (version 0, seeded like the learner's); never waited for afterwards.",
        check=non_negative,
    )
    replay_wait_s: float = _f(
        10.0,
        "At start, seconds to wait for a subscriber of the actor's transitions (the replay) "
        "before stepping, so the first chunks are not sent to nobody.",
        check=non_negative,
    )
    recent_episodes: int = _f(100, "Episodes in the actor's success_rate.", check=positive)
    throttle: bool = _f(
        True,
        "Pace env steps to the replay's rate limiter (sg/<run>/replay/limiter): wait, before a "
        "step, while this actor's share of the insert allowance is used up (weights are never "
        "waited for). Off: step flat out.",
        why="So the data does not outrun the learner.",
    )
    limiter_stale_s: float = _f(
        2.0,
        "With throttle on: when no limiter message has arrived for this many seconds (no "
        "replay yet, or it is down), step unthrottled; the data can then outrun the learner, "
        "nothing is lost.",
        check=non_negative,
    )
    outbox_chunks: int = _f(
        400,
        "Sent chunks kept until the replay says they are durable (in its log or checkpoint), "
        "to be sent again after a replay or router restart. A full outbox pauses the actor "
        "(nothing is dropped).",
        check=positive,
    )
    resend_after_s: float = _f(
        2.0,
        "Send a chunk again when the replay has not acknowledged it this long after it was sent "
        "and its durable point has not moved for this long (times 2 per fruitless round, at "
        "most 16) while the actor heard from it.",
        check=positive,
        why="Acks come within a log sync: a chunk unacknowledged this long, with the replay's "
        "durable point standing still, was lost in flight (a router outage). A point that moves "
        "means the chunks behind it are still arriving: sending them again then would only "
        "queue copies ahead of them on a slow link.",
    )
    deliver_s: float = _f(
        600.0,
        "With its step budget (--steps) done, at most this many seconds to wait for the replay "
        "to acknowledge every sent chunk before exiting (sending again what was lost: a router "
        "or replay restart, a replay that started late). What is still unacknowledged then "
        "stays in the outbox folder for the next process of this actor id. 0: do not wait.",
        check=non_negative,
    )
    drain_s: float = _f(
        3.0,
        "At exit, seconds to wait for the replay to acknowledge the last chunks as durable.",
        check=non_negative,
    )


@dataclass
class EvaluatorConfig:
    """`sguide evaluator`: DDPG-alone evaluation of the learner's weights beside the stack
    (goals: train.eval_episodes from train.eval_seed, the set `sguide train` uses)."""

    eval_every: int = _f(
        10_000,
        "Learner updates between evaluations: the newest weights are evaluated once their step "
        "passes the next multiple of this (after a slow evaluation, only the newest).",
        check=positive,
    )
    nice: int = _f(
        10,
        "Niceness the evaluator process adds to itself at start (0-19).",
        check=in_range(0, 19),
        why="On a shared machine its evaluations then yield the CPU to the learner and the actors.",
    )
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)


@dataclass
class UpConfig:
    """`sguide up`: how it keeps the stack it runs alive."""

    stuck_s: float = _f(
        120.0,
        "A service whose main loop has not moved for this many seconds (its heartbeats say "
        "so, or they stopped) is restarted through supervisord (SIGKILL, then supervisord "
        "starts it again), logged and counted in the closing books. Keep it above the longest "
        "a healthy loop may pause (a replay checkpoint of a large table). 0: never.",
        check=non_negative,
        why="A loop stops moving on a deadlock, a blocked call or SIGSTOP. A restart loses "
        "nothing: outboxes, chunk log, checkpoints.",
    )


@dataclass
class VizConfig:
    """Rerun logging shared by all services."""

    sink: str = _f(
        "save",
        "save (an .rrd file per process) | spawn (a local viewer) | connect (viewer at url) | off.",
        check=one_of("save", "spawn", "connect", "off"),
    )
    url: str = _f(
        "", "Viewer gRPC URL for sink=connect (default rerun+http://127.0.0.1:9876/proxy)."
    )
    dir: str = _f("", "Directory for .rrd files (default <run dir>/viz).")
    max_hz: float = _f(
        5.0,
        "Maximum rate (per second, per actor) of robot/laser/depth logging (default: the 5 Hz control rate, i.e. every step of a real-time robot); trajectories stay complete.",
        check=positive,
    )
    spawn_port: int = _f(
        9876, "Port of the local viewer that sink=spawn starts (bound to 127.0.0.1)."
    )
    keep_episodes: int = _f(
        20,
        "Trajectories shown per actor on the map (entity slots reused; older ones stay in the recording). 0: all.",
        check=non_negative,
    )
    success_window: int = _f(
        100, "Episodes in each actor's rolling success rate.", check=at_least(1)
    )
    trajectory_hz: float = _f(
        2.0,
        "Maximum rate (per second, per actor) of re-logging an episode in progress whole; every episode is logged whole at its end.",
        check=positive,
    )
    scalar_period_s: float = _f(
        2.0,
        "Seconds between sends of the buffered curves (every value is kept; larger is cheaper).",
        check=positive,
    )
    flush_tick_s: float = _f(
        1.0,
        "Rerun's batcher flush interval in seconds (larger: fewer, bigger chunks, less CPU, more latency).",
        check=positive,
    )
    file_mb: float = _f(
        8.0,
        "sink=save: once a process's .rrd file reaches this many MB, its next rows go to the "
        "next numbered file (<service>-<instance>.1.rrd, ...; open them together). 0: one "
        "file, ever growing.",
        check=non_negative,
        why="rerun-sdk keeps about a file's size in memory until that file ends, so this "
        "bounds each process's memory on long runs.",
    )
