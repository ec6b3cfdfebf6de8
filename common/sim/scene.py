"""pybullet bodies: the floor, the walls and boxes of a World, and the Turtlebot 2 (Kobuki base).

The robot is loaded from the URDF the project writes from primitives (common/sim/urdf.py): a
cylinder base (r 0.176 m, h 0.11 m, 2.4 kg), two driven wheels (r 0.035 m, 0.23 m apart) on
continuous joints about the base's y axis, and two frictionless caster spheres, front and back.
The walls and boxes are static bodies of up to MAX_LINKS links each (pybullet keeps no more
links per multibody and drops the rest without a word: a dense field of clutter needs
several); `closest_points` and `contact_points` query all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet as p

# Kobuki base (Turtlebot 2) dimensions, metres and kilograms: see common/sim/urdf.py.
from sguide.common.sim.urdf import (  # noqa: E402,F401 - re-exported for the drive and sensors
    BASE_CLEARANCE,
    BASE_HEIGHT,
    BASE_MASS,
    BASE_RADIUS,
    BASE_Z,
    CASTER_OFFSET,
    CASTER_RADIUS,
    WHEEL_RADIUS,
    WHEEL_SEPARATION,
    WHEEL_WIDTH,
    robot_urdf_path,
)
from sguide.common.sim.world import World

LEFT_WHEEL, RIGHT_WHEEL = 0, 1  # joint indices
FLOOR_FRICTION = 1.0
WHEEL_FRICTION = 1.0


@dataclass(frozen=True)
class Scene:
    """Body ids in one physics client."""

    client: int
    floor: int
    obstacles: tuple[int, ...]  # static multibodies: walls 0-3 first, then boxes, in order
    robot: int


MAX_LINKS = 120  # links per obstacle body: pybullet keeps at most 127 and drops the rest


def closest_points(scene: Scene, distance: float, robot_link: int | None = None) -> list:
    """pybullet's closest points between the robot (or one of its links) and every obstacle
    body within `distance` m."""
    robot, client = scene.robot, scene.client
    points: list = []
    for body in scene.obstacles:
        if robot_link is None:
            found = p.getClosestPoints(robot, body, distance, physicsClientId=client)
        else:
            found = p.getClosestPoints(robot, body, distance, robot_link, physicsClientId=client)
        if found:
            points += found
    return points


def contact_points(scene: Scene) -> list:
    """pybullet's contact points between the robot and every obstacle body (last step)."""
    points: list = []
    for body in scene.obstacles:
        points += p.getContactPoints(scene.robot, body, physicsClientId=scene.client)
    return points


def _quat_z(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def build_obstacles(client: int, world: World) -> tuple[int, ...]:
    """Static bodies of up to MAX_LINKS links: the four walls (outside the arena border),
    then every box, each a link.

    Links, not a compound shape: pybullet's shape arrays silently keep only 16 children.
    """
    hx, hy = world.half_extents
    t, wh = world.wall_thickness, world.wall_height
    half_extents = [
        [hx + t, t / 2, wh / 2],
        [hx + t, t / 2, wh / 2],
        [t / 2, hy + t, wh / 2],
        [t / 2, hy + t, wh / 2],
    ]
    positions = [
        [0, hy + t / 2, wh / 2],
        [0, -hy - t / 2, wh / 2],
        [hx + t / 2, 0, wh / 2],
        [-hx - t / 2, 0, wh / 2],
    ]
    orientations = [[0.0, 0.0, 0.0, 1.0]] * 4
    colours = [[0.55, 0.55, 0.6, 1.0]] * 4
    for box in world.boxes:
        half_extents.append([box.size[0] / 2, box.size[1] / 2, box.height / 2])
        positions.append([box.center[0], box.center[1], box.height / 2])
        orientations.append(_quat_z(box.yaw))
        colours.append([0.8, 0.5, 0.3, 1.0])
    collisions = [
        p.createCollisionShape(p.GEOM_BOX, halfExtents=h, physicsClientId=client)
        for h in half_extents
    ]
    visuals = [
        p.createVisualShape(p.GEOM_BOX, halfExtents=h, rgbaColor=c, physicsClientId=client)
        for h, c in zip(half_extents, colours, strict=True)
    ]
    bodies = []
    for at in range(0, len(collisions), MAX_LINKS):
        part = slice(at, at + MAX_LINKS)
        n = len(collisions[part])
        bodies.append(
            p.createMultiBody(
                baseMass=0,
                baseCollisionShapeIndex=-1,
                baseVisualShapeIndex=-1,
                basePosition=[0, 0, 0],
                linkMasses=[0] * n,
                linkCollisionShapeIndices=collisions[part],
                linkVisualShapeIndices=visuals[part],
                linkPositions=positions[part],
                linkOrientations=orientations[part],
                linkInertialFramePositions=[[0, 0, 0]] * n,
                linkInertialFrameOrientations=[[0, 0, 0, 1]] * n,
                linkParentIndices=[0] * n,
                linkJointTypes=[p.JOINT_FIXED] * n,
                linkJointAxis=[[0, 0, 1]] * n,
                physicsClientId=client,
            )
        )
    return tuple(bodies)


def build_floor(client: int, world: World) -> int:
    collision = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
    hx, hy = world.half_extents
    # A thin box as the floor's visual: the tiny renderer draws it reliably.
    visual = p.createVisualShape(
        p.GEOM_BOX,
        halfExtents=[hx + 1, hy + 1, 0.005],
        visualFramePosition=[0, 0, -0.005],
        rgbaColor=[0.9, 0.9, 0.9, 1.0],
        physicsClientId=client,
    )
    floor = p.createMultiBody(0, collision, visual, physicsClientId=client)
    p.changeDynamics(floor, -1, lateralFriction=FLOOR_FRICTION, physicsClientId=client)
    return floor


def build_robot(client: int) -> int:
    """The Turtlebot 2 from its URDF (common/sim/urdf.py): base, left/right wheel (joints
    0, 1), casters (2, 3). Implicit cylinders: exact shapes, not tessellated hulls."""
    robot = p.loadURDF(
        str(robot_urdf_path()),
        basePosition=[0, 0, BASE_Z],
        flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER,
        physicsClientId=client,
    )
    for wheel in (LEFT_WHEEL, RIGHT_WHEEL):
        p.changeDynamics(robot, wheel, lateralFriction=WHEEL_FRICTION, physicsClientId=client)
        # Free the wheels from pybullet's default velocity motors; the drive sets its own.
        p.setJointMotorControl2(robot, wheel, p.VELOCITY_CONTROL, force=0, physicsClientId=client)
    for caster in (2, 3):
        p.changeDynamics(
            robot,
            caster,
            lateralFriction=0.0,
            rollingFriction=0.0,
            spinningFriction=0.0,
            physicsClientId=client,
        )
    return robot


def build_scene(client: int, world: World) -> Scene:
    """Floor, obstacles and robot in `client` (a fresh p.DIRECT connection)."""
    floor = build_floor(client, world)
    obstacles = build_obstacles(client, world)
    robot = build_robot(client)
    return Scene(client=client, floor=floor, obstacles=obstacles, robot=robot)
