"""The `sguide` command: one entry point, sub-commands dispatched to their modules.

Every sub-command module exposes `main(argv: list[str]) -> int` with its own argparse,
so `sguide CMD --help` explains that command's options.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "up": ("sguide.services.up", "start router, replay, learner and N actors under supervisord"),
    "status": ("sguide.services.status", "show live actors, replay size, learner step, weight lag"),
    "router": ("sguide.services.router", "run a Zenoh router"),
    "replay": ("sguide.services.replay.service", "run the prioritized replay service"),
    "learner": ("sguide.services.learner.service", "run the learner service"),
    "actor": ("sguide.services.actors", "run one actor (sim or robot)"),
    "evaluator": ("sguide.services.evaluator.service", "run the DDPG-alone evaluator service"),
    "robot-sim": (
        "sguide.services.robot.sim",
        "the pybullet Turtlebot behind ROS 2 topics on Zenoh (tests, demos)",
    ),
    "train": ("sguide.services.train", "train with all roles in one process"),
    "eval": ("sguide.eval_cli", "evaluate a controller or a trained DDPG policy"),
    "worlds": ("sguide.worlds_cli", "generate seeded world files, or check world files"),
    "experiment": ("sguide.experiment", "run a named experiment (several seeds/variants)"),
    "bench": ("sguide.bench.cli", "run a benchmark: env, learner, replay, transport, system, viz"),
}


# Long-running services, ended at once after their orderly stop (see `main`).
SERVICES = frozenset({"router", "replay", "learner", "actor", "evaluator", "robot-sim"})


def usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = [
        "usage: sguide COMMAND [options]   (sguide COMMAND --help for its options)",
        "",
        "Train robot navigation policies with stochastic guidance (Xie et al.).",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {desc}" for name, (_, desc) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv_from_process = argv is None  # the process's own command line, not a caller's list
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd not in COMMANDS:
        print(f"sguide: unknown command {cmd!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[cmd][0])
    rc = int(module.main(rest) or 0)
    if argv_from_process and cmd in SERVICES:
        # A service's files are written and its session closed: skip the interpreter's
        # teardown. Under load that is where a stopped service's time went (1-6 s after
        # "stopped" at load 15-24 on 2 cores: a full GC over the ~200k objects torch, numba
        # and pybullet make, module teardown, zenoh's objects dropped); this takes ~0.1 s.
        from sguide.services.service_common import exit_now

        exit_now(rc)
    return rc


if __name__ == "__main__":
    sys.exit(main())
