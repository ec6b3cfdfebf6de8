"""The robot-side actor end to end on loopback: real Zenoh (a router on 127.0.0.1, a free
port, multicast scouting off), real CDR, real processes (`sguide actor --robot ros2`,
`sguide robot-sim`: the pybullet Turtlebot behind the topics). Where a test needs a robot
that misbehaves on cue (stale data, an obstacle, bad payloads) the test itself is the robot:
it publishes the topics from its own session, as a driver would."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers import Stack, end_process, free_port, small_stack_sets, wait_until

from sguide.common import processes
from sguide.common.transport import bus, keys
from sguide.common.transport import ros2 as r
from sguide.services.robot.link import LinkConfig, RosLink
from sguide.services.status import StackWatch

DATA = Path(__file__).parent / "data"
OPEN = str(DATA / "open.toml")
# Made by the project's own training, in the open world (8000 env steps, seed 0; the best of
# its evaluations, 0.5 of 40 goals; `sguide eval --episodes 40 --seed 1` on it: 0.60):
#   sguide train --world tests/data/open.toml --steps 8000 --seed 0 --out DIR \
#     --set train.eval_every=2000 --set train.eval_episodes=40 --set replay.min_size=500 \
#     --set train.checkpoint_every=0        # then DIR/policy_best.safetensors
POLICY = DATA / "robot_open_policy.safetensors"
SGUIDE = str(Path(__file__).resolve().parents[1] / ".venv" / "bin" / "sguide")
# Loaded CI machines hold a process off the CPU for a while: the end-to-end drives use a
# lenient watchdog; the watchdog test uses the default 0.3 s.
LENIENT = ["--set", "actor.ros_watchdog_s=1.5"]
# Where POLICY's experience differs from today's defaults (its fingerprint's fields).
POLICY_EXPERIENCE = ["--set", "sim.laser_rays=1", "--set", "sim.laser_scale=linear"]


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(bus.zenoh_config("router", listen=[endpoint]))
    try:
        yield endpoint, session
    finally:
        session.close()


class Proc:
    """A started `sguide` process, its output in a file; killed at the end of the test."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        self._file = log.open("w")
        self.p = subprocess.Popen([SGUIDE, *args], stdout=self._file, stderr=subprocess.STDOUT)

    def text(self) -> str:
        self._file.flush()
        return self.log.read_text()

    def wait(self, timeout: float) -> int:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.send_signal(processes.STACKS_SIGNAL)  # where it is stuck, into its log
            time.sleep(1.0)
            raise AssertionError(
                f"still running after {timeout} s:\n{self.text()[-6000:]}"
            ) from None

    def last_json(self) -> dict:
        lines = [ln for ln in self.text().splitlines() if ln.startswith("{")]
        assert lines, self.text()[-3000:]
        return json.loads(lines[-1])

    def close(self) -> None:
        end_process(self.p)
        self._file.close()


@pytest.fixture
def procs(tmp_path):
    started: list[Proc] = []

    def start(name: str, *args: str) -> Proc:
        proc = Proc(list(args), tmp_path / f"{name}.log")
        started.append(proc)
        return proc

    yield start
    for proc in started:
        proc.close()


def actor_args(endpoint: str, *extra: str) -> list[str]:
    return ["actor", "--robot", "ros2", "--connect", endpoint, *extra]


def sim_args(endpoint: str, *extra: str) -> list[str]:
    return ["robot-sim", "--connect", endpoint, "--world", OPEN, *extra]


# ----------------------------------------------------------------------------- a robot in the test


class RobotInTest:
    """The test as the robot: scan at 10 Hz, odom at 25 Hz, a goal once a second (each can
    be paused or changed), and every cmd_vel Twist recorded with its arrival time."""

    def __init__(self, session: zenoh.Session, cfg: LinkConfig) -> None:
        import logging

        self.link = RosLink(session, cfg, logging.getLogger("test-robot"))
        self.scan_pub = self.link.publisher(keys.ROS_SCAN, r.LASER_SCAN)
        self.odom_pub = self.link.publisher(keys.ROS_ODOM, r.ODOMETRY)
        self.goal_pub = self.link.publisher(keys.ROS_GOAL_POSE, r.POSE_STAMPED)
        self.cmd = bus.Inbox.subscribe(session, self.link.key(keys.ROS_CMD_VEL, r.TWIST, True))
        self.ranges = np.full(360, 3.0)
        self.scan_on = self.odom_on = True
        self.goal = (3.0, 0.0)
        self.last_scan_at = 0.0
        self.commands: list[tuple[float, float, float]] = []  # (arrival, v, w)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        tick = 0
        while not self._stop.wait(0.04):
            now = time.time()
            tick += 1
            if self.odom_on:
                self.odom_pub.put(r.encode_odometry(now, 0.0, 0.0, 0.0, 0.0, 0.0))
            if self.scan_on and tick % 2 == 0:
                inc = 2 * math.pi / len(self.ranges)
                self.scan_pub.put(r.encode_scan(now, "laser", -math.pi, inc, 0.1, 5.6, self.ranges))
                self.last_scan_at = time.monotonic()
            if tick % 25 == 1 and self.goal is not None:
                self.goal_pub.put(r.encode_pose_stamped(now, "odom", *self.goal))
            for _key, payload in self.cmd.drain():
                t = r.decode_twist(payload)
                self.commands.append((time.monotonic(), t.v, t.w))

    def commands_since(self, t0: float) -> list[tuple[float, float, float]]:
        return [c for c in list(self.commands) if c[0] >= t0]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.cmd.close()
        for pub in (self.scan_pub, self.odom_pub, self.goal_pub):
            pub.close()
        self.link.close()


@pytest.fixture
def robot_in_test(router):
    robot = RobotInTest(router[1], LinkConfig("bridge", "", 0, "test_robot"))
    try:
        yield robot
    finally:
        robot.close()


def moving(cmds) -> bool:
    return any(v > 0 for _, v, _ in cmds)


# ----------------------------------------------------------------------------- the tests


@pytest.mark.slow
@pytest.mark.parametrize(("key_format", "namespace"), [("bridge", "bot1"), ("rmw-zenoh", "")])
def test_pid_controller_drives_robot_sim_to_its_goals(router, procs, key_format, namespace):
    endpoint, session = router
    ns = ["--namespace", namespace] if namespace else []
    common = ["--keys", key_format, *ns]
    sim = procs("sim", *sim_args(endpoint, "--goals", "2", "--seed", "3", *common))
    actor = procs("actor", *actor_args(endpoint, "--controller", "pid", "--world", OPEN,
                                       "--episodes", "2", *common, *LENIENT))  # fmt: skip
    if key_format == "rmw-zenoh":
        # ROS 2 tools find the actor by its liveliness tokens; its samples carry attachments.
        watch = bus.AliveWatch(session, "@ros2_lv/0/**")
        cmd_key = "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/*"
        cmd = session.declare_subscriber(cmd_key, zenoh.handlers.FifoChannel(256))
        try:
            wait_until(
                "the actor's node and cmd_vel publisher tokens",
                lambda: (
                    any("/NN/%/%/sguide_actor" in k for k in watch.update())
                    and any("/MP/%/%/sguide_actor/%cmd_vel/" in k for k in watch.update())
                ),
                60,
            )
            sample = None
            deadline = time.monotonic() + 60
            while sample is None and time.monotonic() < deadline:
                sample = cmd.try_recv()
                time.sleep(0.01)
            assert sample is not None and sample.attachment is not None
            seq, stamp, gid = r.decode_attachment(sample.attachment.to_bytes())
            assert seq >= 1 and abs(stamp / 1e9 - time.time()) < 60
            # the source gid is rmw_zenoh's: XXH3-128 of the publisher's liveliness key
            publisher = [k for k in watch.update() if "/MP/%/%/sguide_actor/%cmd_vel/" in k]
            assert gid == r.entity_gid(publisher[0]), (gid, publisher)
        finally:
            watch.close()
            cmd.undeclare()
    assert actor.wait(90) == 0, actor.text()[-3000:]
    result = actor.last_json()
    assert result["episodes"] == 2 and result["reached"] == 2, actor.text()[-3000:]
    assert result["zero_twists"] >= 2  # one per reached goal at least
    sim.p.send_signal(signal.SIGTERM)
    assert sim.wait(20) == 0
    assert sim.last_json()["reached"] == 2


@pytest.mark.slow
@pytest.mark.skipif(not POLICY.is_file(), reason="the shipped policy file is missing")
def test_trained_policy_file_drives_robot_sim_to_goals(router, procs):
    endpoint, _ = router
    sim = procs("sim", *sim_args(endpoint, "--goals", "3", "--seed", "5", "--goal-timeout", "25"))
    policy = ["--policy", str(POLICY), "--set", f"sim.world={OPEN}"]
    actor = procs("actor", *actor_args(endpoint, *policy, "--episodes", "3", *LENIENT))
    assert actor.wait(150) == 0, actor.text()[-3000:]
    result = actor.last_json()
    sim.p.send_signal(signal.SIGTERM)
    sim.wait(20)
    assert result["episodes"] == 3
    # The file reaches 60 % of goals in `sguide eval` (40 goals); here at least one of three.
    assert result["reached"] >= 1, actor.text()[-3000:]
    assert sim.last_json()["reached"] == result["reached"]


@pytest.mark.slow
def test_amcl_pose_takes_over_from_odometry(router, procs):
    """Odometry is offset from the map by (1, -0.5, 0.6 rad) and the goals are in the map
    frame: only the AMCL-corrected pose leads the robot to them."""
    endpoint, _ = router
    frames = ["--amcl", "--odom-offset", "1.0", "-0.5", "0.6", "--goal-frame", "map"]
    sim = procs("sim", *sim_args(endpoint, "--goals", "1", "--seed", "3", *frames))
    actor = procs("actor", *actor_args(endpoint, "--controller", "pid", "--world", OPEN,
                                       "--episodes", "1", *LENIENT))  # fmt: skip
    assert actor.wait(90) == 0, actor.text()[-3000:]
    assert actor.last_json()["reached"] == 1
    assert "amcl_pose arrived" in actor.text()
    sim.p.send_signal(signal.SIGTERM)
    sim.wait(20)
    assert sim.last_json()["reached"] == 1


@pytest.mark.slow
def test_watchdog_estop_bad_input_and_sigterm(router, procs, robot_in_test):
    endpoint, session = router
    robot = robot_in_test
    actor = procs("actor", *actor_args(endpoint, "--controller", "pid", "--world", OPEN))
    wait_until("the actor driving", lambda: moving(robot.commands), 60, details=actor.text)

    # Emergency stop: an obstacle 0.21 m ahead of the centre, 3 cm from the base's front
    # (inside the e-stop's 5 cm gap, not touching) -> no forward speed, and the robot turns
    # in place (the PID heads straight for the goal: the e-stop picks the turn).
    ranges = np.full(360, 3.0)
    ranges[175:186] = 0.21
    robot.ranges = ranges
    time.sleep(0.5)
    t0 = time.monotonic()
    time.sleep(1.0)
    cmds = robot.commands_since(t0)
    assert cmds and all(v == 0.0 and abs(w) >= 0.5 * math.pi / 3 - 1e-6 for _, v, w in cmds), cmds
    robot.ranges = np.full(360, 3.0)
    wait_until("driving again", lambda: moving(robot.commands_since(time.monotonic() - 0.3)), 10)

    # Watchdog: no scan for 0.3 s -> a zero Twist within 0.3 s more, then silence.
    robot.scan_on = False
    stopped_at = robot.last_scan_at
    time.sleep(1.5)
    after = [c for c in robot.commands if c[0] > stopped_at]
    zeros = [c for c in after if c[1] == 0.0 and c[2] == 0.0]
    assert zeros, after
    assert zeros[0][0] - stopped_at <= 0.6, zeros[0][0] - stopped_at
    assert not [c for c in after if c[0] > zeros[0][0]], after  # nothing after the zero Twist
    robot.scan_on = True
    wait_until(
        "driving after fresh data", lambda: moving(robot.commands_since(time.monotonic() - 0.3)), 10
    )

    # Malformed CDR, a wrong type, NaN in a pose: dropped, counted, logged with the key.
    raw = session.declare_publisher("scan")
    raw.put(b"\x00\x01\x00\x00garbage")
    session.put("odom", r.encode_twist(0.1, 0.1))
    session.put("goal_pose", r.encode_pose_stamped(0.0, "odom", math.nan, 1.0))
    raw.undeclare()
    # Each key has its own subscriber thread: the three drops may be logged in any order.
    drops = [f"dropped a message from {key}" for key in ("scan", "odom", "goal_pose")]
    wait_until(
        "the three drops logged",
        lambda: all(d in actor.text() for d in drops),
        30,
        details=lambda: actor.text()[-3000:],
    )
    wait_until("still driving", lambda: moving(robot.commands_since(time.monotonic() - 0.3)), 10)

    # SIGTERM: a zero Twist is the last command; exit code 0.
    actor.p.send_signal(signal.SIGTERM)
    assert actor.wait(30) == 0, actor.text()[-3000:]
    time.sleep(0.3)
    assert robot.commands[-1][1:] == (0.0, 0.0)
    assert actor.last_json()["dropped"] >= 3


# `sguide actor --robot ros2` whose policy raises at its 10th action: the injected fault (a
# bug in a policy or a library); the CLI, the source, Zenoh and CDR are the product's own.
FAILING_POLICY_ACTOR = """
import sys
from sguide.services import robot_actor as actor

class FailingPolicy:
    def __init__(self, policy):
        self.policy, self.actions = policy, 0
    def __getattr__(self, name):
        return getattr(self.policy, name)
    def act(self, obs):
        self.actions += 1
        if self.actions >= 10:
            raise RuntimeError("the policy failed on purpose")
        return self.policy.act(obs)

real_config = actor.robot_config
actor.robot_config = lambda args: (lambda cfg, p: (cfg, FailingPolicy(p)))(*real_config(args))
sys.exit(actor.main(sys.argv[1:]))
"""


@pytest.mark.skipif(not POLICY.is_file(), reason="the shipped policy file is missing")
@pytest.mark.slow
def test_an_exception_while_driving_stops_the_robot_and_exits_1(router, robot_in_test, tmp_path):
    endpoint, _ = router
    robot = robot_in_test
    script = tmp_path / "failing_actor.py"
    script.write_text(FAILING_POLICY_ACTOR)
    log = tmp_path / "actor.log"
    policy = ["--policy", str(POLICY), "--set", f"sim.world={OPEN}", *LENIENT]
    args = actor_args(endpoint, *policy)[1:]  # the options of `sguide actor`
    with log.open("w") as out:
        p = subprocess.Popen([sys.executable, str(script), *args], stdout=out, stderr=out)
        try:
            code = p.wait(90)
        finally:
            end_process(p)
    text = log.read_text()
    assert code == 1, text[-3000:]
    assert "RuntimeError: the policy failed on purpose" in text
    time.sleep(0.3)  # the robot's thread drains what arrived
    assert moving(robot.commands), robot.commands  # it drove before the fault
    assert robot.commands[-1][1:] == (0.0, 0.0), robot.commands[-5:]


@pytest.mark.slow
def test_clear_errors_router_policy_file_wrong_type_and_sensor(router, procs, tmp_path):
    endpoint, session = router
    nobody = f"tcp/127.0.0.1:{free_port()}"
    p = procs("unreachable", *actor_args(nobody, "--controller", "pid"))
    assert p.wait(60) == 1
    assert f"cannot reach the Zenoh router at {nobody}" in p.text()

    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a policy")
    p = procs("badpolicy", *actor_args(endpoint, "--policy", str(bad)))
    assert p.wait(60) == 2
    assert f"policy file '{bad}' does not load" in p.text()

    # A Twist where the scan should be: refused at start by name.
    stop = threading.Event()

    def wrong_scan() -> None:
        while not stop.wait(0.1):
            session.put("scan", r.encode_twist(0.0, 0.0))
            session.put("odom", r.encode_odometry(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    feeder = threading.Thread(target=wrong_scan, daemon=True)
    feeder.start()
    try:
        p = procs("wrongtype", *actor_args(endpoint, "--controller", "pid"))
        assert p.wait(60) == 1
        assert (
            "topic scan: wrong message type: expected sensor_msgs/msg/LaserScan, got "
            "geometry_msgs/msg/Twist" in p.text()
        )
    finally:
        stop.set()
        feeder.join(5)

    # A laser policy on a robot that sends depth images only.
    stop.clear()
    image = r.encode_image(0.0, "cam", np.ones((6, 8), dtype=np.float32), "32FC1")

    def depth_only() -> None:
        while not stop.wait(0.1):
            session.put(keys.ROS_DEPTH_IMAGE, image)

    feeder = threading.Thread(target=depth_only, daemon=True)
    feeder.start()
    try:
        p = procs("mismatch", *actor_args(endpoint, "--controller", "pid"))
        assert p.wait(60) == 1
        assert "sensor mismatch: the policy needs a laser sensor on scan" in p.text()
    finally:
        stop.set()
        feeder.join(5)


@pytest.mark.slow
@pytest.mark.skipif(not POLICY.is_file(), reason="the shipped policy file is missing")
def test_live_robot_joins_a_training_run(tmp_path, procs):
    """`--live`: the robot is actor 7 of a real stack (router, replay, learner processes and
    a sim actor, 0): its transitions reach the replay tagged "robot" (the sim actor's "sim";
    `sguide status` counts them per source), its switch episodes the learner, its stats say
    robot."""
    stack = Stack(tmp_path, free_port())
    # The stack's experience is the policy file's (made before the sector laser and the log
    # scale): the robot's chunks and the learner's weights are refused otherwise.
    sets = small_stack_sets(50, 1.0, 100.0) + POLICY_EXPERIENCE
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *sets)
        stack.start_service("learner", "learner", *sets)
        stack.start_service("actor0", "actor", "--id", "0", *sets, "--set", f"sim.world={OPEN}")
        procs(
            "sim", *sim_args(stack.endpoint, "--goals", "4", "--seed", "5", "--goal-timeout", "15")
        )
        policy = ["--policy", str(POLICY), "--set", f"sim.world={OPEN}"]
        live = ["--live", "--run-id", stack.run_id, "--id", "7", "--run-dir", str(stack.run_dir)]
        actor = procs("actor", *actor_args(stack.endpoint, *policy, *live, *sets, *LENIENT))

        def robot_delivered() -> bool:
            a, rep = stack.values("actor", "7"), stack.values("replay")
            return (
                a.get("robot") == 1
                and a.get("episodes", 0) >= 1
                and a.get("transitions_sent", 0) > 0
                and rep.get("actor.7.chunks", 0) >= 1
                and rep.get("actor.0.chunks", 0) >= 1
                # all episodes sent so far, so the robot's among them, reached the learner
                and stack.values("learner").get("episodes", 0)
                >= a["episodes"] + stack.values("actor", "0").get("episodes", 0)
            )

        try:
            stack.wait_for("the robot's experience in the replay and the learner", robot_delivered)
        except AssertionError:
            raise AssertionError(actor.text()[-4000:]) from None
        # The replay counts by the chunks' source tag, each actor's by its key: they agree.
        rep = stack.values("replay")
        assert rep["source.robot.transitions"] == rep["actor.7.transitions"] > 0, rep
        assert rep["source.sim.transitions"] == rep["actor.0.transitions"] > 0, rep
        watch = StackWatch(stack.session, stack.run_id)
        try:
            watch.wait(5.0)
            by_source = watch.snapshot()["replay_transitions_by_source"]
        finally:
            watch.close()
        assert set(by_source) == {"robot", "sim"} and min(by_source.values()) > 0, by_source
        actor.p.send_signal(signal.SIGTERM)
        assert actor.wait(60) == 0, actor.text()[-3000:]
        assert stack.values("actor", "7").get("weights_received", 0) >= 1  # the learner's
    finally:
        stack.close()


def depth_policy_file(path: Path) -> Path:
    """A depth policy file of the project's own making: the learner's step-0 CNN weights for
    the gazebo world's camera (what `sguide train --world gazebo` starts from)."""
    from sguide.common.config import load_config
    from sguide.common.nets import initial_policy_weights
    from sguide.common.policy_file import save_policy_file
    from sguide.common.sim import layout_for, resolve_world

    cfg = load_config(None, ["sim.world=gazebo"])
    layout = layout_for(cfg.sim, resolve_world("gazebo"))
    save_policy_file(path, initial_policy_weights(layout, cfg, seed=0), cfg)
    return path


@pytest.mark.slow
@pytest.mark.parametrize(
    ("encoding", "camera"),
    [("32FC1", ["--camera-fov-deg", "70", "--camera-size", "160x120"]), ("16UC1", [])],
    ids=["32FC1-wider-camera", "16UC1"],
)
def test_depth_policy_drives_robot_sim_gazebo_and_a_laser_robot_is_refused(
    router, procs, tmp_path, encoding, camera
):
    endpoint, session = router
    policy = str(depth_policy_file(tmp_path / "depth.safetensors"))
    sim = procs("sim", "robot-sim", "--connect", endpoint, "--world", "gazebo",
                "--depth-encoding", encoding, "--goals", "1", "--seed", "2", *camera)  # fmt: skip
    cmds = bus.Inbox.subscribe(session, keys.ROS_CMD_VEL, capacity=4096)
    try:
        actor = procs("actor", *actor_args(endpoint, "--policy", policy, *LENIENT))
        seen: list[r.Velocity] = []
        wait_until(
            "the depth policy's commands",
            lambda: sum(v.v > 0 for v in seen) >= 10,
            90,
            refresh=lambda: seen.extend(r.decode_twist(p) for _, p in cmds.drain()),
            details=actor.text,
        )
        assert "listening on camera/depth/image_raw (Image)" in actor.text()
        assert "episode start" in actor.text()  # a goal, fresh images and odometry: driving
        # The camera's intrinsics from camera_info: a wider camera is cropped to the policy's.
        seen_as = "sees 70.0° x 55.4°" if camera else "sees 58.0° x 45.1°"
        assert f"depth camera {'160x120' if camera else '80x60'} {seen_as}" in actor.text()
        assert all(0.05 <= v.v <= 0.5 and abs(v.w) <= math.pi / 3 for v in seen if v.v > 0)
        actor.p.send_signal(signal.SIGINT)
        assert actor.wait(30) == 0
    finally:
        cmds.close()
    sim.p.send_signal(signal.SIGTERM)
    sim.wait(20)
    assert sim.last_json()["commands"] >= 10
    # The same depth policy on a laser robot: refused with what is wrong.
    procs("laser-sim", *sim_args(endpoint, "--goals", "1"))
    wrong = procs("wrong", *actor_args(endpoint, "--policy", policy))
    assert wrong.wait(60) == 1
    assert (
        "sensor mismatch: the policy needs a depth sensor on camera/depth/image_raw" in wrong.text()
    )


def test_a_depth_camera_narrower_than_the_policys_is_refused_naming_both(router, procs, tmp_path):
    endpoint, _session = router
    policy = str(depth_policy_file(tmp_path / "depth.safetensors"))
    procs("sim", "robot-sim", "--connect", endpoint, "--world", "gazebo", "--goals", "1",
          "--camera-fov-deg", "50", "--camera-size", "320x240")  # fmt: skip
    actor = procs("actor", *actor_args(endpoint, "--policy", policy))
    assert actor.wait(60) == 1, actor.text()[-3000:]
    assert "sees 50.0° x 38.6°, narrower than the policy's 58.0° x 45.1°" in actor.text()


# Made by the project's own training in the stage world (100k env steps, seed 0, the
# defaults; its evaluation: 1.00 of 100 goals, no crash):
#   sguide train --steps 100000 --out DIR --set viz.sink=off   # then DIR/policy_best.safetensors
STAGE_POLICY = DATA / "robot_stage_policy.safetensors"


@pytest.mark.slow
@pytest.mark.skipif(not STAGE_POLICY.is_file(), reason="the shipped stage policy is missing")
@pytest.mark.parametrize(
    ("mount", "seed"),
    [("0.1,0.0,3.14159", "3"), ("0.1,-0.03,3.14159,3.14159", "4")],
    ids=["turned-round-10cm-ahead", "upside-down"],
)
def test_a_stage_policy_drives_a_mounted_robot_end_to_end(router, procs, mount, seed):
    """robot-sim's laser turned round 10 cm ahead of the centre (or hanging upside down),
    its tf_static saying so: the stage policy reaches at least 4 of 5 goals (each from the
    start, as its evaluation), touching nothing."""
    endpoint, _ = router
    sim = procs("sim", "robot-sim", "--connect", endpoint, "--world", "stage", "--goals", "5",
                "--seed", seed, "--eval-goals", "--goal-timeout", "42", "--exit-when-done",
                f"--laser-mount={mount}")  # fmt: skip
    actor = procs("actor", *actor_args(endpoint, "--policy", str(STAGE_POLICY), *LENIENT))
    assert sim.wait(300) == 0, actor.text()[-3000:]
    summary = sim.last_json()
    actor.p.send_signal(signal.SIGTERM)
    assert actor.wait(30) == 0
    assert "laser mount from tf_static (base_link -> laser): x +0.100 m" in actor.text()
    assert summary["reached"] >= 4 and summary["bumps"] == 0, (summary, actor.text()[-3000:])
    assert summary["standstills"] == 0 and actor.last_json()["contacts"] == 0
    # stopped by SIGTERM while it waited for a next goal: its closing line counts the episodes
    assert actor.last_json()["episodes"] >= 4 and actor.last_json()["reached"] >= 4


def test_a_robot_told_to_reward_the_geodesic_distance_says_it_has_no_map(router, procs):
    endpoint, _session = router
    actor = procs("actor", *actor_args(endpoint, "--controller", "pid",
                                       "--set", "sim.progress_distance=geodesic"))  # fmt: skip
    wait_until(
        "the warning",
        lambda: (
            "rewards read the straight-line distance" in actor.text()
            and "listening on" in actor.text()
        ),
        60,
        details=actor.text,
    )
    assert "sim.progress_distance = geodesic needs the world's map" in actor.text()
    actor.p.send_signal(signal.SIGINT)
    assert actor.wait(30) == 0


def test_sigusr1_prints_every_threads_stack_and_the_process_goes_on(router, procs):
    """`kill -USR1` on a service: its threads' Python stacks on stderr, and it keeps running
    (a stuck run tells where it is stuck without being stopped)."""
    endpoint, _session = router
    sim = procs("sim", *sim_args(endpoint, "--goals", "0"))
    wait_until("robot-sim to start", lambda: "robot-sim: world" in sim.text(), 60, details=sim.text)
    sim.p.send_signal(processes.STACKS_SIGNAL)
    # faulthandler writes thread by thread: wait for the main thread's stack, not the first
    wait_until(
        "the stacks, the main thread's included",
        lambda: 'sim.py", line' in (t := sim.text()) and "in main" in t,
        20,
        details=sim.text,
    )
    assert "most recent call first" in sim.text()
    dumps = sim.text().count("most recent call first")
    time.sleep(0.5)
    assert sim.p.poll() is None  # still running
    sim.p.send_signal(signal.SIGTERM)
    assert sim.wait(30) == 0
    assert sim.text().count("most recent call first") == dumps
    assert sim.last_json()["seconds"] > 0


def test_help_of_the_robot_commands():
    for args in (["robot-sim", "--help"], ["actor", "--robot", "ros2", "--help"]):
        done = subprocess.run([SGUIDE, *args], capture_output=True, text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert "--keys" in done.stdout and "--namespace" in done.stdout
    done = subprocess.run([SGUIDE, "actor", "--help"], capture_output=True, text=True, timeout=60)
    assert "--robot" in done.stdout


def test_rmw_zenoh_key_of_another_type_is_refused_by_its_type_name(router, procs):
    """rmw_zenoh keys name the type: a Twist published where the scan should be is told by
    its key alone (the actor listens on every type of the name)."""
    endpoint, session = router
    twist = r.dds_type_name(r.TWIST)
    key = keys.rmw_zenoh_topic(3, "scan", "", twist, r.type_hash(r.TWIST))
    stop = threading.Event()

    def wrong_scan() -> None:
        while not stop.wait(0.1):
            session.put(key, r.encode_twist(0.0, 0.0))

    feeder = threading.Thread(target=wrong_scan, daemon=True)
    feeder.start()
    try:
        p = procs("wrongtype", *actor_args(endpoint, "--controller", "pid", "--keys", "rmw-zenoh",
                                           "--domain-id", "3"))  # fmt: skip
        assert p.wait(60) == 1
        assert (
            "topic 3/scan/*/*: wrong message type: expected sensor_msgs/msg/LaserScan, got "
            f"{twist}" in p.text()
        ), p.text()
    finally:
        stop.set()
        feeder.join(5)


def test_a_wrong_type_is_fatal_before_the_first_episode_only(router):
    """A topic of the wrong type with no valid message yet is a set-up fault at start-up
    (one clear error); once the robot has driven, it is one more bad message: dropped and
    counted in the stats (`sguide bench fuzz` sends such messages to a driving robot)."""
    import logging

    from sguide.common.obs import ObsLayout
    from sguide.common.transport.messages import ros_rejected_stat
    from sguide.services.robot.inputs import RobotError, RobotInputs

    _endpoint, session = router
    log = logging.getLogger("test-inputs")
    link = RosLink(session, LinkConfig("bridge", "", 0, "test_actor"), log)
    inputs = RobotInputs(link, ObsLayout(kind="laser", stack=1), 0.3, log)
    try:
        twist = r.encode_twist(0.0, 0.0)
        session.put(keys.ROS_DEPTH_IMAGE, twist)
        wait_until("the Twist on the image topic", lambda: inputs.image_sub.dropped == 1, 30,
                   refresh=inputs.pump)  # fmt: skip
        with pytest.raises(RobotError, match="camera/depth/image_raw: wrong message type"):
            inputs.check_setup(time.monotonic())
        inputs.driving = True
        session.put(keys.ROS_DEPTH_IMAGE, twist)
        wait_until("the second Twist", lambda: inputs.image_sub.dropped == 2, 30,
                   refresh=inputs.pump)  # fmt: skip
        inputs.check_setup(time.monotonic())  # no error: driving
        counts = {t: s.dropped for t, s in inputs.by_topic().items()}
        # every topic it subscribes to (the bumper only when actor.ros_bumper_topic names it)
        assert counts == {t: 2 * (t == keys.ROS_DEPTH_IMAGE) for t in keys.ROS_TOPICS
                          if t not in (keys.ROS_CMD_VEL, keys.ROS_BUMPER)}  # fmt: skip
        assert ros_rejected_stat(keys.ROS_DEPTH_IMAGE) == "ros_rejected.camera_depth_image_raw"
    finally:
        inputs.close()
        link.close()


def test_robot_sim_held_off_the_cpu_waits_instead_of_driving_blind(router, procs):
    """SIGSTOP the sim for 1 s while it drives at 0.2 m/s: on resume its clock waits, so the
    robot moves on as a real one would (a few cm in the next 0.3 s of stamps), not the 0.2 m
    of missed ticks in one burst between two scans; the summary counts the stall."""
    endpoint, session = router
    import logging

    sim = procs("sim", *sim_args(endpoint, "--goals", "0", "--yaw", "0"))
    link = RosLink(session, LinkConfig("bridge", "", 0, "test_actor"), logging.getLogger("t"))
    cmd = link.publisher(keys.ROS_CMD_VEL, r.TWIST)
    odom = bus.Inbox.subscribe(session, link.key(keys.ROS_ODOM, r.ODOMETRY, True))
    poses: list[tuple[float, float]] = []  # (stamp, x)

    def pump() -> None:
        cmd.put(r.encode_twist(0.2, 0.0))
        for _key, payload in odom.drain():
            pose = r.decode_odometry(payload).pose
            poses.append((pose.stamp, pose.x))

    try:
        wait_until("the sim driving", lambda: len(poses) > 5 and poses[-1][1] > 0.02, 60,
                   refresh=pump)  # fmt: skip
        before = poses[-1]
        sim.p.send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        resumed = time.time()
        sim.p.send_signal(signal.SIGCONT)
        wait_until("0.4 s of odometry after the stall", lambda: poses[-1][0] > resumed + 0.4, 30,
                   refresh=pump)  # fmt: skip
        after = next((x for stamp, x in poses if stamp >= resumed + 0.3))
        # Without the wait: >= 0.2 m (the second of missed ticks) + 0.06 m.
        assert after - before[1] < 0.12, poses[-40:]
        sim.p.send_signal(signal.SIGTERM)
        assert sim.wait(20) == 0
    finally:
        odom.close()
        cmd.close()
        link.close()
    summary = sim.last_json()
    assert summary["stalls"] >= 1 and summary["stalled_s"] >= 0.8, summary
