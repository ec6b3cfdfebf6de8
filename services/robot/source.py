"""`Ros2Source`: a real Turtlebot as the actor loop's observation source, with its safety rules.

``reset`` waits, without moving, for fresh scan and odometry (and a usable laser mount:
services/robot/frames.py) and a goal: a new one, or, once an episode has ended, the next
``goal_pose`` message whatever it holds (RViz clicked twice on the same spot after a person
put the robot back); a goal re-published unchanged during an episode is the same goal. For
a policy trained with sim.goal_observation = path it also waits for a plan that ends at that
goal (``plan``, nav_msgs/Path: a global planner's, e.g. nav2's planner_server), saying
every few seconds what is still missing and what arrives. ``step``:

1. the command, made safe (`safe_command`): clamped to the action bounds; then the e-stop,
   from the scan's returns in the base frame (the front of the *robot*, wherever the laser
   sits): the forward speed is capped at (the way free ahead of the base's front edge -
   actor.ros_estop_m) / (2 control periods), so the base can stop before the gap closes;
   where that cap is below sim.v_min the robot turns in place instead (at least half of
   sim.w_max, the policy's way if it turns that hard, else toward the more open side, kept
   until the way ahead is free again): a round base turning in place comes no nearer to
   anything, so nearness never stalls the robot. Published on ``cmd_vel``;
2. one control period (sim.control_dt) of listening, ended by the first scan after most of
   the period (the control tick locks to the scanner: a scan becomes a command in
   milliseconds). Watchdog: no scan or no odometry for actor.ros_watchdog_s, or a scan with
   fewer than half its sectors valid → a zero Twist at once, and nothing else published
   until both are fresh again;
3. the observation from the newest scan, (v, ω) from odometry and the goal in the robot
   frame from the pose now (services/robot/observe.py), or with a path policy the vector
   along the newest plan to this goal (services/robot/plan.py; the guiding controllers keep
   the straight line, as in the sim); Eq. 1's reward from the distance (with a path policy
   and sim.progress_distance = geodesic, the way left along the plan);
   reach, contact (event "crash") and time-out (sim.max_steps) end the episode with a
   zero Twist; so does a new goal (as a time-out: the next episode drives to it). Contact
   is a real one: a bumper press (actor.ros_bumper_topic, a Kobuki's ``events/bumper``),
   or without a bumper a return within the base's radius + actor.ros_contact_margin_m (0:
   touching, the sim's own crash rule). Nearness alone ends nothing -- except with
   ``--live`` (training on the robot), where a range below the radius +
   actor.ros_bump_margin_m is the crash the reward needs.

What arrives, and the start-up report, is services/robot/inputs.py. Every fault of the data
is dropped and counted (services/robot/link.py), never fatal, except at start-up: a topic
that carries the wrong message type, or a sensor the policy does not use arriving while the
one it needs does not (`RobotError`, one clear line).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from sguide.common.config import Config
from sguide.common.obs import ObsLayout, to_robot_frame
from sguide.common.reward import step_reward
from sguide.common.sim import layout_for, resolve_world
from sguide.common.sim.world import ROBOT_RADIUS
from sguide.common.transport import keys
from sguide.common.transport import messages as m
from sguide.common.transport import ros2 as r
from sguide.services.robot.frames import parse_configured
from sguide.services.robot.inputs import RobotError, RobotInputs
from sguide.services.robot.link import LinkConfig, RosLink
from sguide.services.robot.observe import ObservationBuilder, goal_local, same_goal
from sguide.services.robot.plan import plan_for_goal, plan_goal_vector

POLL_S = 0.002
ESTOP_SIDE_M = 0.02  # the e-stop's corridor: the base's width and this much on each side
ESCAPE_TURN = 0.5  # blocked ahead: turn in place at least this fraction of sim.w_max
__all__ = ["RobotError", "Ros2Source", "StopRequested"]


class StopRequested(Exception):
    """SIGTERM / SIGINT while the source waits."""


class Ros2Source:
    """The robot behind ROS 2 topics: the ActorLoop's reset / step (module docstring)."""

    world = None  # a real robot has no world file

    def __init__(
        self,
        cfg: Config,
        session: zenoh.Session,
        stop: threading.Event | None = None,
        logger: logging.Logger | None = None,
        live: bool = False,
    ) -> None:
        self.cfg, self.stop, self.live = cfg, stop or threading.Event(), live
        self.log = logger or logging.getLogger("robot")
        self.layout: ObsLayout = layout_for(cfg.sim, resolve_world(cfg.sim.world))
        a = cfg.actor
        self.link = RosLink(
            session,
            LinkConfig(a.ros_keys, a.ros_namespace, a.ros_domain_id, "sguide_actor"),
            self.log,
        )
        self.inputs = RobotInputs(
            self.link,
            self.layout,
            a.ros_watchdog_s,
            self.log,
            mount=parse_configured(a.ros_laser_mount),
            frames_wait_s=a.ros_frames_wait_s,
            bumper_topic=a.ros_bumper_topic,
        )
        self.cmd_pub = self.link.publisher(keys.ROS_CMD_VEL, r.TWIST)
        s = cfg.sim
        self.builder = ObservationBuilder(self.layout, (min(0.0, s.v_min), s.v_max), s.w_max)
        self.episode_goal: r.Pose2D | None = None
        self.follows_plan = s.goal_observation == "path"
        self.plan: r.Plan | None = None  # the newest plan to the episode's goal
        self.guidance_goal = np.zeros(2)  # the straight-line goal (robot frame)
        self.distance = 0.0
        self.to_go = 0.0  # the distance Eq. 1's progress term reads
        self.steps = 0
        self.halted = False  # watchdog: a zero Twist is out, nothing else until fresh again
        self.published = 0
        self.zero_twists = 0
        self.estops = 0  # steps the e-stop turned the robot in place (blocked ahead)
        self.capped = 0  # steps it capped the forward speed
        self.stalled_steps = 0  # steps of an episode with a zero command (the watchdog's)
        self.ended = {"reach": 0, "crash": 0, "timeout": 0}  # episodes by how they ended
        self._escape = 0.0  # the e-stop's turn while blocked (+1 left, -1 right; 0 free)
        self._goal_messages_at_end = -1  # goal messages seen when the last episode ended
        self.latencies: list[float] = []  # sensor frame received -> cmd_vel sent, seconds
        self.while_waiting: Callable[[], None] | None = None  # e.g. a service's stats tick
        # The loop can stall between steps (a learner's weights loading, a full outbox, a
        # GC): a moving robot is then stopped by this thread, not left on its last command.
        self._send_lock = threading.Lock()
        self._last_send = time.monotonic()
        self._moving = False
        self._closing = threading.Event()
        self._guard = threading.Thread(target=self._guard_commands, name="cmd-guard", daemon=True)
        self._guard.start()
        if s.progress_distance != "euclidean" and not self.follows_plan:
            self.log.warning(
                "sim.progress_distance = %s needs the world's map (or a plan, for a policy "
                "trained with sim.goal_observation = path); here the rewards read the "
                "straight-line distance to the goal",
                s.progress_distance,
            )
        self.log.info("listening on %s", ", ".join(self.inputs.listened()))
        self.log.info("publishing on %s", self.cmd_pub.key)
        self.log.info("safety: %s", self.describe_safety())
        if self.layout.kind == "laser" and self.inputs.mount is None:
            self.log.info(
                "laser mount: from tf_static (base_link or base_footprint -> the scan's "
                "frame), or the centre after %g s without one",
                a.ros_frames_wait_s,
            )

    def describe_safety(self) -> str:
        """The safety rules in force, in words (printed at start)."""
        a, s = self.cfg.actor, self.cfg.sim
        if self.live:
            end = f"a range within {ROBOT_RADIUS:.3f} + {a.ros_bump_margin_m:g} m (--live)"
        elif a.ros_bumper_topic:
            end = f"a press on {self.inputs.bumper_sub.key}"
        else:
            end = f"a return within {ROBOT_RADIUS:.3f} + {a.ros_contact_margin_m:g} m"
        return (
            f"e-stop keeps {a.ros_estop_m:g} m free ahead of the base (forward speed capped at "
            f"the free way / {2 * s.control_dt:g} s, turning in place when blocked); contact "
            f"ends an episode: {end}; watchdog {a.ros_watchdog_s:g} s"
        )

    def wait(self, seconds: float) -> None:
        if self.stop.wait(seconds):
            raise StopRequested
        if self.while_waiting is not None:
            self.while_waiting()

    # -- commands ---------------------------------------------------------------------
    def send(self, v: float, w: float) -> None:
        with self._send_lock:
            if self._closing.is_set():
                return  # closed: its publisher is gone (the last command was a zero Twist)
            self.cmd_pub.put(r.encode_twist(v, w))
            self._last_send = time.monotonic()
            self._moving = v != 0.0 or w != 0.0
            self.published += 1
            self.zero_twists += not self._moving

    def _guard_commands(self) -> None:
        """A zero Twist when a moving robot has had no command for 2 control periods."""
        limit = 2 * self.cfg.sim.control_dt
        while not self._closing.wait(0.02):
            with self._send_lock:
                stalled = self._moving and time.monotonic() - self._last_send > limit
            if stalled:
                self.log.warning(
                    "no command for %.1fs (the loop stalled): stopping the robot", limit
                )
                self.stop_robot()

    def stop_robot(self) -> None:
        """A zero Twist (on reach, time-out, bump, stop, errors and exit)."""
        self.send(0.0, 0.0)

    def safe_command(self, action: np.ndarray) -> tuple[float, float]:
        """Clamped to the action bounds, then the e-stop (module docstring, step 1)."""
        s, a = self.cfg.sim, self.cfg.actor
        v, w = float(action[0]), float(action[1])
        if not (math.isfinite(v) and math.isfinite(w)):
            self.log.warning("non-finite action %r: sending a zero Twist", action)
            return 0.0, 0.0
        v = min(max(v, s.v_min), s.v_max)
        w = min(max(w, -s.w_max), s.w_max)
        cap = max(0.0, self.free_ahead() - a.ros_estop_m) / (2 * s.control_dt)
        if cap < s.v_min:  # blocked ahead: turn in place, never stand still
            self.estops += 1
            turn = ESCAPE_TURN * s.w_max
            if not self._escape:
                self._escape = math.copysign(1.0, w) if abs(w) >= turn else self.open_side()
            return 0.0, self._escape * max(abs(w), turn)
        self._escape = 0.0
        if v > cap:
            self.capped += 1
            v = cap
        return v, w

    def free_ahead(self) -> float:
        """The way free ahead of the base's front edge, m: the nearest return in a corridor
        as wide as the base (+ ESTOP_SIDE_M a side), base frame; a depth robot: the nearest
        depth of the image's centre row less the radius (the camera sits at the centre)."""
        if self.layout.kind == "depth":
            return math.inf if self.inputs.frame is None else self.front_depth() - ROBOT_RADIUS
        p = self.inputs.points
        half = ROBOT_RADIUS + ESTOP_SIDE_M
        ahead = p[(p[:, 0] > 0) & (np.abs(p[:, 1]) < half)]
        if len(ahead) == 0:
            return math.inf
        return float((ahead[:, 0] - np.sqrt(half * half - ahead[:, 1] ** 2)).min())

    def open_side(self) -> float:
        """+1 (left) or -1 (right): the side whose nearest return ahead of the base's rear is
        farther."""
        p = self.inputs.points
        p = p[p[:, 0] > -ROBOT_RADIUS]
        dist = np.hypot(p[:, 0], p[:, 1])
        left = dist[p[:, 1] > 0].min(initial=math.inf)
        right = dist[p[:, 1] <= 0].min(initial=math.inf)
        return 1.0 if left >= right else -1.0

    def front_depth(self) -> float:
        lay = self.layout
        row = self.inputs.frame.reshape(lay.height, lay.width)[lay.height // 2]
        return float(row.min() * lay.max_range)

    def nearest(self) -> float:
        """The nearest return from the base's centre, m (base frame; depth: the nearest
        depth of the centre row)."""
        if self.layout.kind == "depth":
            return self.front_depth()
        p = self.inputs.points
        return float(np.hypot(p[:, 0], p[:, 1]).min(initial=math.inf))

    def contact(self) -> bool:
        """A real contact (module docstring): the bumper, or a return within the radius +
        actor.ros_contact_margin_m; with --live, a range within the bump margin."""
        a = self.cfg.actor
        if self.live:
            return self.nearest() < ROBOT_RADIUS + a.ros_bump_margin_m
        if self.inputs.bumper_sub is not None:
            return self.inputs.bumper_pressed
        return self.nearest() < ROBOT_RADIUS + a.ros_contact_margin_m

    # -- the loop's reset / step -------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Wait (not moving) for fresh data and a new goal; the episode's first observation."""
        while True:
            self.inputs.pump()
            goal = self.inputs.goal
            new_goal = goal is not None and (
                not same_goal(goal, self.episode_goal)
                or self.inputs.goal_messages > self._goal_messages_at_end
            )
            planned = not self.follows_plan or (
                new_goal and self.inputs.local.odom is not None and self.plan_to(goal) is not None
            )
            if new_goal and planned and self.inputs.fresh():
                break
            self.inputs.report(waiting_for_goal=not new_goal, waiting_for_plan=not planned)
            self.wait(POLL_S)
        self.episode_goal = self.inputs.goal
        self._goal_messages_at_end = math.inf  # during the episode a repeat is the same goal
        self.inputs.driving = True
        self.steps = 0
        self.halted = False
        self._escape = 0.0
        goal_vector = self.goal_vector()
        odom = self.inputs.local.odom
        obs = self.builder.first(self.inputs.frame, odom.v, odom.w, goal_vector, self.pose())
        self.log.info("episode start: goal %.2f m away", self.distance)
        return obs, self.info(None)

    def plan_to(self, goal: r.Pose2D) -> r.Plan | None:
        """The newest plan if it ends at `goal` (services/robot/plan.py)."""
        return plan_for_goal(self.inputs.plan, goal, self.inputs.local.pose)

    def goal_vector(self) -> tuple[float, float]:
        """The observation's goal vector now; sets the straight-line distance and to_go.
        With a path policy: along the newest plan to the goal (the last one to it if the
        planner has sent none since)."""
        gx, gy, self.distance = goal_local(self.pose(), self.episode_goal)
        self.guidance_goal = np.array([gx, gy])
        self.to_go = self.distance
        if not self.follows_plan:
            return gx, gy
        self.plan = self.plan_to(self.episode_goal) or self.plan
        if self.plan is None:  # cannot happen after reset: it waits for one
            return gx, gy
        plan_local = to_robot_frame(self.inputs.local.pose(self.plan.frame), self.plan.points)
        vector, to_go = plan_goal_vector(
            plan_local, (gx, gy), self.inputs.points, self.layout.max_range
        )
        if self.cfg.sim.progress_distance == "geodesic":
            self.to_go = to_go
        return vector

    def pose(self) -> tuple[float, float, float]:
        return self.inputs.local.pose(self.episode_goal.frame)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        v, w = self.safe_command(action)
        self.stalled_steps += v == 0.0 and w == 0.0
        self.send(v, w)
        if self.steps:  # the observation came from a frame `listen_one_period` just took
            self.latencies.append(time.monotonic() - self.inputs.sensor_at)
        self.listen_one_period(time.monotonic())
        cfg = self.cfg.sim
        self.steps += 1
        odom = self.inputs.local.odom
        to_go_before = self.to_go
        obs = self.builder.next(self.inputs.frame, odom.v, odom.w, self.goal_vector(), self.pose())
        d = self.distance
        reward, event = step_reward(cfg, self.contact(), d, to_go_before, self.to_go, w)
        terminated = event is not None
        replaced = not same_goal(
            self.inputs.goal, self.episode_goal
        )  # a new goal: drive to it next
        truncated = not terminated and (self.steps >= cfg.max_steps or replaced)
        if truncated:
            event = "timeout"
        if terminated or truncated:
            self.stop_robot()
            self.ended[event] += 1
            self._goal_messages_at_end = self.inputs.goal_messages
            self.log.info(
                "episode end: %s after %d steps (%.2f m from the goal, nearest return %.3f m "
                "from the base's centre)",
                event,
                self.steps,
                d,
                self.nearest(),
            )
        return obs, float(reward), terminated, truncated, self.info(event)

    def listen_one_period(self, sent_at: float) -> None:
        """Until the first sensor frame after most of a control period; the watchdog."""
        period = self.cfg.sim.control_dt
        settle = sent_at + period - min(0.5 * self.inputs.sensor_interval, 0.5 * period)
        while True:
            got = self.inputs.pump()
            if not self.inputs.fresh():
                self.halt()
                continue
            if got and time.monotonic() >= settle:
                return
            self.wait(POLL_S)

    def halt(self) -> None:
        """Watchdog: a zero Twist now, then nothing until the data is fresh again."""
        if not self.halted:
            self.halted = True
            self.stop_robot()
            self.log.warning("stopped the robot: %s", "; ".join(self.inputs.missing()))
        while not self.inputs.fresh():
            self.inputs.report(waiting_for_goal=False)
            self.wait(POLL_S)
            self.inputs.pump()
        self.halted = False
        self.log.info("data fresh again: driving on")

    def info(self, event: str | None) -> dict[str, Any]:
        x, y, yaw = self.pose()
        return {
            "distance": self.distance,
            "pose": (x, y, yaw),
            "goal": (self.episode_goal.x, self.episode_goal.y),
            "event": event,
            "ranges": self.inputs.ranges if self.inputs.ranges is not None else np.zeros(0),
            "velocity": (self.inputs.local.odom.v, self.inputs.local.odom.w),
            "steps": self.steps,
            # A path policy's observation shows the plan; the guiding controllers (and
            # --controller) keep the straight line, as in the sim.
            **({"guidance_goal": self.guidance_goal} if self.follows_plan else {}),
        }

    def episode_counts(self) -> dict[str, int]:
        """Episodes ended so far and how (the closing line's; counted as they end, so a run
        stopped by a signal still counts them)."""
        return {"episodes": sum(self.ended.values()), "reached": self.ended["reach"]}

    def stats(self) -> dict[str, float]:
        lat = np.asarray(self.latencies[-1000:]) if self.latencies else np.zeros(1)
        return {
            "contacts": self.ended["crash"],
            "timeouts": self.ended["timeout"],
            "commands": self.published,
            "zero_twists": self.zero_twists,
            "estops": self.estops,
            "speed_capped": self.capped,
            "stalled_steps": self.stalled_steps,
            "bumper_presses": self.inputs.bumper_presses,
            "dropped": sum(s.dropped for s in self.inputs.subs()),
            **{m.ros_rejected_stat(t): s.dropped for t, s in self.inputs.by_topic().items()},
            "latency_p50_ms": float(np.percentile(lat, 50) * 1e3),
            "latency_p99_ms": float(np.percentile(lat, 99) * 1e3),
        }

    def close(self) -> None:
        if self._closing.is_set():
            return
        self._closing.set()
        self._guard.join(1.0)
        self.inputs.close()
        self.cmd_pub.close()
        self.link.close()
