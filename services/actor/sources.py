"""Where an actor's observations come from: the interface, the sim, and a robot.

An `ActorSource` is what `services.actor.loop.ActorLoop` steps: Gymnasium's ``reset`` /
``step`` with the env's ``info`` keys (distance, pose, goal, event), plus the observation
``layout`` (common/obs.py) the policy and controllers read, and ``close``. The same loop
and the same Zenoh transport serve every source, so the learner cannot tell a simulated
actor from a real one.

- `SimSource`: the pybullet Turtlebot 2 (`common.sim.TurtlebotEnv(config=cfg.sim)`).
- `Ros2Source` (services/robot/source.py): a real Turtlebot through ROS 2 topics on
  Zenoh, bridged by zenoh-bridge-ros2dds or native rmw_zenoh (``[<ns>/]scan``, ``odom``,
  ``goal_pose``, ``amcl_pose`` in; ``cmd_vel`` out; common/transport/keys.py): observations
  built as the sim builds them, the robot's safety rules around every command.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from sguide.common.config import ActorServiceConfig, Config, choices_of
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
        from sguide.common.sim import training_env  # pybullet: only where the sim is used

        self.env = training_env(cfg.sim)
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


def make_source(cfg: Config, session: Any = None) -> ActorSource:
    """The source `cfg.actor.source` names (ros2 sources speak over `session`)."""
    if cfg.actor.source == "sim":
        return SimSource(cfg)
    if cfg.actor.source == "ros2":
        if session is None:
            raise ValueError("actor.source = ros2 needs a Zenoh session to reach the robot")
        from sguide.services.robot.source import Ros2Source  # rosbags: the robot side only

        return Ros2Source(cfg, session)
    known = ", ".join(choices_of(ActorServiceConfig, "source"))
    raise ValueError(f"actor.source = {cfg.actor.source!r} is not one of {known}")
