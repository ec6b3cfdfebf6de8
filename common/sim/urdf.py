"""The Turtlebot 2 (Kobuki base) as a URDF written from primitives.

base_link: a cylinder (r 0.176 m, h 0.11 m, 2.4 kg) whose origin is its centre of mass,
BASE_Z above the floor; left_wheel / right_wheel: cylinders (r 0.035 m) on continuous
joints about the base's y axis, 0.23 m apart (joints 0 and 1); front / back caster:
spheres on fixed joints (2 and 3). Inertias are those of the solid primitives.
`robot_urdf_path()` writes the text once per process to a temp file and returns its path.
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path

from sguide.common.atomic import atomic_write_bytes

BASE_RADIUS = 0.176
BASE_HEIGHT = 0.11
BASE_MASS = 2.4
BASE_CLEARANCE = 0.015  # floor to the underside of the base
WHEEL_RADIUS = 0.035
WHEEL_SEPARATION = 0.23
WHEEL_WIDTH = 0.02
WHEEL_MASS = 0.1
CASTER_RADIUS = BASE_CLEARANCE
CASTER_OFFSET = 0.115  # caster distance ahead of / behind the wheel axle
CASTER_MASS = 0.01
# Height of the base's centre of mass above the floor when resting on its wheels.
BASE_Z = BASE_CLEARANCE + BASE_HEIGHT / 2


def _inertia(ixx: float, iyy: float, izz: float) -> str:
    return f'<inertia ixx="{ixx:.9g}" ixy="0" ixz="0" iyy="{iyy:.9g}" iyz="0" izz="{izz:.9g}"/>'


def _cylinder_z(m: float, r: float, h: float) -> str:
    side = m * (3 * r * r + h * h) / 12
    return _inertia(side, side, m * r * r / 2)


def _cylinder_y(m: float, r: float, h: float) -> str:
    side = m * (3 * r * r + h * h) / 12
    return _inertia(side, m * r * r / 2, side)


def _sphere(m: float, r: float) -> str:
    i = 2 * m * r * r / 5
    return _inertia(i, i, i)


def _wheel(name: str, y: float) -> str:
    z = WHEEL_RADIUS - BASE_Z
    geometry = f'<geometry><cylinder radius="{WHEEL_RADIUS}" length="{WHEEL_WIDTH}"/></geometry>'
    # URDF cylinders lie along z: rolled by pi/2 about x so the axle is the y axis.
    along_y = '<origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>'
    return f"""
  <link name="{name}">
    <inertial><mass value="{WHEEL_MASS}"/>{_cylinder_y(WHEEL_MASS, WHEEL_RADIUS, WHEEL_WIDTH)}</inertial>
    <visual>{along_y}{geometry}<material name="black"><color rgba="0.05 0.05 0.05 1"/></material></visual>
    <collision>{along_y}{geometry}</collision>
  </link>
  <joint name="{name}_joint" type="continuous">
    <parent link="base_link"/><child link="{name}"/>
    <origin xyz="0 {y:.9g} {z:.9g}" rpy="0 0 0"/><axis xyz="0 1 0"/>
  </joint>"""


def _caster(name: str, x: float) -> str:
    z = CASTER_RADIUS - BASE_Z
    geometry = f'<geometry><sphere radius="{CASTER_RADIUS}"/></geometry>'
    return f"""
  <link name="{name}">
    <inertial><mass value="{CASTER_MASS}"/>{_sphere(CASTER_MASS, CASTER_RADIUS)}</inertial>
    <collision>{geometry}</collision>
  </link>
  <joint name="{name}_joint" type="fixed">
    <parent link="base_link"/><child link="{name}"/>
    <origin xyz="{x:.9g} 0 {z:.9g}" rpy="0 0 0"/>
  </joint>"""


def robot_urdf() -> str:
    """The URDF text. Joint order (pybullet joint indices): left wheel 0, right wheel 1,
    front caster 2, back caster 3."""
    base_geometry = (
        f'<geometry><cylinder radius="{BASE_RADIUS}" length="{BASE_HEIGHT}"/></geometry>'
    )
    return f"""<?xml version="1.0"?>
<!-- Turtlebot 2 (Kobuki base) from primitives, written by common/sim/urdf.py -->
<robot name="turtlebot2">
  <link name="base_link">
    <inertial><mass value="{BASE_MASS}"/>{_cylinder_z(BASE_MASS, BASE_RADIUS, BASE_HEIGHT)}</inertial>
    <visual>{base_geometry}<material name="grey"><color rgba="0.2 0.2 0.25 1"/></material></visual>
    <collision>{base_geometry}</collision>
  </link>{_wheel("left_wheel", WHEEL_SEPARATION / 2)}{_wheel("right_wheel", -WHEEL_SEPARATION / 2)}{_caster("front_caster", CASTER_OFFSET)}{_caster("back_caster", -CASTER_OFFSET)}
</robot>
"""


_PATH: Path | None = None


def robot_urdf_path() -> Path:
    """Where the URDF lies on disk (written once per process, atomically, named by content)."""
    global _PATH
    if _PATH is None or not _PATH.exists():
        text = robot_urdf().encode()
        digest = hashlib.sha256(text).hexdigest()[:12]
        path = Path(tempfile.gettempdir()) / f"sguide-turtlebot2-{digest}.urdf"
        if not path.exists():
            atomic_write_bytes(path, text)
        _PATH = path
    return _PATH
