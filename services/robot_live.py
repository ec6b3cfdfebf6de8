"""`sguide actor --robot ros2 --policy FILE --live --run-id R --id I`: the robot joins a run.

The robot is one more actor of training run R: the actor service (services/actor/service.py,
the same code as a sim actor: weights from the learner, transitions and switch episodes to the
replay and the learner, stats and liveliness under ``sg/R/…/actor/I``) with a `Ros2Source`
as its observation source. The switch is on (guided exploration on the real robot), the
reward is Eq. 1 from odometry, and an episode ends on reach, time-out or bump (a range
within the radius + actor.ros_bump_margin_m, from the scan in the base frame); then the robot
stops and waits for the next ``goal_pose`` (a person resets it). Until the learner's weights
arrive it acts with the policy file's. The replay does not pace it (actor.throttle off: a
robot cannot wait in the middle of a drive); a stall of its loop stops the robot
(`Ros2Source`'s command guard). Its chunks and switch episodes carry the source ``robot``
(the replay counts transitions per source; `sguide status` shows them) and its stats
``robot = 1``.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import zenoh

from sguide.common.config import Config
from sguide.common.policy_file import read_policy_file
from sguide.services.actor.service import ActorService
from sguide.services.robot.source import Ros2Source, StopRequested


class RobotActorService(ActorService):
    """The actor service on a robot: the policy file's weights until the learner's come."""

    experience_source = "robot"

    def __init__(
        self,
        cfg: Config,
        actor_id: int,
        logger: logging.Logger,
        run_dir: Path | None,
        source: Ros2Source,
        policy_file: Path,
    ) -> None:
        super().__init__(cfg, actor_id, logger, run_dir, None, source=source)
        self.policy_file = policy_file

    def initial_weights(self) -> dict:
        weights, _meta = read_policy_file(self.policy_file)
        return weights

    def stats(self) -> dict[str, float]:
        return {**super().stats(), "robot": 1.0, **self.source.stats()}


def serve_live(
    cfg: Config,
    session: zenoh.Session,
    stop: threading.Event,
    logger: logging.Logger,
    source: Ros2Source,
    policy_file: Path,
    run_dir: Path,
) -> dict:
    """Run the robot as actor cfg.actor.id of run cfg.bus.run_id until stopped."""
    cfg.actor.throttle = False
    service = RobotActorService(cfg, cfg.actor.id, logger, run_dir, source, policy_file)
    try:
        service.connect(session, stop)
        if hasattr(service, "loop"):  # stats and status replies go on while it waits for goals
            source.while_waiting = lambda: service.presence.tick(service.stats)
        service.run(stop)
    except StopRequested:
        logger.info("stopped")
    finally:
        source.stop_robot()
        result = {"episodes": service.loop.episodes if hasattr(service, "loop") else 0}
        service.close()  # final stats, undeclare; closes the source too
    return result
