"""`sguide evaluator`: DDPG-alone evaluation of the learner's weights, beside the stack.

- Weights come from the learner's cached ``sg/<run>/weights`` (services/weights.py
  `ZenohWeightSource`: decoded and checked against the policy's names and shapes in a
  thread of its own; a bad message is dropped and counted). The learner never waits for
  the evaluator: it is one more subscriber of a value the learner publishes anyway.
- Whenever the newest weights' version (= learner step) reaches the next multiple of
  evaluator.eval_every, they are evaluated by a `PolicyEvaluator` (its own env and fixed
  goal set, in this process): a row in ``<run dir>/eval.csv``, ``<run dir>/policy_best.
  safetensors`` when the success beats the best so far, ``curves/eval/*`` in the Rerun
  view (default ``<run dir>/viz/evaluator-0.rrd``). After a slow evaluation only the
  newest weights are evaluated; a restarted evaluator goes on after the last row.
- Env steps of a row: the replay's ``inserted`` (its stats on
  ``sg/<run>/stats/replay/0``, checkpointed, so it keeps counting across restarts), as
  last heard when the evaluation starts (the replay reports about once a second, so it
  may lag by that much); 0 until the replay has reported.
- Each result goes out as an EvalMessage on ``sg/<run>/eval`` (cached: a late joiner gets
  the newest) and into this service's stats (``policy_success``, ``policy_best_success``,
  ...), which `sguide status` and the `sguide up` progress line read. Stats keep flowing
  and status queries are answered during an evaluation (between its env steps), and a
  SIGTERM abandons an evaluation in progress at its next step.
- At start the process lowers its own priority by evaluator.nice, so on a shared machine
  it takes the CPU the learner and the actors leave.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from pathlib import Path

import zenoh

from sguide.common.config import Config
from sguide.common.experience import Experience
from sguide.common.policy import acting_weight_shapes
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.viz import Viz
from sguide.services import service_common as sc
from sguide.services.evaluator.evaluator import EvaluationStopped, PolicyEvaluator
from sguide.services.weights import ZenohWeightSource

PROG = "sguide evaluator"
LOG_FIELDS = (
    "weight_version",
    "evaluations",
    "next_eval_step",
    "eval_learner_step",
    "policy_success",
    "policy_best_success",
    "eval_s",
)
IDLE_WAIT_S = 0.05  # between looks for new weights
# Evaluations wait (at most this long after the start) for the replay's first stats, so the
# first row is not tagged env step 0 by an evaluator that joined after the weights were out.
FIRST_REPLAY_STATS_WAIT_S = 10.0


def next_due(learner_step: int | None, every: int) -> int:
    """The learner step from which weights are due for evaluation, after `learner_step`
    was evaluated (None: nothing yet): the next multiple of `every`."""
    return every if learner_step is None else (learner_step // every + 1) * every


class EvaluatorService:
    """A PolicyEvaluator fed with the learner's newest weights; `run` until stopped."""

    def __init__(self, cfg: Config, run_dir: Path, logger: logging.Logger) -> None:
        """Build the evaluator (its env, goal set, eval.csv's best) and open the view before
        connecting: a bad world or eval.csv is reported at once."""
        self.cfg, self.logger = cfg, logger
        self.viz = Viz.open(cfg.viz, cfg.bus.run_id, "evaluator", 0, run_dir)
        try:
            self.evaluator = PolicyEvaluator(cfg, run_dir, self.viz)
        except Exception:
            self.viz.close()
            raise
        self.shapes = acting_weight_shapes(self.evaluator.layout, cfg)
        self.next_eval_step = next_due(self.evaluator.last_learner_step, cfg.evaluator.eval_every)
        self.env_step = 0  # the replay's inserted transitions, newest heard
        self.heard_replay = False
        self.evaluations = 0
        self.evaluating = False
        self.eval_s = 0.0
        self.rejects = m.Rejects("replay stats", logger=logger)

    def connect(self, session: zenoh.Session, stop: threading.Event | None = None) -> None:
        """Declare the weight source, the replay-stats subscriber, the result publisher and
        the stats on `session`."""
        run, ec = self.cfg.bus.run_id, self.cfg.evaluator
        experience = Experience.of(self.cfg)
        self.weights = ZenohWeightSource(
            session, run, self.shapes, self.logger, experience=experience
        )
        self.replay_stats = bus.Inbox.subscribe(
            session, keys.stats(run, "replay", "0"), capacity=4, latest_only=True
        )
        self.results = bus.LatestPublisher(session, keys.eval_result(run))
        self.presence = sc.Presence(
            session,
            run,
            sc.PresenceConfig(
                "evaluator", "0", ec.stats_every_s, ec.log_every_s, LOG_FIELDS, experience
            ),
            self.logger,
        )

    # ------------------------------------------------------------------ evaluating
    def take_replay_stats(self) -> None:
        for _key, msg in self.replay_stats.drain_decoded(m.decode_stats, self.rejects):
            if "inserted" in msg.values:
                self.env_step = int(msg.values["inserted"])
                self.heard_replay = True

    def evaluate(self, version: int, weights: dict, stop: threading.Event) -> None:
        """Evaluate `weights` (of learner step `version`) and publish the result; returns
        early, recording nothing, if `stop` is set meanwhile."""

        def between_steps() -> None:
            if stop.is_set():
                raise EvaluationStopped
            self.presence.tick(self.stats)

        env_step, started = self.env_step, time.monotonic()
        self.evaluating = True
        try:
            result = self.evaluator.evaluate(
                weights, env_step, version, between_steps=between_steps
            )
        except EvaluationStopped:
            self.logger.info("stopped during the evaluation of weights v%d", version)
            return
        finally:
            self.evaluating = False
        self.eval_s = time.monotonic() - started
        self.evaluations += 1
        self.next_eval_step = next_due(version, self.cfg.evaluator.eval_every)
        best = self.evaluator.best_success
        self.results.put(
            m.encode(
                m.EvalMessage(
                    env_step=env_step,
                    learner_step=version,
                    success_rate=result.success_rate,
                    crash_rate=result.crash_rate,
                    timeout_rate=result.timeout_rate,
                    mean_return=result.mean_return,
                    episodes=result.episodes,
                    best_success=best,
                    time=time.time(),
                )
            )
        )
        self.logger.info(
            "policy alone, weights v%d at env step %d: success %.2f crash %.2f timeout %.2f "
            "return %.2f (%d episodes, %.1f s); best %.2f",
            version,
            env_step,
            result.success_rate,
            result.crash_rate,
            result.timeout_rate,
            result.mean_return,
            result.episodes,
            self.eval_s,
            best,
        )

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict[str, float]:
        values = {
            "weight_version": self.weights.version,
            "weights_received": self.weights.received,
            "weights_rejected": self.weights.rejects.total,
            "env_step": self.env_step,
            "evaluations": self.evaluations,
            "evaluating": float(self.evaluating),
            "next_eval_step": self.next_eval_step,
            "eval_s": self.eval_s,
        }
        last = self.evaluator.last_row  # the newest result (at start: eval.csv's last row)
        if last is not None:  # before any evaluation there is no policy figure at all
            values.update(
                {
                    "policy_success": float(last["success_rate"]),
                    "policy_crash_rate": float(last["crash_rate"]),
                    "policy_timeout_rate": float(last["timeout_rate"]),
                    "policy_mean_return": float(last["mean_return"]),
                    "policy_best_success": self.evaluator.best_success,
                    "eval_learner_step": float(last["learner_step"]),
                    "eval_env_step": float(last["env_step"]),
                }
            )
        return values

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        self.logger.info(
            "evaluating the DDPG policy alone on %d goals (seed %d) every %d learner updates; "
            "weights from %s, next at step %d",
            len(self.evaluator.goals),
            self.cfg.train.eval_seed,
            self.cfg.evaluator.eval_every,
            keys.weights(self.cfg.bus.run_id),
            self.next_eval_step,
        )
        wait_for_replay_until = time.monotonic() + FIRST_REPLAY_STATS_WAIT_S
        while not stop.is_set():
            self.take_replay_stats()
            if self.heard_replay or time.monotonic() >= wait_for_replay_until:
                newest = self.weights.poll(self.next_eval_step - 1)  # only versions now due
                if newest is not None:
                    self.evaluate(*newest, stop)
            self.presence.tick(self.stats)
            stop.wait(IDLE_WAIT_S)

    def close(self) -> None:
        """Final stats, undeclare everything (before the session closes), close the env
        and the view."""
        try:
            if hasattr(self, "presence"):
                self.presence.publish({**self.stats(), "stopped": 1})
                self.presence.log("final: ")
        finally:
            for part in ("presence", "results", "replay_stats", "weights"):
                if hasattr(self, part):
                    getattr(self, part).close()
            self.evaluator.close()
            self.viz.close()


def build_parser() -> argparse.ArgumentParser:
    return sc.parser(
        PROG,
        "Run the evaluator: the learner's newest weights, every evaluator.eval_every updates, "
        "driving alone (no noise, switch off) on train.eval_episodes fixed goals (seed "
        "train.eval_seed), in this process's own env; rows in <run dir>/eval.csv, the best "
        "policy in <run dir>/policy_best.safetensors, results on sg/<run>/eval.",
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        cfg, run_dir = sc.load_service_config(args)  # evaluator.* fields check themselves
        logger = sc.setup_logging("evaluator")
        if cfg.evaluator.nice:
            os.nice(cfg.evaluator.nice)
        service = sc.construct(lambda: EvaluatorService(cfg, run_dir, logger))
        return sc.serve(cfg, service, logger)

    return sc.run_guarded(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
