"""The observation sources an actor can step, and `make_source`, which picks one.

An `ActorSource` (common/interfaces.py) is what `services.actor.loop.ActorLoop` steps:
Gymnasium's ``reset`` / ``step`` with the env's ``info`` keys (distance, pose, goal, event),
plus the observation ``layout`` (common/obs.py) the policy and controllers read, and
``close``. The same loop and the same Zenoh transport serve every source, so the learner
cannot tell a simulated actor from a real one.

- `SimSource`: the pybullet Turtlebot 2 (`common.sim.training_env(cfg.sim)`).
- `Ros2Source` (services/robot/source.py): a real Turtlebot through ROS 2 topics on Zenoh,
  bridged by zenoh-bridge-ros2dds or native rmw_zenoh (``[<ns>/]scan``, ``odom``,
  ``goal_pose``, ``amcl_pose`` in; ``cmd_vel`` out; common/transport/keys.py): observations
  built as the sim builds them, the robot's safety rules around every command.
- A load actor's `RecordingSource` (services/load_actor.py) stands in for the sim.

Here, below the roles, so that the actor (services/actor/) and the robot (services/robot/)
never import each other: `sguide actor` (services/actors.py) and the robot's command
(services/robot_actor.py) both take their source from `make_source`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sguide.common.config import ActorServiceConfig, Config, choices_of
from sguide.common.interfaces import ActorSource
from sguide.common.obs import ObsLayout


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


def make_source(cfg: Config, session: Any = None, **robot: Any) -> ActorSource:
    """The source `cfg.actor.source` names (a ros2 source speaks over `session`; `robot`:
    the rest of `Ros2Source`'s arguments: stop, logger, live)."""
    if cfg.actor.source == "sim":
        return SimSource(cfg)
    if cfg.actor.source == "ros2":
        if session is None:
            raise ValueError("actor.source = ros2 needs a Zenoh session to reach the robot")
        from sguide.services.robot.source import Ros2Source  # rosbags: the robot side only

        return Ros2Source(cfg, session, **robot)
    known = ", ".join(choices_of(ActorServiceConfig, "source"))
    raise ValueError(f"actor.source = {cfg.actor.source!r} is not one of {known}")
