"""Where an actor's observations come from: the interface, the sim, and (next) a robot.

An `ActorSource` is what `services.actor.loop.ActorLoop` steps: Gymnasium's ``reset`` /
``step`` with the env's ``info`` keys (distance, pose, goal, event), plus the observation
``layout`` (common/obs.py) the policy and controllers read, and ``close``. The same loop
and the same Zenoh transport serve every source, so the learner cannot tell a simulated
actor from a real one.

- `SimSource`: the pybullet Turtlebot 2 (`common.sim.TurtlebotEnv(config=cfg.sim)`).
- `Ros2Source`: a real Turtlebot through ROS 2 topics bridged by zenoh-bridge-ros2dds
  (``[<ns>/]scan``, ``odom``, ``goal_pose`` in; ``cmd_vel`` out; common/keys.py). Not built
  yet (a later issue); constructing it raises NotImplementedError with what it will do.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from sguide.common.config import Config
from sguide.common.obs import ObsLayout
from sguide.services.actor.loop import ObservationSource


@runtime_checkable
class ActorSource(ObservationSource, Protocol):
    """Observations and actions of one robot, simulated or real: the loop's
    ObservationSource (reset / step) plus what the actor service needs around it."""

    layout: ObsLayout
    world: Any  # the common.sim World, for the view; None for a real robot

    def close(self) -> None: ...


class SimSource:
    """The pybullet Turtlebot 2 of `cfg.sim` (its world, sensor, reward and episode rules)."""

    def __init__(self, cfg: Config) -> None:
        from sguide.common.sim import TurtlebotEnv  # pybullet: only where the sim is used

        self.env = TurtlebotEnv(config=cfg.sim)
        self.layout: ObsLayout = self.env.layout
        self.world = self.env.world

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        return self.env.step(action)

    def close(self) -> None:
        self.env.close()


class Ros2Source:
    """A real Turtlebot over ROS 2 topics through zenoh-bridge-ros2dds (a later issue).

    Planned behaviour, so the interface above is fixed now: subscribe to ``[<ns>/]scan``
    (sensor_msgs/LaserScan, CDR) and ``odom`` (nav_msgs/Odometry) on the actor's session,
    resample each scan to the layout's beams, stack the last `stack` scans, append the
    executed (v, ω) and the goal from ``goal_pose`` in the robot frame; ``step`` publishes
    ``cmd_vel`` (geometry_msgs/Twist), waits one control period, and computes Eq. 1's
    reward and the reach / crash (minimum range) / time-out events from odometry.
    """

    def __init__(self, cfg: Config, session: Any = None) -> None:
        ns = cfg.actor.ros_namespace or "(none)"
        raise NotImplementedError(
            f"actor.source = ros2 (namespace {ns}) is not implemented yet; use actor.source = sim"
        )


def make_source(cfg: Config, session: Any = None) -> ActorSource:
    """The source `cfg.actor.source` names (ros2 sources speak over `session`)."""
    if cfg.actor.source == "sim":
        return SimSource(cfg)
    if cfg.actor.source == "ros2":
        return Ros2Source(cfg, session)
    raise ValueError(f"actor.source = {cfg.actor.source!r} is not one of sim, ros2")
