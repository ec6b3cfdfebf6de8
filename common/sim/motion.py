"""The two ways the base follows a (v, ω) command for one control step.

Both take an optional `held` (v, w, seconds): with command latency (realism.py) the
previous command drives the base for the first `seconds` of the step.

`KinematicDrive` (like ROS Stage): the command is followed exactly; the unicycle is
integrated in closed form (an arc) over the step and the base pose is reset there. No
physics step; a collision is any overlap of the robot with the obstacle body at the end pose.
With sim.crash = stall (the authors' Stage) a step that would end overlapping is not made:
the base stays where it was and `stalled` says so; the env decides when that is a crash.

`WheelDrive` (like Gazebo): velocity-controlled wheel joints with friction, the command
ramped within the base's acceleration limits, `control_dt·physics_hz` physics substeps; a
collision is any contact between the robot and the obstacle body during the step.

Either takes a `CrashMargin` (an actor's env: sim.train_crash_margin m, plus
sim.train_margin_per_speed s x the step's forward speed command): a step that ends with the
base within it of an obstacle is a collision too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet as p

from sguide.common.config import SimConfig
from sguide.common.sim.scene import (
    BASE_Z,
    LEFT_WHEEL,
    RIGHT_WHEEL,
    WHEEL_RADIUS,
    WHEEL_SEPARATION,
    Scene,
    closest_points,
    contact_points,
)

WHEEL_MAX_TORQUE = 1.5  # N·m per wheel motor: ample for the acceleration limits


@dataclass(frozen=True)
class CrashMargin:
    """How near an obstacle a step may end before it counts as a crash (training only):
    `base` metres, plus `per_speed` seconds x the step's forward speed command (the way the
    robot covers in that time: a faster robot must keep more room)."""

    base: float = 0.0
    per_speed: float = 0.0

    def at(self, v: float) -> float:
        return self.base + self.per_speed * max(v, 0.0)


# Command latency: the previous (v, w) keeps driving for this many seconds of the step.
Held = tuple[float, float, float]


def wheel_speeds(v: float, w: float) -> tuple[float, float]:
    """(left, right) wheel rim speeds, m/s, of the differential-drive command (v, w)."""
    half_turn = w * WHEEL_SEPARATION / 2
    return v - half_turn, v + half_turn


def body_velocity(left: float, right: float) -> tuple[float, float]:
    """(v, w) of the base whose wheel rims move at (left, right) m/s; wheel_speeds inverted."""
    return (left + right) / 2, (right - left) / WHEEL_SEPARATION


class KinematicDrive:
    """Exact unicycle motion; pose kept in Python, pushed to pybullet once per step."""

    def __init__(
        self, scene: Scene, cfg: SimConfig, crash_margin: CrashMargin = CrashMargin()
    ) -> None:
        self.scene = scene
        self.dt = cfg.control_dt
        self.crash_margin = crash_margin
        self.stall_at_contact = cfg.crash == "stall"
        self.stalled = False  # the last step was refused: the base would have touched
        self.x = self.y = self.yaw = 0.0

    def reset(self, x: float, y: float, yaw: float) -> bool:
        """Place the robot; True when it overlaps an obstacle there."""
        self.x, self.y, self.yaw = float(x), float(y), float(yaw)
        self._place()
        return base_within(self.scene, 0.0)

    def step(self, v: float, w: float, held: Held | None = None) -> bool:
        """Follow (v, w) for dt (after `held`, if given); True on collision at the new pose.
        Stalling (sim.crash = stall): a move that would touch is undone, and False."""
        before = self.x, self.y, self.yaw
        if held is None:
            self._arc(v, w, self.dt)
        else:
            delay = min(max(held[2], 0.0), self.dt)
            self._arc(held[0], held[1], delay)
            self._arc(v, w, self.dt - delay)
        self._place()
        collided = base_within(self.scene, self.crash_margin.at(v))
        self.stalled = self.stall_at_contact and collided
        if self.stalled:
            self.x, self.y, self.yaw = before
            self._place()
            return False
        return collided

    def _arc(self, v: float, w: float, dt: float) -> None:
        """Integrate the unicycle in closed form for `dt` seconds."""
        yaw = self.yaw
        if abs(w) > 1e-9:
            new_yaw = yaw + w * dt
            r = v / w
            self.x += r * (math.sin(new_yaw) - math.sin(yaw))
            self.y -= r * (math.cos(new_yaw) - math.cos(yaw))
        else:
            new_yaw = yaw
            self.x += v * dt * math.cos(yaw)
            self.y += v * dt * math.sin(yaw)
        # Keep yaw in (−π, π] so long episodes do not lose float precision.
        self.yaw = math.atan2(math.sin(new_yaw), math.cos(new_yaw))

    def _place(self) -> None:
        half = self.yaw / 2
        p.resetBasePositionAndOrientation(
            self.scene.robot,
            [self.x, self.y, BASE_Z],
            [0.0, 0.0, math.sin(half), math.cos(half)],
            physicsClientId=self.scene.client,
        )


def base_within(scene: Scene, margin: float) -> bool:
    """True when the robot's base cylinder is within `margin` m of an obstacle (0: touching).
    The base alone: wheels and casters lie within its footprint, below it, so any box rising
    above the 15 mm ground clearance comes near the base first."""
    return base_clearance(scene, margin) <= margin


def base_clearance(scene: Scene, up_to: float) -> float:
    """The gap between the robot's base cylinder and the nearest obstacle, m (<= 0: in
    contact), or inf when none is within `up_to`."""
    points = closest_points(scene, up_to, robot_link=-1)
    return min(pt[8] for pt in points) if points else math.inf


class WheelDrive:
    """Differential drive through wheel motors and contact friction (pybullet physics)."""

    def __init__(
        self, scene: Scene, cfg: SimConfig, crash_margin: CrashMargin = CrashMargin()
    ) -> None:
        self.scene = scene
        self.crash_margin = crash_margin
        client = scene.client
        substeps = cfg.control_dt * cfg.physics_hz
        if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            raise ValueError(
                f"sim.physics_hz: control_dt*physics_hz must be a whole number of substeps, "
                f"got {cfg.control_dt}*{cfg.physics_hz} = {substeps:g}"
            )
        self.substeps = int(round(substeps))
        self.sub_dt = 1.0 / cfg.physics_hz
        self.dv_max = cfg.max_wheel_accel * self.sub_dt
        self.dw_max = cfg.max_wheel_angular_accel * self.sub_dt
        p.setGravity(0, 0, -9.81, physicsClientId=client)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.sub_dt,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            physicsClientId=client,
        )
        self._wheels = [LEFT_WHEEL, RIGHT_WHEEL]
        self._forces = [WHEEL_MAX_TORQUE, WHEEL_MAX_TORQUE]
        self.v_now = self.w_now = 0.0  # the ramped command the motors track
        self.x = self.y = self.yaw = 0.0

    def reset(self, x: float, y: float, yaw: float) -> bool:
        """Place the robot at rest; True when it overlaps an obstacle there."""
        s = self.scene
        # Lift the robot clear of everything and let the broadphase drop its contact
        # manifolds: their warm-start impulses would otherwise carry over from the last
        # episode and break same-seed determinism.
        p.resetBasePositionAndOrientation(
            s.robot, [0, 0, 1e3], [0, 0, 0, 1], physicsClientId=s.client
        )
        p.performCollisionDetection(physicsClientId=s.client)
        half = yaw / 2
        p.resetBasePositionAndOrientation(
            s.robot,
            [x, y, BASE_Z],
            [0.0, 0.0, math.sin(half), math.cos(half)],
            physicsClientId=s.client,
        )
        p.resetBaseVelocity(s.robot, [0, 0, 0], [0, 0, 0], physicsClientId=s.client)
        for wheel in self._wheels:
            p.resetJointState(s.robot, wheel, 0.0, 0.0, physicsClientId=s.client)
        self.v_now = self.w_now = 0.0
        self._set_wheels()
        self.x, self.y, self.yaw = float(x), float(y), float(yaw)
        return any(pt[8] <= 0.0 for pt in closest_points(s, 0.0))

    def _set_wheels(self) -> None:
        left, right = wheel_speeds(self.v_now, self.w_now)
        p.setJointMotorControlArray(
            self.scene.robot,
            self._wheels,
            p.VELOCITY_CONTROL,
            targetVelocities=[left / WHEEL_RADIUS, right / WHEEL_RADIUS],
            forces=self._forces,
            physicsClientId=self.scene.client,
        )

    def step(self, v: float, w: float, held: Held | None = None) -> bool:
        """Drive toward (v, w) for control_dt (toward `held`'s command for its first
        substeps, if given); True on any contact with an obstacle."""
        s = self.scene
        collided = False
        delayed = 0 if held is None else min(round(held[2] / self.sub_dt), self.substeps)
        target = (v, w)
        for i in range(self.substeps):
            v, w = held[:2] if i < delayed else target  # type: ignore[index]
            # Velocity smoother: move the tracked command toward the target within the limits.
            self.v_now += min(max(v - self.v_now, -self.dv_max), self.dv_max)
            self.w_now += min(max(w - self.w_now, -self.dw_max), self.dw_max)
            self._set_wheels()
            p.stepSimulation(physicsClientId=s.client)
            contacts = contact_points(s)
            # The manifold also keeps near-misses (positive distance): only touching counts.
            if contacts and any(pt[8] <= 0.0 for pt in contacts):
                collided = True
                break
        margin = self.crash_margin.at(target[0])
        if not collided and margin > 0.0:
            collided = base_within(s, margin)  # at the end pose, like kinematic
        (self.x, self.y, _), q = p.getBasePositionAndOrientation(s.robot, physicsClientId=s.client)
        self.yaw = math.atan2(2 * (q[3] * q[2] + q[0] * q[1]), 1 - 2 * (q[1] * q[1] + q[2] * q[2]))
        return collided
