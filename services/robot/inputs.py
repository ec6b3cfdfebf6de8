"""What the robot sends, as the actor's newest view of it: `RobotInputs`.

The subscriptions (services/robot/link.py) of the sensor the policy needs (``scan``, or the
depth image for depth policies, with its ``camera/depth/camera_info``), ``tf_static`` (the
laser's mount: services/robot/frames.py), ``odom``, ``goal_pose``, ``amcl_pose``, ``plan``
(a global planner's path, for policies that see it: services/robot/plan.py) and the bumper
(actor.ros_bumper_topic, if set); the newest sensor frame in the observation's layout
(services/robot/observe.py, services/robot/depth.py), the newest scan and its returns in
the base frame, the localisation, the goal and the plan; whether the data is fresh and
usable (the watchdog's test: a scan without a usable mount, or a depth image without
usable intrinsics, keeps the robot stopped); and the start-up report: every few seconds,
while the robot waits, what is missing and what arrives, and the set-up faults no waiting
cures (`RobotError`: a topic of the wrong type, a sensor the policy cannot use, a camera
narrower than the policy's). The other sensor's topic is watched only to tell that fault
apart.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from sguide.common.mount import LaserMount
from sguide.common.obs import ObsLayout
from sguide.common.transport import keys
from sguide.common.transport import ros2 as r
from sguide.services.robot.depth import CameraTooNarrow, CameraView, depth_frame, image_problem
from sguide.services.robot.frames import MountResolver
from sguide.services.robot.link import RosLink, RosSubscriber
from sguide.services.robot.observe import (
    CENTRED,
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


def scan_points(scan: r.Scan | None, mount: LaserMount = CENTRED) -> np.ndarray:
    """(m, 2) points in the base frame (x forward, y left, metres) of a scan's returns
    within its limits, the laser on `mount`; too-close readings (REP-117 ``-inf``) at
    range_min; none without a scan (a depth robot)."""
    if scan is None:
        return np.zeros((0, 2))
    rng = scan.ranges
    hit = np.isfinite(rng) & (rng >= scan.range_min) & (rng <= scan.range_max)
    close = np.isneginf(rng)
    dist = np.where(close, scan.range_min, rng)[hit | close]
    return mount.points(scan.angles()[hit | close], dist)


def intrinsics_key(c: r.CameraIntrinsics) -> tuple:
    """A camera's intrinsics without the stamp (the same camera in every camera_info)."""
    return (c.frame, c.width, c.height, c.fx, c.fy, c.cx, c.cy)


class RobotInputs:
    """The robot's topics, taken by `pump`; the newest frame, pose and goal."""

    def __init__(
        self,
        link: RosLink,
        layout: ObsLayout,
        watchdog_s: float,
        log: logging.Logger,
        mount: LaserMount | None = None,
        frames_wait_s: float = 2.0,
        bumper_topic: str = "",
    ) -> None:
        self.layout, self.watchdog_s, self.log = layout, watchdog_s, log
        self.depth = layout.kind == "depth"
        self.frames_wait_s = frames_wait_s
        # The laser's mount: `mount` (actor.ros_laser_mount) or tf_static's (frames.py).
        self.mounts = MountResolver(mount, frames_wait_s, log)

        def sub(topic: str, msgtype: str) -> RosSubscriber:
            return link.subscriber(topic, msgtype, check=lambda msg: refusal(topic, msg))

        self.scan_sub = link.subscriber(keys.ROS_SCAN, r.LASER_SCAN, check=self._scan_refusal)
        self.image_sub = link.subscriber(keys.ROS_DEPTH_IMAGE, r.IMAGE, check=self._image_refusal)
        self.odom_sub = sub(keys.ROS_ODOM, r.ODOMETRY)
        self.goal_sub = sub(keys.ROS_GOAL_POSE, r.POSE_STAMPED)
        self.amcl_sub = sub(keys.ROS_AMCL_POSE, r.POSE_COV_STAMPED)
        self.plan_sub = sub(keys.ROS_PLAN, r.PATH)
        self.camera_sub = sub(keys.ROS_CAMERA_INFO, r.CAMERA_INFO)
        self.tf_sub = sub(keys.ROS_TF_STATIC, r.TF_MESSAGE)
        self.bumper_topic = bumper_topic
        self.bumper_sub = sub(bumper_topic, r.BUMPER_EVENT) if bumper_topic else None
        self.view: CameraView | None = None  # the depth camera's, from camera_info
        self.points = np.zeros((0, 2))  # the newest scan's returns, base frame (laser)
        self.bumper_pressed = False  # any bumper pressed now
        self.bumper_presses = 0  # press events so far
        self._pressed: set[int] = set()  # the bumpers pressed now (0 left, 1 centre, 2 right)
        self._warned_no_camera_info = False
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
        self.goal_messages = 0  # valid goal_pose messages taken (polls with one or more)
        self.plan: r.Plan | None = None  # the newest plan (for whichever goal it was made)
        self.driving = False  # an episode has started: the set-up is past its start-up checks
        self.started = time.monotonic()
        self._next_report = self.started + REPORT_EVERY_S
        self._counted = {sub.key: 0 for sub in self.subs()}  # received at the last report
        self._counted_at = self.started

    def listened(self) -> list[str]:
        subs = [self.sensor_sub, self.odom_sub, self.goal_sub, self.amcl_sub]
        subs += [self.camera_sub] if self.depth else [self.tf_sub]
        subs += [self.bumper_sub] if self.bumper_sub is not None else []
        return [f"{s.key} ({s.msgtype.rsplit('/', 1)[-1]})" for s in subs]

    def _scan_refusal(self, scan: r.Scan) -> str | None:
        """A scan is refused when its frame is not the first scan's (frames.py)."""
        return self.mounts.scan_refusal(scan.frame)

    def _image_refusal(self, image: r.DepthImage) -> str | None:
        return image_problem(image, self.view)

    @property
    def mount(self) -> LaserMount | None:
        """The laser's mount in use; None while there is no usable one (the robot waits)."""
        return self.mounts.mount

    def take_transforms(self) -> None:
        """tf_static: every message (several publishers each send their own); each bad
        transform in one is dropped, counted and logged naming its frame."""
        for msg in self.tf_sub.poll_all():
            for problem in self.mounts.take(msg):
                self.tf_sub.reject(self.tf_sub.key, problem)
        if self.mounts.mount is None:
            self.mounts.update()  # the wait for a transform may be over

    def take_camera_info(self) -> None:
        """The depth camera's intrinsics: its view of the policy's field of view; a camera
        narrower than the policy's is a set-up fault (RobotError)."""
        info = self.camera_sub.poll()
        if info is None:
            return
        if self.view is not None and intrinsics_key(info) == intrinsics_key(self.view.camera):
            return  # the same camera (camera_info comes with every image)
        try:
            view = CameraView.of(info, self.layout)
        except CameraTooNarrow as e:
            raise RobotError(str(e)) from None
        self.log.info(view.describe(self.layout))
        self.view = view

    def camera_problem(self) -> str | None:
        """Why a depth image cannot be used yet: no camera_info within the wait (then the
        policy's field of view is taken, with a warning), or only bad ones (wait for a good
        one)."""
        if not self.depth or self.view is not None:
            return None
        if self.camera_sub.dropped:
            return f"no usable camera_info on {self.camera_sub.key}: {self.camera_sub.last_error}"
        if time.monotonic() - self.started < self.frames_wait_s:
            return f"waiting for camera_info on {self.camera_sub.key}"
        if not self._warned_no_camera_info:
            self._warned_no_camera_info = True
            self.log.warning(
                "no camera_info on %s (waited %g s): the depth image is taken to have the "
                "policy's field of view (%g° wide)",
                self.camera_sub.key,
                self.frames_wait_s,
                self.layout.fov_deg,
            )
        return None

    def take_bumper(self) -> None:
        if self.bumper_sub is None:
            return
        for event in self.bumper_sub.poll_all():
            if event.pressed and event.bumper not in self._pressed:
                self.bumper_presses += 1
                self._pressed.add(event.bumper)
            elif not event.pressed:
                self._pressed.discard(event.bumper)
        self.bumper_pressed = bool(self._pressed)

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
            self.goal_messages += 1
            self.take_goal(goal)
        plan = self.plan_sub.poll()
        if plan is not None:
            self.plan = plan
        self.take_bumper()
        if self.depth:
            self.take_camera_info()
        else:
            self.take_transforms()
        self.other_sub.poll()
        msg = self.sensor_sub.poll()
        if msg is None:
            return False
        if self.depth:
            usable = self.camera_problem() is None
            if usable:
                self.frame = depth_frame(msg, self.layout, self.view)
            self.frame_ok = usable and self.frame is not None
        else:
            self.scan_beams = len(msg.ranges)
            self.scan = msg
            mount = self.mounts.mount
            if mount is None:  # no usable mount yet: the robot stays stopped
                self.frame_ok = False
            else:
                resampled = resample_scan(msg, self.layout, mount)
                self.frame, self.frame_ok = scan_frame(resampled, self.layout), resampled.enough()
                self.ranges = self.layout.laser_ranges(self.frame)
                self.points = scan_points(msg, mount)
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
        elif self.depth and self.camera_problem():
            out.append(self.camera_problem())
        elif not self.depth and self.mounts.mount is None:
            out.append(f"no usable laser mount: {self.mounts.problem}")
        elif not self.frame_ok:
            out.append(f"the scan on {self.sensor_sub.key} has fewer than half its sectors valid")
        if self.mounts.changed_to:
            out.append(
                f"the scan's frame changed mid-run from {self.mounts.frame!r} to "
                f"{self.mounts.changed_to!r}: scans in it are refused"
            )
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
        if not self.depth and self.mounts.mount is None:
            self.tf_sub.requery()  # an older bridge's cache, whose publisher came late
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
            keys.ROS_CAMERA_INFO: self.camera_sub,
            keys.ROS_TF_STATIC: self.tf_sub,
            **({self.bumper_topic: self.bumper_sub} if self.bumper_sub is not None else {}),
        }

    def close(self) -> None:
        for sub in self.subs():
            sub.close()
