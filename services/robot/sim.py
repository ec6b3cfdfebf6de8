"""`sguide robot-sim`: the pybullet Turtlebot 2 behind a robot's ROS 2 topics, in real time.

For end-to-end tests and demos of the robot-side actor (`sguide actor --robot ros2`): the
sim's world, robot and laser (common/sim: the same scene, drive and ray-cast laser as
training) on the topics a Turtlebot puts on Zenoh, in either key format (services/robot/link.py):

- ``scan`` (sensor_msgs/LaserScan) at 10 Hz: ``--beams N`` beams over ``--fov-deg`` (a
  360° scanner by default: not the policy's 40 over 240°, so the actor must resample),
  REP-117 values (``inf`` where a beam hits nothing within range);
  depth worlds: ``camera/depth/image_raw`` (sensor_msgs/Image, ``--depth-encoding``
  32FC1 metres or 16UC1 millimetres, NaN / 0 where nothing is within range) instead;
- ``odom`` (nav_msgs/Odometry, frame ``odom``) at 25 Hz, the executed (v, ω) as its twist;
- ``goal_pose`` (geometry_msgs/PoseStamped) once a second: ``--goals N`` goals drawn as
  training draws them (seeded), the next one after the robot comes within reach of the
  current one, none after the last; ``--goal-frame odom|map``; a goal not reached within
  ``--goal-timeout`` seconds is abandoned and the robot put back at the start;
- ``--plan``: ``plan`` (nav_msgs/Path, in the goal's frame) once a second while a goal is
  open: the path from the robot to the goal planned on the world's map, as a global planner
  (nav2's planner_server) replans it (common/sim/geodesic.py `GeodesicField.path`);
- ``--amcl``: ``amcl_pose`` (PoseWithCovarianceStamped, ``map``) at 2 Hz, while odometry
  is offset from the map by ``--odom-offset X Y YAW`` (so only a map-aware actor reaches
  map-frame goals);
- ``tf_static`` (tf2_msgs/TFMessage, TRANSIENT_LOCAL, as robot_state_publisher sends it):
  ``base_footprint -> base_link -> laser`` (the laser where ``--laser-mount x,y,yaw[,roll]``
  puts it: offset in metres, yaw in radians, roll pi upside down; the simulated laser is
  cast from there, so its scan is what such a mounted laser reports) and ``base_link ->
  camera``; ``camera/depth/camera_info`` (sensor_msgs/CameraInfo) with each depth image, for
  a camera of ``--camera-fov-deg`` and ``--camera-size`` (default: the policy's). ``--no-frames``
  publishes neither (a robot whose drivers do not);
- ``events/bumper`` (kobuki_ros_interfaces/BumperEvent, a Kobuki's): the centre bumper
  pressed when the base touches something, released when it no longer does;
- ``cmd_vel`` (geometry_msgs/Twist) in; the last command drives (clipped to the robot's
  bounds) until a newer one arrives; a bump stops the robot where it touched.

``--eval-goals``: the goals and start headings of ``sguide eval --seed S --episodes N``
(sample_goal_set): before each goal the robot is put at the world's start with that heading,
as the evaluation resets its env, so the robot path runs the same starts and goals as the
sim's evaluation (scripts/robot_vs_eval.py compares them). After each goal it stands
RESET_PAUSE_S where it ended (the actor sees its goal reached) before it is put back.
``--record FILE``: one JSON line per goal (its outcome, time, bumps, the nearest the base
came to an obstacle, its longest standstill).

The sim's clock never runs ahead of the wall clock, and when this process is held off the
CPU (a loaded machine) it waits instead of running the missed ticks back to back: a burst
of ticks would drive the robot blind on its last command, farther than any real robot
moves between two scans. Such a stall shows as `stalls` (and `stalled_s`) in the summary.

One JSON line at exit: goals reached, bumps, commands received, stalls, standstills (a
standstill: the robot did not move for STANDSTILL_S while a goal was open and commands
came), the nearest the base came to an obstacle, run time.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import replace

import numpy as np
import pybullet as p
import zenoh

from sguide.common import processes
from sguide.common.config import SimConfig
from sguide.common.mount import LaserMount
from sguide.common.obs import ObsLayout
from sguide.common.sim.geodesic import GeodesicField
from sguide.common.sim.goals import sample_goal, sample_goal_set, start_yaw
from sguide.common.sim.motion import KinematicDrive, base_clearance
from sguide.common.sim.occupancy import occupancy
from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.scene import build_scene
from sguide.common.sim.sensors import DepthCamera, Laser, rep117_scan
from sguide.common.transport import bus, keys
from sguide.common.transport import ros2 as r
from sguide.services.robot.link import LinkConfig, RosLink

PROG = "sguide robot-sim"
TICK_S = 0.02  # 50 Hz simulation tick: odom every 2nd, scan every 5th
STALL_S = TICK_S  # behind the wall clock by more than this: a stall, not caught up
ODOM_EVERY, SCAN_EVERY, GOAL_EVERY, AMCL_EVERY = 2, 5, 50, 25
RANGE_MIN = 0.12
RESET_PAUSE_S = 1.0  # --eval-goals: standing where a goal ended before the next start
STANDSTILL_S = 3.0  # not moving this long with a goal open: a standstill
CLEARANCE_UP_TO = 0.5  # the nearest-obstacle figures look this far
BASE_FRAME, BASE_LINK, LASER_FRAME, CAMERA_FRAME = "base_footprint", "base_link", "laser", "camera"
BASE_LINK_Z = 0.0102  # base_link above base_footprint (a Turtlebot 2's URDF)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    ap.add_argument("--world", default="stage", help="shipped world name or world file")
    ap.add_argument("--namespace", default="", help="ROS namespace of the topics (e.g. bot1)")
    ap.add_argument("--keys", default="bridge", choices=keys.ROS_KEY_FORMATS)
    ap.add_argument("--domain-id", type=int, default=0, help="ROS_DOMAIN_ID (rmw-zenoh keys)")
    ap.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh router endpoint")
    ap.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="listen as a peer instead"
    )
    ap.add_argument("--goals", type=int, default=1, metavar="N", help="goals to publish")
    ap.add_argument("--goal-frame", default="odom", choices=("odom", "map"))
    ap.add_argument("--beams", type=int, default=360, metavar="N", help="laser beams per scan")
    ap.add_argument("--fov-deg", type=float, default=360.0, help="laser field of view")
    ap.add_argument("--depth-encoding", default="32FC1", choices=tuple(r.IMAGE_ENCODINGS))
    ap.add_argument("--seed", type=int, default=0, help="seed of the goals and the heading")
    ap.add_argument("--yaw", type=float, default=None, help="start heading (default: world's)")
    ap.add_argument("--amcl", action="store_true", help="publish amcl_pose (map frame)")
    ap.add_argument(
        "--plan",
        action="store_true",
        help="publish a planned path to the current goal on plan once a second (as nav2's "
        "planner_server would), for policies trained with sim.goal_observation = path",
    )
    ap.add_argument(
        "--odom-offset",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("X", "Y", "YAW"),
        help="pose of the map origin in the odom frame (with --amcl)",
    )
    ap.add_argument(
        "--goal-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="a goal not reached in S seconds is abandoned: the robot goes back to the start "
        "(as a person would put it back) and the next goal is published (0: never)",
    )
    ap.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0: never)")
    ap.add_argument(
        "--laser-mount",
        default="0,0,0",
        metavar="X,Y,YAW[,ROLL]",
        help="the laser's pose on the base (m, m, rad[, rad: pi = upside down]), published on "
        "tf_static; its scan is what a laser mounted so reports (default: centre, forward)",
    )
    ap.add_argument(
        "--camera-fov-deg",
        type=float,
        default=None,
        help="depth worlds: the camera's horizontal field of view (default: the policy's, "
        "sim.depth_fov_deg); published on camera_info",
    )
    ap.add_argument(
        "--camera-size",
        default=None,
        metavar="WxH",
        help="depth worlds: the camera's image size in pixels (default: the policy's, 80x60)",
    )
    ap.add_argument(
        "--no-frames", action="store_true", help="publish neither tf_static nor camera_info"
    )
    ap.add_argument(
        "--eval-goals",
        action="store_true",
        help="the goals and headings of `sguide eval --seed S --episodes N` (N = --goals), each "
        "from the world's start (module docstring)",
    )
    ap.add_argument("--record", default=None, metavar="FILE", help="one JSON line per goal")
    ap.add_argument(
        "--exit-when-done", action="store_true", help="exit once the last goal has ended"
    )
    return ap


def camera_size(text: str | None, cfg: SimConfig) -> tuple[int, int]:
    if text is None:
        return cfg.depth_width, cfg.depth_height
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--camera-size {text!r}: expected WxH, e.g. 640x480") from None
    if w < 2 or h < 2:
        raise ValueError(f"--camera-size {text!r}: at least 2x2 pixels")
    return w, h


def scanner_layout(beams: int, fov_deg: float, max_range: float) -> ObsLayout:
    """The simulated scanner's beams: a full circle has no duplicate beam at ±180°."""
    if beams < 2 or not 0 < fov_deg <= 360:
        raise ValueError(f"--beams {beams} / --fov-deg {fov_deg}: need >= 2 beams, 0 < fov <= 360")
    span = fov_deg * (beams - 1) / beams if fov_deg == 360 else fov_deg
    return ObsLayout(kind="laser", stack=1, beams=beams, fov_deg=span, max_range=max_range)


class RobotSim:
    """The sim robot and its topics; `tick` advances it by TICK_S."""

    def __init__(self, args: argparse.Namespace, session: zenoh.Session, log: logging.Logger):
        self.args, self.log = args, log
        self.world = resolve_world(args.world)
        cfg = self.cfg = replace(SimConfig(), control_dt=TICK_S)
        self.client = p.connect(p.DIRECT)
        self.scene = build_scene(self.client, self.world)
        self.drive = KinematicDrive(self.scene, cfg)
        self.rng = np.random.default_rng(args.seed)
        self.mount = LaserMount.parse(args.laser_mount, ",")
        self.starts: list[float] = []  # --eval-goals: each goal's start heading
        if args.eval_goals:
            pairs = sample_goal_set(self.world, max(0, args.goals), args.seed)
            self.goals = [tuple(goal) for goal, _ in pairs]
            self.starts = [float(yaw) for _, yaw in pairs]
            yaw = self.starts[0] if self.starts else 0.0
        else:
            self.goals = [sample_goal(self.world, self.rng) for _ in range(max(0, args.goals))]
            yaw = args.yaw if args.yaw is not None else start_yaw(self.world, self.rng)
        self.drive.reset(*self.world.start, yaw)
        self.link = RosLink(
            session, LinkConfig(args.keys, args.namespace, args.domain_id, "robot_sim"), log
        )
        self.depth = self.world.sensor == "depth"
        if self.depth:
            width, height = camera_size(args.camera_size, cfg)
            fov = args.camera_fov_deg if args.camera_fov_deg is not None else cfg.depth_fov_deg
            if not 0 < fov < 180:
                raise ValueError(f"--camera-fov-deg {fov}: must be in (0, 180)")
            lay = ObsLayout(
                "depth", 1, fov_deg=fov, max_range=cfg.depth_range, height=height, width=width
            )
            self.camera = DepthCamera(self.client, lay, cfg.camera_height, cfg.camera_near)
            self.image_pub = self.link.publisher(keys.ROS_DEPTH_IMAGE, r.IMAGE)
            f = (width / 2) / math.tan(math.radians(fov) / 2)  # square pixels, centred
            self.intrinsics = (width, height, f, f, width / 2 - 0.5, height / 2 - 0.5)
            self.camera_info_pub = self.link.publisher(keys.ROS_CAMERA_INFO, r.CAMERA_INFO)
        else:
            self.scanner = scanner_layout(args.beams, args.fov_deg, cfg.laser_range)
            self.laser = Laser(self.world, self.scanner, cfg.laser_height, mount=self.mount)
            self.scan_pub = self.link.publisher(keys.ROS_SCAN, r.LASER_SCAN)
        self.tf_pub = self.link.publisher(keys.ROS_TF_STATIC, r.TF_MESSAGE)
        self.bumper_pub = self.link.publisher(keys.ROS_BUMPER, r.BUMPER_EVENT)
        if not args.no_frames:
            self.tf_pub.put(r.encode_transforms(time.time(), self.static_transforms()))
        self.odom_pub = self.link.publisher(keys.ROS_ODOM, r.ODOMETRY)
        self.goal_pub = self.link.publisher(keys.ROS_GOAL_POSE, r.POSE_STAMPED)
        self.amcl_pub = self.link.publisher(keys.ROS_AMCL_POSE, r.POSE_COV_STAMPED)
        self.plan_pub = self.link.publisher(keys.ROS_PLAN, r.PATH)
        self.grid = occupancy(self.world) if args.plan else None
        self.field: GeodesicField | None = None  # the current goal's (with --plan)
        self.cmd = self.link.subscriber(keys.ROS_CMD_VEL, r.TWIST)
        self.command = (0.0, 0.0)
        self.executed = (0.0, 0.0)
        self.ticks = self.reached = self.bumps = self.commands = 0
        self.goal_index = 0
        self.goal_due = 0  # tick at which the current goal is published next
        self.goal_since = time.time()
        self.abandoned = 0
        self.stalls, self.stalled_s = 0, 0.0
        self.bumping = False  # the centre bumper pressed (as published)
        self.paused_until = 0.0  # --eval-goals: standing where a goal ended until then
        self.put_back = False  # --eval-goals: the robot goes to the start after the pause
        self.goal_record = self.new_record()
        self.records: list[dict] = []
        self.standstills = 0
        self.min_clearance = math.inf
        if self.mount != LaserMount():
            log.info("laser mounted at %s", self.mount.describe())
        log.info(
            "robot-sim: world %s, %s keys, publishing %s; listening on %s; %d goal(s)",
            self.world.name, args.keys,
            ", ".join(pub.key for pub in self.publishers()), self.cmd.key, len(self.goals),
        )  # fmt: skip

    def publishers(self) -> list:
        sensor = self.image_pub if self.depth else self.scan_pub
        extra = [self.amcl_pub] * self.args.amcl + [self.plan_pub] * self.args.plan
        frames = [] if self.args.no_frames else [self.tf_pub]
        frames += [self.camera_info_pub] if self.depth and not self.args.no_frames else []
        return [sensor, self.odom_pub, self.goal_pub, *frames, self.bumper_pub, *extra]

    def static_transforms(self) -> list[r.Transform]:
        """The robot's tf_static: base_footprint -> base_link -> laser (the mount), camera."""
        trans, rot = self.mount.as_pose()
        laser_z = self.cfg.laser_height - BASE_LINK_Z
        camera_z = self.cfg.camera_height - BASE_LINK_Z
        return [
            r.Transform(BASE_FRAME, BASE_LINK, (0.0, 0.0, BASE_LINK_Z), (0.0, 0.0, 0.0, 1.0)),
            r.Transform(BASE_LINK, LASER_FRAME, (trans[0], trans[1], laser_z), rot),
            r.Transform(BASE_LINK, CAMERA_FRAME, (0.0, 0.0, camera_z), (0.0, 0.0, 0.0, 1.0)),
        ]

    def new_record(self) -> dict:
        return {"bumps": 0, "min_clearance_m": math.inf, "standstill_s": 0.0, "still_s": 0.0,
                "commands": 0}  # fmt: skip

    # -- frames ------------------------------------------------------------------
    def odom_pose(self) -> tuple[float, float, float]:
        """The robot's pose in the odom frame: the map pose seen from the odom offset."""
        ox, oy, oyaw = self.args.odom_offset
        d = self.drive
        c, s = math.cos(oyaw), math.sin(oyaw)
        return ox + c * d.x - s * d.y, oy + s * d.x + c * d.y, d.yaw + oyaw

    def goal_in_frame(self, goal: tuple[float, float]) -> tuple[float, float]:
        return tuple(self.in_goal_frame(np.array([goal]))[0])

    def in_goal_frame(self, points: np.ndarray) -> np.ndarray:
        """(n, 2) map points in the goal's frame (odom: seen from the odom offset)."""
        if self.args.goal_frame == "map":
            return points
        ox, oy, oyaw = self.args.odom_offset
        c, s = math.cos(oyaw), math.sin(oyaw)
        x, y = points[:, 0], points[:, 1]
        return np.column_stack([ox + c * x - s * y, oy + s * x + c * y])

    # -- one tick ------------------------------------------------------------------
    def tick(self) -> None:
        cfg, now = self.cfg, time.time()
        msg = self.cmd.poll()
        if msg is not None:
            self.commands += 1
            self.goal_record["commands"] += 1
            v = min(max(msg.v, -cfg.v_max), cfg.v_max)  # the base's limits, not the policy's
            w = min(max(msg.w, -cfg.w_max), cfg.w_max)
            self.command = (v, w)
        if now < self.paused_until:  # --eval-goals: a person is about to put it back
            self.command = (0.0, 0.0)
        d = self.drive
        before = (d.x, d.y, d.yaw)
        bumped = d.step(*self.command)
        if bumped:  # a bump: the base stops where it touched
            self.bumps += 1
            self.goal_record["bumps"] += 1
            d.reset(*before)
            self.command = self.executed = (0.0, 0.0)
        else:
            self.executed = self.command
        if bumped != self.bumping:  # the Kobuki's centre bumper, on each change
            self.bumping = bumped
            self.bumper_pub.put(r.encode_bumper(1, bumped))
        self.watch_goal(now)
        self.ticks += 1
        if self.ticks % ODOM_EVERY == 0:
            self.odom_pub.put(r.encode_odometry(now, *self.odom_pose(), *self.executed))
        if self.ticks % SCAN_EVERY == 0:
            self.publish_sensor(now)
        if self.args.amcl and self.ticks % AMCL_EVERY == 0:
            self.amcl_pub.put(r.encode_pose_cov_stamped(now, "map", d.x, d.y, d.yaw))
        self.update_goal(now)

    def watch_goal(self, now: float) -> None:
        """The open goal's figures: the nearest the base comes to anything, standstills."""
        if self.goal_index >= len(self.goals) or now < self.paused_until:
            return
        rec = self.goal_record
        gap = base_clearance(self.scene, CLEARANCE_UP_TO)
        rec["min_clearance_m"] = min(rec["min_clearance_m"], gap)
        if rec["commands"] and self.executed == (0.0, 0.0):
            rec["still_s"] += TICK_S
            rec["standstill_s"] = max(rec["standstill_s"], rec["still_s"])
        else:
            rec["still_s"] = 0.0

    def end_goal(self, outcome: str, now: float) -> None:
        """Record the goal that ended; the next one (--eval-goals: after RESET_PAUSE_S)."""
        rec = self.goal_record
        rec.pop("still_s")
        goal = self.goals[self.goal_index]
        rec = {"goal": self.goal_index, "xy": [round(goal[0], 3), round(goal[1], 3)],
               "outcome": outcome, "seconds": round(now - self.goal_since, 2), **rec}  # fmt: skip
        rec["min_clearance_m"] = round(min(rec["min_clearance_m"], CLEARANCE_UP_TO), 4)
        rec["standstill_s"] = round(rec["standstill_s"], 2)
        self.standstills += rec["standstill_s"] >= STANDSTILL_S
        self.min_clearance = min(self.min_clearance, rec["min_clearance_m"])
        self.records.append(rec)
        if self.args.record:
            with open(self.args.record, "a") as out:
                out.write(json.dumps(rec) + "\n")
        self.goal_index += 1
        self.goal_record = self.new_record()
        self.goal_since = now
        self.goal_due = self.ticks
        if self.args.eval_goals and self.goal_index < len(self.goals):
            self.paused_until = now + RESET_PAUSE_S
            self.put_back = True

    def publish_sensor(self, now: float) -> None:
        if self.depth:
            d = self.drive
            h = self.camera.height_px
            frame = self.camera.frame(d.x, d.y, d.yaw).reshape(h, -1)
            metres = np.where(frame >= 1.0, np.nan, frame * self.cfg.depth_range)
            if self.args.depth_encoding == "16UC1":
                metres = np.nan_to_num(metres * 1000.0, nan=0.0)  # 0 = no return
            image = r.encode_image(now, CAMERA_FRAME, metres, self.args.depth_encoding)
            self.image_pub.put(image)
            if not self.args.no_frames:
                info = r.encode_camera_info(now, CAMERA_FRAME, *self.intrinsics)
                self.camera_info_pub.put(info)
            return
        lay = self.scanner
        d = self.drive
        ranges = rep117_scan(self.laser.fractions((d.x, d.y, d.yaw)), lay.max_range)
        ranges = np.where(ranges < RANGE_MIN, -np.inf, ranges)  # too close for the scanner
        half = math.radians(lay.fov_deg) / 2
        increment = 2 * half / (lay.beams - 1)
        scan = r.encode_scan(now, LASER_FRAME, -half, increment, RANGE_MIN, lay.max_range, ranges)
        self.scan_pub.put(scan)

    def update_goal(self, now: float) -> None:
        """Publish the current goal once a second; after a reach, the next one at once."""
        if self.goal_index >= len(self.goals):
            return
        goal = self.goals[self.goal_index]
        d = self.drive
        if now < self.paused_until:
            return
        if self.put_back:  # --eval-goals: the pause is over, the next goal's start
            self.put_back = False
            d.reset(*self.world.start, self.starts[self.goal_index])
            self.goal_since = now
        if math.hypot(goal[0] - d.x, goal[1] - d.y) < self.cfg.reach_distance:
            self.reached += 1
            self.log.info("goal %d reached at (%.2f, %.2f)", self.goal_index + 1, d.x, d.y)
            self.end_goal("reach", now)
        elif self.args.goal_timeout and now - self.goal_since > self.args.goal_timeout:
            self.abandoned += 1
            self.log.info("goal %d abandoned after %gs: robot back at the start",
                          self.goal_index + 1, self.args.goal_timeout)  # fmt: skip
            self.end_goal("abandoned", now)
            if not self.args.eval_goals:
                self.drive.reset(*self.world.start, d.yaw)  # as a person puts the robot back
        elif self.ticks >= self.goal_due:
            self.goal_due = self.ticks + GOAL_EVERY
            gx, gy = self.goal_in_frame(goal)
            self.goal_pub.put(r.encode_pose_stamped(now, self.args.goal_frame, gx, gy))
            if self.args.plan:
                self.publish_plan(now, goal)

    def publish_plan(self, now: float, goal: tuple[float, float]) -> None:
        """The path from the robot to `goal` on the world's map, in the goal's frame."""
        if self.field is None or self.field.goal != goal:
            self.field = GeodesicField(self.grid, goal)
        path = self.field.path(self.drive.x, self.drive.y)
        if path is not None:  # None: the robot stands where no free cell reaches the goal
            frame = self.args.goal_frame
            self.plan_pub.put(r.encode_path(now, frame, self.in_goal_frame(path)))

    def next_tick_after(self, due: float, now: float) -> float:
        """When the tick after the one that was `due` runs: TICK_S later, or `now` if that is
        already more than STALL_S past (this process was held off the CPU: the missed ticks
        are skipped, not run in a burst; counted in `stalls` / `stalled_s`)."""
        late = now - (due + TICK_S)
        if late <= STALL_S:
            return due + TICK_S
        self.stalls += 1
        self.stalled_s += late
        if late > 0.25:
            self.log.warning("held off the CPU for %.2f s: the sim's clock waited", late)
        return now

    def summary(self, seconds: float) -> dict:
        return {
            "goals": len(self.goals),
            "reached": self.reached,
            "abandoned": self.abandoned,
            "bumps": self.bumps,
            "commands": self.commands,
            "stalls": self.stalls,
            "stalled_s": round(self.stalled_s, 2),
            "standstills": self.standstills,
            "min_clearance_m": round(min(self.min_clearance, CLEARANCE_UP_TO), 4),
            "seconds": round(seconds, 2),
            "cmd_dropped": self.cmd.dropped,
        }

    def close(self) -> None:
        self.cmd.close()
        for pub in (self.odom_pub, self.goal_pub, self.amcl_pub, self.plan_pub):
            pub.close()
        for pub in (self.tf_pub, self.bumper_pub):
            pub.close()
        if self.depth:
            self.camera_info_pub.close()
        (self.image_pub if self.depth else self.scan_pub).close()
        self.link.close()
        p.disconnect(physicsClientId=self.client)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    log = logging.getLogger("robot-sim")
    stop = processes.install_shutdown()
    mode = "client" if args.connect else "peer"
    try:
        conf = bus.zenoh_config(
            mode, args.connect or (), args.listen or (), connect_timeout_ms=5000
        )
        session = zenoh.open(conf)
    except (ValueError, zenoh.ZError) as e:
        print(f"{PROG}: cannot open a Zenoh session ({', '.join(args.connect or [])}): {e}",
              file=sys.stderr)  # fmt: skip
        return 1
    try:
        try:
            sim = RobotSim(args, session, log)
        except ValueError as e:
            print(f"{PROG}: {e}", file=sys.stderr)
            return 2
        started = next_tick = time.monotonic()
        try:
            while not stop.is_set():
                sim.tick()
                next_tick = sim.next_tick_after(next_tick, time.monotonic())
                if args.duration and next_tick - started >= args.duration:
                    break
                if args.exit_when_done and sim.goal_index >= len(sim.goals):
                    break
                stop.wait(max(0.0, next_tick - time.monotonic()))
        finally:
            print(json.dumps(sim.summary(time.monotonic() - started)), flush=True)
            sim.close()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
