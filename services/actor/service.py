"""`sguide actor --id I`: one actor process: the ActorLoop with a source, over Zenoh.

The loop (services/actor/loop.py) steps its observation source (services/actor/sources.py:
the sim now, a ROS 2 robot next) and hands experience to a `ZenohSink` and takes weights
from a `ZenohWeightSource` (services/actor/transport.py). At start it waits at most
actor.replay_wait_s for the replay to subscribe to its transitions (so the first chunks
are not sent to nobody). It never waits on the learner: at start it waits at most
actor.weights_wait_s for the learner's (cached) weights, then
acts with locally initialised ones, version 0 (the learner's own step-0 weights: same
seed, same construction) until newer ones arrive. Seeded with train.seed + actor id.

Stats on ``sg/<run>/stats/actor/<id>`` about once a second, a liveliness token on
``sg/<run>/alive/actor/<id>``, a status line on stdout every few seconds. ``--steps N``
stops after N env steps; otherwise it runs until SIGTERM / SIGINT. Either way the last
partial chunk is flushed, final stats are sent and the session is closed; exit code 0.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections import deque

import zenoh

from common import bus
from common.config import Config, ConfigError
from common.policy import Policy, policy_weight_shapes
from services import service_common as sc
from services.actor.loop import ActorLoop
from services.actor.sources import ActorSource, make_source
from services.actor.transport import ZenohSink, ZenohWeightSource

PROG = "sguide actor"
LOG_FIELDS = ("env_step", "steps_per_s", "episodes", "weight_version", "weights_received", "chunks_sent",
              "episode_return", "success_rate")
# Pause after the last chunk before closing, so zenoh sends what is still queued.
CLOSE_LINGER_S = 0.5


def initial_weights(source: ActorSource, cfg: Config) -> dict:
    """The learner's step-0 policy weights, built locally (torch only on this path)."""
    import torch

    from services.learner.learner import Learner

    torch.set_num_threads(1)
    return Learner(source.layout, cfg, cfg.train.seed).policy_weights()


class ActorService:
    """One ActorLoop wired to Zenoh, with stats."""

    def __init__(self, cfg: Config, actor_id: int, logger: logging.Logger) -> None:
        """Open the observation source (before connecting: a bad world is reported at once)."""
        self.cfg, self.actor_id, self.logger = cfg, actor_id, logger
        self.source = make_source(cfg)
        self.recent: deque[bool] = deque(maxlen=cfg.actor.recent_episodes)
        self.last_return = 0.0
        self.step_rate = sc.RateMeter()

    def connect(self, session: zenoh.Session, stop: threading.Event) -> None:
        """Declare the sink, the weight source and the stats on `session`; take the first
        weights (at most actor.weights_wait_s from the learner, else local ones)."""
        cfg, run, layout = self.cfg, self.cfg.bus.run_id, self.source.layout
        self.sink = ZenohSink(session, run, self.actor_id)
        self.weights = ZenohWeightSource(session, run, policy_weight_shapes(layout, cfg), self.logger)
        self.presence = sc.Presence(session, run, sc.PresenceConfig(
            "actor", str(self.actor_id), cfg.actor.stats_every_s, cfg.actor.log_every_s, LOG_FIELDS),
            self.logger)
        def starting() -> None:  # stats while waiting: alive, not stepping yet
            self.presence.tick(lambda: {"env_step": 0, "starting": 1,
                                        "replay_subscribed": float(self.sink.subscribed)})

        if not self.sink.wait_for_subscriber(cfg.actor.replay_wait_s, stop, starting):
            self.logger.info("no replay subscribed within %gs: acting anyway (the replay will report "
                             "the chunks it missed as gaps)", cfg.actor.replay_wait_s)
        if not self.weights.wait(cfg.actor.weights_wait_s, stop, starting):
            self.logger.info("no weights from the learner within %gs: acting with local version-0 weights",
                             cfg.actor.weights_wait_s)
            self.weights.offer(0, initial_weights(self.source, cfg))
        self.loop = ActorLoop(self.source, layout, cfg, Policy(layout, cfg), self.sink, self.weights,
                              seed=cfg.train.seed + self.actor_id, actor_id=self.actor_id)
        self.step_rate(0)

    def stats(self) -> dict[str, float]:
        loop, sink = self.loop, self.sink
        return {
            "env_step": loop.env_step, "steps_per_s": self.step_rate(loop.env_step), "episodes": loop.episodes,
            "weight_version": loop.version, "weights_received": self.weights.received,
            "weights_rejected": self.weights.rejects.total, "chunks_sent": sink.chunks_sent,
            "transitions_sent": sink.transitions_sent, "episodes_sent": sink.episodes_sent,
            "episode_return": self.last_return, "replay_subscribed": float(sink.subscribed),
            "success_rate": sum(self.recent) / len(self.recent) if self.recent else 0.0,
        }

    def run(self, stop: threading.Event, steps: int | None) -> None:
        self.logger.info("actor %d acting (source %s, weights version %d)", self.actor_id,
                         self.cfg.actor.source, self.loop.version)
        while not stop.is_set() and (steps is None or self.loop.env_step < steps):
            summary = self.loop.step()
            if summary is not None:
                self.recent.append(summary.event == "reach")
                self.last_return = summary.episode_return
            self.presence.tick(self.stats)

    def close(self) -> None:
        """Flush the partial chunk, send final stats, undeclare (before the session closes)."""
        try:
            if hasattr(self, "loop"):
                self.loop.flush()
                self.presence.publish({**self.stats(), "stopped": 1})
                self.presence.log("final: ")
                time.sleep(CLOSE_LINGER_S)
        finally:
            for part in ("presence", "weights", "sink"):
                if hasattr(self, part):
                    getattr(self, part).close()


def build_parser() -> argparse.ArgumentParser:
    p = sc.parser(PROG, "Run one actor: the sim (or a robot) stepped by controllers and the stochastic "
                  "switch, experience published to the replay, weights taken from the learner.")
    p.add_argument("--id", type=int, help="actor id, unique in the run (default actor.id)")
    p.add_argument("--steps", type=int, metavar="N", help="stop after N env steps (default: run until stopped)")
    return p


def check_config(cfg: Config, steps: int | None) -> None:
    a = cfg.actor
    sc.positive("actor", a, ("chunk", "stats_every_s", "log_every_s", "recent_episodes"))
    sc.positive("actor", a, ("weights_wait_s", "replay_wait_s"), allow_zero=True)
    sc.require(a.id >= 0, "actor.id (--id)", f"must be >= 0, got {a.id!r}")
    sc.require(steps is None or steps >= 0, "--steps", f"must be >= 0, got {steps!r}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        cfg, _run_dir = sc.load_service_config(args)
        if args.id is not None:
            cfg.actor.id = args.id
        check_config(cfg, args.steps)
        if cfg.actor.source == "ros2":
            raise ConfigError("actor.source = ros2 is not implemented yet (a later issue); use sim")
        logger = sc.setup_logging(f"actor.{cfg.actor.id}")
        service = sc.construct(lambda: ActorService(cfg, cfg.actor.id, logger))
        try:
            stop = bus.install_shutdown()
            session = sc.open_session_or_stop(cfg, stop, logger)
            if session is None:
                logger.info("stopped before connecting")
                sc.exit_now(0)
            try:
                service.connect(session, stop)
                try:
                    service.run(stop, args.steps)
                finally:
                    service.close()
            finally:
                session.close()
        finally:
            service.source.close()
        logger.info("stopped")
        return 0

    return sc.run_guarded(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
