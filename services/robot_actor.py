"""`sguide actor --robot ros2`: a trained policy (or a heuristic controller) drives a robot.

    sguide actor --robot ros2 --policy FILE [--connect ENDPOINT] [--namespace NS]
                 [--keys bridge|rmw-zenoh] [--domain-id N]
    sguide actor --robot ros2 --controller pid|oa ...     (checking a robot's set-up)

The one actor loop (services/actor/loop.py) steps a `Ros2Source` (services/robot/source.py).
With ``--policy`` the DDPG policy drives alone (no noise, the switch off); with
``--controller`` that heuristic alone (OA at controllers.oa_alone_v). Nothing is sent to a
replay: the experience is dropped (``--live`` in services/robot_live.py sends it).

A zero Twist goes out on goal reached, time-out, contact, SIGTERM / SIGINT, any exception
and exit. A router it cannot reach, a policy file that does not load, a topic of the wrong
message type or a sensor the policy cannot use: one error line, exit code 1 (2 for bad
options), a zero Twist first if anything was ever published. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from pathlib import Path

import numpy as np
import zenoh

from sguide.common import processes
from sguide.common.config import Config, ConfigError, load_config
from sguide.common.interfaces import DroppedExperience
from sguide.common.policy_file import load_policy_file
from sguide.common.transport import bus, keys
from sguide.common.types import OA, PID
from sguide.services.actor.loop import ActorLoop
from sguide.services.robot.source import RobotError, Ros2Source, StopRequested
from sguide.services.service_common import LOG_FORMAT
from sguide.services.sources import make_source

PROG = "sguide actor --robot ros2"
CONNECT_TIMEOUT_MS = 5000
CONTROLLERS = {"pid": PID, "oa": OA}


def add_robot_args(p: argparse.ArgumentParser) -> None:
    """The robot options (shared with --live)."""
    p.add_argument("--robot", choices=["ros2"], required=True, help="drive a robot over ROS 2")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--policy", type=Path, metavar="FILE", help="a policy.safetensors file")
    what.add_argument("--controller", choices=tuple(CONTROLLERS), help="a heuristic alone")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh router")
    p.add_argument("--namespace", default=None, help="ROS namespace (= actor.ros_namespace)")
    p.add_argument("--keys", choices=keys.ROS_KEY_FORMATS, help="= actor.ros_keys")
    p.add_argument("--domain-id", type=int, help="= actor.ros_domain_id (rmw-zenoh keys)")
    p.add_argument("--world", help="controller mode: the world whose sensor layout to use")
    p.add_argument("--episodes", type=int, metavar="N", help="stop after N episodes")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    live = p.add_argument_group("joining a training run (--live, with --policy)")
    live.add_argument("--live", action="store_true", help="one more actor of run --run-id")
    live.add_argument("--run-id", help="the training run to join (= bus.run_id)")
    live.add_argument("--id", type=int, help="this actor's id in the run (= actor.id)")
    live.add_argument("--run-dir", type=Path, help="run directory (default runs/<run-id>)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    add_robot_args(p)
    return p


class NoNewWeights:
    """The WeightSource of a deployment: the policy keeps the weights it was loaded with."""

    def poll(self, have: int) -> None:
        return None


class ControllerPolicy:
    """The loop's policy when a heuristic drives alone: the switch always picks it; the
    DDPG action it would take v from (OA) is controllers.oa_alone_v straight ahead."""

    def __init__(self, controller: int, cfg: Config) -> None:
        self.probs = np.zeros(3)
        self.probs[controller] = 1.0
        self.cruise = np.array([cfg.controllers.oa_alone_v, 0.0], dtype=np.float32)

    def load(self, weights: dict) -> None:
        pass

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.cruise.copy()

    def switch_probs(self, obs: np.ndarray) -> np.ndarray:
        return self.probs


def robot_config(args: argparse.Namespace) -> tuple[Config, object]:
    """(config, the loop's policy) from the options; ConfigError / ValueError if bad."""
    if args.policy is not None:
        try:
            policy, cfg = load_policy_file(args.policy, list(args.set))
        except (OSError, ValueError) as e:
            raise ConfigError(f"policy file {str(args.policy)!r} does not load: {e}") from None
        if not args.live:  # DDPG alone, deterministic (live: the run's switch and noise)
            cfg.switch.controllers = ["ddpg"]
            cfg.ddpg.ou_sigma = 0.0
            cfg.switch.turn_off = "never"
    elif args.live:
        raise ConfigError("--live needs --policy (the network the run trains)")
    else:
        sets = list(args.set) + ([f"sim.world={args.world}"] if args.world else [])
        cfg = load_config(None, sets)
        cfg.switch.controllers = ["ddpg", args.controller]
        policy = ControllerPolicy(CONTROLLERS[args.controller], cfg)
        cfg.switch.turn_off = "never"
    if args.live:
        if not args.run_id:
            raise ConfigError("--live needs --run-id (the training run to join)")
        cfg.bus.run_id = args.run_id
        if args.id is not None:
            cfg.actor.id = args.id
    cfg.actor.source = "ros2"
    if args.namespace is not None:
        cfg.actor.ros_namespace = args.namespace
    if args.keys is not None:
        cfg.actor.ros_keys = args.keys
    if args.domain_id is not None:
        cfg.actor.ros_domain_id = args.domain_id
    if args.connect:
        cfg.bus.connect = list(args.connect)
    try:
        keys.ros_topic("scan", cfg.actor.ros_namespace)
    except keys.KeyExprError as e:
        raise ConfigError(f"--namespace: {e}") from None
    return cfg, policy


def open_robot_session(cfg: Config) -> zenoh.Session:
    """A client session to the robot's router; a clear error when it cannot be reached."""
    try:
        conf = bus.zenoh_config("client", cfg.bus.connect, connect_timeout_ms=CONNECT_TIMEOUT_MS)
        return zenoh.open(conf)
    except (ValueError, zenoh.ZError) as e:
        where = ", ".join(cfg.bus.connect) or "(no endpoint)"
        raise RobotError(f"cannot reach the Zenoh router at {where}: {e}") from None


def drive(
    cfg: Config,
    policy: object,
    source: Ros2Source,
    episodes: int | None,
    log: logging.Logger,
) -> dict:
    """Run the actor loop on the robot until stopped (or `episodes` ended)."""
    sink = DroppedExperience()
    loop = ActorLoop(source, source.layout, cfg, policy, sink, NoNewWeights(), seed=cfg.train.seed)
    ended = 0
    while episodes is None or ended < episodes:
        summary = loop.step()
        if summary is not None:
            ended += 1
            log.info("episode %d: %s, return %.2f", ended, summary.event, summary.episode_return)
    return source.episode_counts()


def fail(source: Ros2Source | None, problem: str) -> int:
    """A zero Twist (if the robot was ever reached), then one error line; exit code 1."""
    if source is not None:
        source.stop_robot()
    print(f"{PROG}: {problem}", file=sys.stderr, flush=True)
    return 1


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT, stream=sys.stdout, force=True)
    log = logging.getLogger("actor.robot")
    try:
        cfg, policy = robot_config(args)
    except (ConfigError, ValueError) as e:
        print(f"{PROG}: {e}", file=sys.stderr, flush=True)
        return 2
    stop = processes.install_shutdown()
    try:
        session = open_robot_session(cfg)
    except RobotError as e:
        print(f"{PROG}: {e}", file=sys.stderr, flush=True)
        return 1
    source = None
    result: dict = {"episodes": 0, "reached": 0}
    code = 0
    try:
        source = make_source(cfg, session, stop=stop, logger=log, live=args.live)
        if args.live:
            from sguide.services.robot_live import serve_live  # the actor service: torch

            run_dir = args.run_dir or Path("runs") / cfg.bus.run_id
            result = serve_live(cfg, session, stop, log, source, args.policy, run_dir)
        else:
            result = drive(cfg, policy, source, args.episodes, log)
    except StopRequested:
        log.info("stopped")
    except RobotError as e:
        code = fail(source, str(e))
    except Exception as e:  # anything else: the robot stops first, then the error is told
        log.exception("error")
        code = fail(source, f"{type(e).__name__}: {e}")
    finally:
        if source is not None:
            source.stop_robot()  # on every way out
            result.update(source.episode_counts())  # however it stopped
            result.update(source.stats())
            threading.Event().wait(0.1)  # let the last zero Twist leave before closing
            source.close()
        session.close()
    print(json.dumps(result), flush=True)
    return code


def main(argv: list[str] | None = None) -> int:
    return run(build_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
