"""`sguide actor`: which actor runs, and the observation source it steps.

The one place that wires the roles' parts into an actor (the roles never import each
other): a sim actor (services/actor/service.py with `SimSource`), a load actor
(services/load_actor.py: a replay recording as the source) or a robot
(services/robot_actor.py: `Ros2Source`, services/robot/source.py); services/sources.py
`make_source` opens the source that actor.source names.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from sguide.common.config import ConfigError
from sguide.services import service_common as sc
from sguide.services.actor.service import PROG, ActorService, check_config
from sguide.services.load_actor import LoadActorGroup
from sguide.services.sources import make_source


def build_parser() -> argparse.ArgumentParser:
    p = sc.parser(
        PROG,
        "Run one actor: the sim (or a robot) stepped by controllers and the stochastic "
        "switch, experience published to the replay, weights taken from the learner.",
    )
    p.add_argument("--id", type=int, help="actor id, unique in the run (default actor.id)")
    p.add_argument(
        "--steps", type=int, metavar="N", help="stop after N env steps (default: run until stopped)"
    )
    p.add_argument(
        "--robot",
        choices=["ros2"],
        help="drive a robot over ROS 2 instead of the sim (sguide actor --robot ros2 --help)",
    )
    p.add_argument(
        "--load",
        type=float,
        metavar="RATE",
        help="a load actor: send the transitions of --recording at RATE env steps/s instead of "
        "stepping the sim (services/load_actor.py)",
    )
    p.add_argument(
        "--recording",
        type=Path,
        metavar="FILE",
        help="with --load: a replay checkpoint of a real run (<run dir>/replay/"
        "checkpoint.safetensors) whose transitions it sends",
    )
    p.add_argument(
        "--count",
        type=int,
        metavar="K",
        help="with --load: K load actors in this one process, ids --id .. --id + K - 1, each "
        "with its own outbox, pacing, stats and liveliness (default 1)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    if "--robot" in (sys.argv[1:] if argv is None else argv):  # a robot: services/robot_actor.py
        from sguide.services.robot_actor import main as robot_main

        return robot_main(argv)
    args = build_parser().parse_args(argv)

    def body() -> int:
        cfg, run_dir = sc.load_service_config(args)
        if args.id is not None:
            cfg.actor.id = args.id
        check_config(cfg, args.steps)
        if cfg.actor.source == "ros2":
            raise ConfigError("actor.source = ros2: use sguide actor --robot ros2 (see its --help)")
        logger = sc.setup_logging(f"actor.{cfg.actor.id}")
        sc.require(
            (args.load is None) == (args.recording is None), "--load", "and --recording go together"
        )
        sc.require(args.count is None or args.load is not None, "--count", "needs --load")
        if args.load is not None:  # one or --count load actors, one thread each
            group = sc.construct(
                lambda: LoadActorGroup(
                    cfg,
                    cfg.actor.id,
                    1 if args.count is None else args.count,
                    lambda i: logging.getLogger(f"actor.{i}"),
                    run_dir,
                    args.steps,
                    args.load,
                    args.recording,
                )
            )
            return sc.serve(cfg, group, logger)
        service = sc.construct(
            lambda: ActorService(
                cfg, cfg.actor.id, logger, run_dir, args.steps, source=make_source(cfg)
            )
        )
        return sc.serve(cfg, service, logger)

    return sc.run_guarded(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
