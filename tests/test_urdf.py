"""The Turtlebot 2 URDF the project writes from primitives, and the body pybullet loads from it."""

import xml.etree.ElementTree as ET

import pybullet as p
import pytest

from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.urdf import robot_urdf, robot_urdf_path


def test_urdf_has_the_kobuki_dimensions():
    root = ET.fromstring(robot_urdf())
    links = {link.get("name"): link for link in root.iter("link")}
    assert set(links) == {"base_link", "left_wheel", "right_wheel", "front_caster", "back_caster"}
    base = links["base_link"].find("collision/geometry/cylinder")
    assert float(base.get("radius")) == 0.176 and float(base.get("length")) == 0.11
    assert float(links["base_link"].find("inertial/mass").get("value")) == 2.4
    wheel = links["left_wheel"].find("collision/geometry/cylinder")
    assert float(wheel.get("radius")) == 0.035
    joints = {j.get("name"): j for j in root.iter("joint")}
    ys = [
        float(joints[f"{side}_wheel_joint"].find("origin").get("xyz").split()[1])
        for side in ("left", "right")
    ]
    assert ys[0] - ys[1] == pytest.approx(0.23)
    assert {j.get("type") for j in joints.values()} == {"continuous", "fixed"}
    assert robot_urdf_path().read_text() == robot_urdf()


def test_loaded_body_is_the_urdf():
    env = TurtlebotEnv(world="gazebo")  # wheels mode drives the URDF's joints
    try:
        robot, c = env.scene.robot, env.client
        names = [
            p.getJointInfo(robot, i, physicsClientId=c)[1].decode()
            for i in range(p.getNumJoints(robot, physicsClientId=c))
        ]
        assert names == [
            "left_wheel_joint",
            "right_wheel_joint",
            "front_caster_joint",
            "back_caster_joint",
        ]
        assert [p.getJointInfo(robot, i, physicsClientId=c)[2] for i in range(4)] == [
            p.JOINT_REVOLUTE,
            p.JOINT_REVOLUTE,
            p.JOINT_FIXED,
            p.JOINT_FIXED,
        ]
        assert p.getDynamicsInfo(robot, -1, physicsClientId=c)[0] == pytest.approx(2.4)
        aabb_min, aabb_max = p.getAABB(robot, -1, physicsClientId=c)
        assert aabb_max[0] - aabb_min[0] == pytest.approx(2 * 0.176, abs=0.01)
    finally:
        env.close()
