"""What the robot sends, as the actor's newest view of it: `RobotInputs`.

The subscriptions (services/robot/link.py) of the sensor the policy needs (``scan``, or the
depth image for depth policies), ``odom``, ``goal_pose``, ``amcl_pose`` and ``plan`` (a
global planner's path, for policies that see it: services/robot/plan.py); the newest sensor
frame in the observation's layout (services/robot/observe.py, services/robot/depth.py), the
newest scan, the localisation, the goal and the plan; whether the data is fresh
(the watchdog's test); and the start-up report: every few seconds, while the robot waits, what is missing and what arrives,
and the set-up faults no waiting cures (`RobotError`: a topic of the wrong type, a sensor
the policy cannot use). The other sensor's topic is watched only to tell that fault apart.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from sguide.common.obs import ObsLayout
from sguide.common.transport import keys
from sguide.common.transport import ros2 as r
from sguide.services.robot.depth import depth_frame
from sguide.services.robot.link import RosLink, RosSubscriber
from sguide.services.robot.observe import (
    GOAL_FRAMES,
    Localisation,
    resample_scan,
    same_goal,
    scan_frame,
)

REPORT_EVERY_S = 3.0
MISMATCH_AFTER_S = 3.0  # the other sensor only, this long: the policy cannot drive this robot


class RobotError(RuntimeError):
    """A robot set-up the actor cannot drive (wrong message type, wrong sensor): one line."""


def refusal(topic: str, msg: object) -> str | None:
    """Why the actor drops a decoded message of `topic` (its frame), or None: it takes it.
    The actor's checks beyond the decoder's, made on every message its subscriptions take
    (`sguide bench fuzz` tells valid mutations by them too)."""
    if topic == keys.ROS_AMCL_POSE and msg.frame != "map":
        return f"amcl_pose in frame {msg.frame!r}, not map"
    if topic == keys.ROS_GOAL_POSE and msg.frame not in GOAL_FRAMES:
        return f"goal in frame {msg.frame!r}, not one of {GOAL_FRAMES}"
    if topic == keys.ROS_PLAN and msg.frame not in GOAL_FRAMES:
        return f"plan in frame {msg.frame!r}, not one of {GOAL_FRAMES}"
    return None


def scan_points(scan: r.Scan | None) -> np.ndarray:
    """(m, 2) points (x forward, y left, metres) of a scan's returns within its limits;
    too-close readings (REP-117 ``-inf``) at range_min; none without a scan (a depth
    robot). The scanner is taken to sit at the robot's centre, facing forward, as the
    observation takes it."""
    if scan is None:
        return np.zeros((0, 2))
    rng = scan.ranges
    hit = np.isfinite(rng) & (rng >= scan.range_min) & (rng <= scan.range_max)
    close = np.isneginf(rng)
    dist = np.where(close, scan.range_min, rng)[hit | close]
    bearing = scan.angles()[hit | close]
    return np.column_stack([dist * np.cos(bearing), dist * np.sin(bearing)])


class RobotInputs:
    """The robot's topics, taken by `pump`; the newest frame, pose and goal."""

    def __init__(
        self, link: RosLink, layout: ObsLayout, watchdog_s: float, log: logging.Logger
    ) -> None:
        self.layout, self.watchdog_s, self.log = layout, watchdog_s, log
        self.depth = layout.kind == "depth"

        def sub(topic: str, msgtype: str) -> RosSubscriber:
            return link.subscriber(topic, msgtype, check=lambda msg: refusal(topic, msg))

        self.scan_sub = sub(keys.ROS_SCAN, r.LASER_SCAN)
        self.image_sub = sub(keys.ROS_DEPTH_IMAGE, r.IMAGE)
        self.odom_sub = sub(keys.ROS_ODOM, r.ODOMETRY)
        self.goal_sub = sub(keys.ROS_GOAL_POSE, r.POSE_STAMPED)
        self.amcl_sub = sub(keys.ROS_AMCL_POSE, r.POSE_COV_STAMPED)
        self.plan_sub = sub(keys.ROS_PLAN, r.PATH)
        self.sensor_sub = self.image_sub if self.depth else self.scan_sub
        self.other_sub = self.scan_sub if self.depth else self.image_sub
        self.local = Localisation()
        self.frame: np.ndarray | None = None  # newest sensor frame (observation layout)
        self.ranges: np.ndarray | None = None  # newest ranges per beam, metres (laser)
        self.scan: r.Scan | None = None  # the newest scan as the driver sent it (laser)
        self.scan_beams = 0  # beams of the newest scan as the driver sent it
        self.frame_ok = False  # enough valid sectors (laser); any image is usable
        self.sensor_at = self.odom_at = -math.inf
        self.sensor_interval = 0.1  # measured between frames
        self.goal: r.Pose2D | None = None
        self.plan: r.Plan | None = None  # the newest plan (for whichever goal it was made)
        self.driving = False  # an episode has started: the set-up is past its start-up checks
        self.started = time.monotonic()
        self._next_report = self.started + REPORT_EVERY_S
        self._counted = {sub.key: 0 for sub in self.subs()}  # received at the last report
        self._counted_at = self.started

    def listened(self) -> list[str]:
        subs = [self.sensor_sub, self.odom_sub, self.goal_sub, self.amcl_sub]
        return [f"{s.key} ({s.msgtype.rsplit('/', 1)[-1]})" for s in subs]

    # -- receiving ------------------------------------------------------------------
    def pump(self) -> bool:
        """Take what arrived; True when a new sensor frame did."""
        now = time.monotonic()
        odom = self.odom_sub.poll()
        if odom is not None:
            self.local.take_odom(odom)
            self.odom_at = now
        amcl = self.amcl_sub.poll()  # in the map frame (`refusal` dropped the others)
        if amcl is not None:
            first = not self.local.amcl
            self.local.take_amcl(amcl)
            if first and self.local.amcl:
                self.log.info("amcl_pose arrived: localising in the map frame from now on")
        goal = self.goal_sub.poll()
        if goal is not None:
            self.take_goal(goal)
        plan = self.plan_sub.poll()
        if plan is not None:
            self.plan = plan
        self.other_sub.poll()
        msg = self.sensor_sub.poll()
        if msg is None:
            return False
        if self.depth:
            self.frame, self.frame_ok = depth_frame(msg, self.layout), True
        else:
            resampled = resample_scan(msg, self.layout)
            self.scan_beams = len(msg.ranges)
            self.frame, self.frame_ok = scan_frame(resampled, self.layout), resampled.enough()
            self.ranges = self.layout.laser_ranges(self.frame)
            self.scan = msg
        if self.sensor_at > -math.inf:
            self.sensor_interval = 0.8 * self.sensor_interval + 0.2 * (now - self.sensor_at)
        self.sensor_at = now
        return True

    def take_goal(self, goal: r.Pose2D) -> None:
        """A new goal (in one of GOAL_FRAMES: the subscription refused the others)."""
        if not same_goal(goal, self.goal):
            self.log.info("new goal (%.2f, %.2f) in the %s frame", goal.x, goal.y, goal.frame)
            if goal.frame == "map" and not self.local.amcl:
                self.log.warning("goal in the map frame but no amcl_pose yet: map = odom for now")
            self.goal = goal

    def fresh(self) -> bool:
        now, limit = time.monotonic(), self.watchdog_s
        return now - self.sensor_at <= limit and now - self.odom_at <= limit and self.frame_ok

    def missing(self) -> list[str]:
        """What keeps the robot from moving, in words."""
        now, limit = time.monotonic(), self.watchdog_s
        out = []
        sensor = "depth image" if self.depth else "scan"
        if not self.sensor_sub.received:
            out.append(f"no {sensor} on {self.sensor_sub.key} yet")
        elif now - self.sensor_at > limit:
            out.append(f"no {sensor} on {self.sensor_sub.key} for {now - self.sensor_at:.1f}s")
        elif not self.frame_ok:
            out.append(f"the scan on {self.sensor_sub.key} has fewer than half its sectors valid")
        if not self.odom_sub.received:
            out.append(f"no odom on {self.odom_sub.key} yet")
        elif now - self.odom_at > limit:
            out.append(f"no odom on {self.odom_sub.key} for {now - self.odom_at:.1f}s")
        return out

    def report(self, waiting_for_goal: bool, waiting_for_plan: bool = False) -> None:
        """Every few seconds while waiting: what is missing, what arrives; start-up faults."""
        now = time.monotonic()
        if now < self._next_report:
            return
        self._next_report = now + REPORT_EVERY_S
        self.check_setup(now)
        missing = self.missing()
        if waiting_for_goal:
            missing.append(
                f"no goal yet: send one on {self.goal_sub.key} (RViz's 2D Goal Pose)"
                if self.goal is None
                else f"waiting for a new goal on {self.goal_sub.key} (the last one is done)"
            )
        elif waiting_for_plan:
            missing.append(
                f"no plan to this goal on {self.plan_sub.key} yet (nav_msgs/Path, e.g. nav2's "
                "planner_server: the policy was trained to follow a planned path)"
            )
        elapsed = max(1e-9, now - self._counted_at)
        got = []
        for sub in (self.sensor_sub, self.odom_sub, self.amcl_sub, self.plan_sub):
            if sub.received:
                rate = (sub.received - self._counted[sub.key]) / elapsed
                got.append(f"{sub.key} {rate:.1f} Hz")
            self._counted[sub.key] = sub.received
        self._counted_at = now
        if self.scan_beams and not self.depth and self.sensor_sub.received:
            lay = self.layout
            got[0] += (
                f" ({self.scan_beams} beams, resampled to {lay.beams} over {lay.fov_deg:g} deg)"
            )
        dropped = sum(s.dropped for s in self.subs())
        tail = f"; dropped {dropped} bad message(s)" if dropped else ""
        self.log.info(
            "waiting: %s; receiving: %s%s", "; ".join(missing) or "-", ", ".join(got) or "-", tail
        )

    def check_setup(self, now: float) -> None:
        """Start-up faults that no waiting can cure: one clear error. Once the robot has
        driven, a message of the wrong type (on a topic with no valid one yet: amcl_pose,
        the other sensor's) is a bad message like any other: dropped and counted."""
        if self.driving:
            return
        for sub in self.subs():
            if sub.wrong_type and not sub.received:
                raise RobotError(f"topic {sub.key}: {sub.wrong_type}")
        if (
            not self.sensor_sub.received
            and self.other_sub.received
            and now - self.started > MISMATCH_AFTER_S
        ):
            need, have = ("depth", "laser") if self.depth else ("laser", "depth")
            raise RobotError(
                f"sensor mismatch: the policy needs a {need} sensor on {self.sensor_sub.key}, "
                f"but the robot sends {have} data on {self.other_sub.key} only"
            )

    def subs(self) -> list:
        return list(self.by_topic().values())

    def by_topic(self) -> dict[str, RosSubscriber]:
        """The subscriptions by ROS topic name (keys.ROS_*)."""
        return {
            keys.ROS_SCAN: self.scan_sub,
            keys.ROS_DEPTH_IMAGE: self.image_sub,
            keys.ROS_ODOM: self.odom_sub,
            keys.ROS_GOAL_POSE: self.goal_sub,
            keys.ROS_AMCL_POSE: self.amcl_sub,
            keys.ROS_PLAN: self.plan_sub,
        }

    def close(self) -> None:
        for sub in self.subs():
            sub.close()
