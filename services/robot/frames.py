"""The laser's mount on the base, from tf_static or the config: `MountResolver`.

The robot's ``tf_static`` (tf2_msgs/TFMessage, TRANSIENT_LOCAL: its publisher keeps it for
late joiners, services/robot/link.py) says where each sensor frame sits. `StaticTransforms`
keeps one transform per child frame; the laser's mount is the chain from the scan's
``header.frame_id`` up to ``base_link`` or ``base_footprint`` (BASE_FRAMES), composed
(common/mount.py `LaserMount.from_pose`: its planar part).

`MountResolver` decides what the actor uses, and says so once:
- ``actor.ros_laser_mount`` set: that mount, whatever tf_static says;
- otherwise the tf_static chain of the scan's frame, once it reaches a base frame;
- no transform names the scan's frame (nor any refused one) after actor.ros_frames_wait_s:
  one warning naming the frame, then the identity (a laser at the centre, facing forward);
- a chain that is unusable -- a transform of it refused (NaN, not a unit quaternion), two
  different transforms for one frame, a chain that ends short of the base, a tilted scan
  plane -- no mount at all: the robot stays stopped (`problem` says why) until a usable
  transform arrives or the config names the mount.
A scan whose frame is not the first scan's is refused (`scan_refusal`): the robot stops
(no fresh scan) and says that the frame changed mid-run.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from sguide.common.mount import LaserMount, quaternion_matrix
from sguide.common.transport.ros2 import Transform, Transforms

BASE_FRAMES = ("base_link", "base_footprint")
MAX_CHAIN = 32  # frames walked up from the scan's before giving up (a loop in the tree)
SAME_TRANSFORM_M = 1e-6  # re-published transforms within this (m, quaternion units) are one


def same_transform(a: Transform, b: Transform) -> bool:
    """Equal up to float noise; a quaternion and its negative are the same rotation."""
    if a.parent != b.parent:
        return False
    dt = max(abs(u - v) for u, v in zip(a.translation, b.translation, strict=True))
    dq = min(
        max(abs(u - v) for u, v in zip(a.rotation, b.rotation, strict=True)),
        max(abs(u + v) for u, v in zip(a.rotation, b.rotation, strict=True)),
    )
    return dt <= SAME_TRANSFORM_M and dq <= SAME_TRANSFORM_M


@dataclass(frozen=True)
class Lookup:
    """The result of a chain lookup: a mount (and the chain it came from), or why not."""

    mount: LaserMount | None
    chain: tuple[str, ...] = ()  # base frame first, the scan's frame last
    missing: bool = False  # nothing on tf_static names the frame
    problem: str = ""


class StaticTransforms:
    """tf_static as received: one transform per child frame; refused and conflicting ones
    remembered by frame (a frame with either is unusable until a good one replaces it)."""

    def __init__(self) -> None:
        self.parent_of: dict[str, Transform] = {}
        self.bad: dict[str, str] = {}  # child frame -> why its transform is unusable
        self.conflicted: set[str] = set()

    def take(self, msg: Transforms) -> list[str]:
        """Add a TFMessage's transforms; the problems found (each names its frame)."""
        problems = [problem for _frame, problem in msg.refused]
        for frame, problem in msg.refused:
            if frame not in self.parent_of:
                self.bad[frame] = problem
        for tf in msg.valid:
            known = self.parent_of.get(tf.child)
            if tf.child in self.conflicted:
                problems.append(f"another transform for frame {tf.child!r}, already conflicting")
            elif known is None:
                self.parent_of[tf.child] = tf
                self.bad.pop(tf.child, None)
            elif not same_transform(known, tf):
                self.conflicted.add(tf.child)
                problem = (
                    f"two different transforms for frame {tf.child!r}: {_text(known)} and "
                    f"{_text(tf)}"
                )
                self.bad[tf.child] = problem
                problems.append(problem)
        return problems

    def lookup(self, frame: str) -> Lookup:
        """The mount of `frame` in the nearest base frame above it (module docstring)."""
        if frame in BASE_FRAMES:
            return Lookup(LaserMount(), (frame,))
        chain = [frame]
        rot, trans = np.eye(3), np.zeros(3)  # child -> the frame reached so far
        at = frame
        while at not in BASE_FRAMES:
            if at in self.bad:
                return Lookup(None, tuple(reversed(chain)), problem=self.bad[at])
            tf = self.parent_of.get(at)
            if tf is None:
                if at == frame:
                    return Lookup(
                        None, (frame,), missing=True, problem=f"no transform for {frame!r}"
                    )
                return Lookup(
                    None,
                    tuple(reversed(chain)),
                    problem=f"the tf_static chain of {frame!r} ({' <- '.join(chain)}) ends at "
                    f"{at!r}, not at {' or '.join(BASE_FRAMES)}",
                )
            if len(chain) > MAX_CHAIN or tf.parent in chain:
                return Lookup(None, (), problem=f"the tf_static chain of {frame!r} loops")
            r = quaternion_matrix(tf.rotation)
            rot, trans = r @ rot, r @ trans + np.asarray(tf.translation)
            at = tf.parent
            chain.append(at)
        try:
            mount = LaserMount.from_pose(trans, rot)
        except ValueError as e:
            return Lookup(None, tuple(reversed(chain)), problem=f"frame {frame!r}: {e}")
        return Lookup(mount, tuple(reversed(chain)))


def _text(tf: Transform) -> str:
    t, q = tf.translation, tf.rotation
    return (
        f"{tf.parent} -> ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}), "
        f"q ({q[0]:.3f}, {q[1]:.3f}, {q[2]:.3f}, {q[3]:.3f})"
    )


class MountResolver:
    """Which laser mount the actor uses (module docstring); `mount` None: none usable yet."""

    def __init__(self, configured: LaserMount | None, wait_s: float, log: logging.Logger) -> None:
        self.configured, self.wait_s, self.log = configured, wait_s, log
        self.tf = StaticTransforms()
        self.started = time.monotonic()
        self.frame: str | None = None  # the scan's frame (the first scan's)
        self.changed_to = ""  # a frame a later scan came in: the robot stops
        self.mount: LaserMount | None = configured
        self.problem = "" if configured is not None else "no scan yet"
        self._told = ""  # the last mount / problem line logged (each said once)
        if configured is not None:
            self._say(f"laser mount from actor.ros_laser_mount: {configured.describe()}")

    def scan_refusal(self, frame: str) -> str | None:
        """Why a scan in `frame` is refused: its frame is not the first scan's."""
        if self.frame is None:
            self.frame = frame
            self.update()
            return None
        if frame != self.frame:
            if self.changed_to != frame:
                self.changed_to = frame
                self.log.warning(
                    "the scan's frame changed mid-run from %r to %r: stopping the robot "
                    "(restart the actor if the robot's laser really changed)",
                    self.frame,
                    frame,
                )
            return f"scan in frame {frame!r}, not {self.frame!r}: the scan's frame changed mid-run"
        return None

    def take(self, msg: Transforms) -> list[str]:
        """Add a TFMessage; the problems found in it (each names its frame)."""
        problems = self.tf.take(msg)
        self.update()
        return problems

    def update(self) -> None:
        """Re-decide the mount (after new transforms, a first scan, or time passing)."""
        if self.configured is not None or self.frame is None:
            return
        found = self.tf.lookup(self.frame)
        if found.mount is not None:
            self.mount, self.problem = found.mount, ""
            self._say(
                f"laser mount from tf_static ({' -> '.join(found.chain)}): {found.mount.describe()}"
            )
        elif found.missing and time.monotonic() - self.started >= self.wait_s:
            self.mount, self.problem = LaserMount(), ""
            self._say(
                f"no transform for the scan's frame {self.frame!r} on tf_static (waited "
                f"{self.wait_s:g} s): taking the laser at the base's centre, facing forward "
                '(set actor.ros_laser_mount = "x y yaw [roll]" if it is not)',
                warn=True,
            )
        elif found.missing:
            self.mount, self.problem = None, f"waiting for tf_static's transform of {self.frame!r}"
        else:
            self.mount, self.problem = None, found.problem
            self._say(f"no usable laser mount: {found.problem}; the robot stays stopped", warn=True)

    def _say(self, line: str, warn: bool = False) -> None:
        if line != self._told:
            self._told = line
            (self.log.warning if warn else self.log.info)(line)


def parse_configured(text: str) -> LaserMount | None:
    """actor.ros_laser_mount: "" (from tf_static) or "x y yaw [roll]"."""
    return LaserMount.parse(text) if text.strip() else None
