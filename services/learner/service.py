"""`sguide learner`: the Learner (services/learner/learner.py) as a Zenoh service.

- Batches come from the replay's queryable ``sg/<run>/replay/sample``: a `Prefetcher`
  thread keeps learner.prefetch requests in flight, so the round trip overlaps the
  updates. A ``not_ready`` or ``rate_limited`` reply (the replay's sample-to-insert
  limiter) makes it pause learner.backoff_s before asking again (doubling while refused);
  no reply (no replay yet) is retried. Both refusals are counted (``refused``,
  ``rate_limited``, ``not_ready``).
- Each update's new priorities go back on ``sg/<run>/replay/priorities`` (BLOCK).
- The switch learns from the on-policy switch episodes actors publish on
  ``sg/<run>/episodes/*`` (REINFORCE, switch.episodes_per_update at a time), never from
  the table.
- Weights: `learner.policy_weights()` as safetensors in a WeightsMessage, version = the
  learner step, on ``sg/<run>/weights`` through the latest-value publisher (late joiners
  get the newest at once): at start and every learner.broadcast_every updates.
- Weight lag: for every episode seen, the version last broadcast minus the version the
  actor stamped on it; ``weight_lag_mean`` over the recent episodes.
- Checkpoints (learner.state_dict() + counters, atomic safetensors) in
  ``<run dir>/learner/checkpoint.safetensors`` every learner.checkpoint_every updates and
  on shutdown; restored at start unless --no-resume. ``<run dir>/policy.safetensors``
  (common.policy_file, for ``sguide eval --policy``) every learner.policy_every updates and
  at every checkpoint.
- The Rerun view (common.viz, sink from viz.*; default a file
  ``<run dir>/viz/learner-0.rrd``): every VIZ_EVERY updates the losses, q_mean,
  updates_per_s, weight_lag and the switch's figures on the ``update`` timeline; the
  overall controller shares of the switch's decisions over the recent episodes
  (``curves/usage/all``) as episodes arrive.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import zenoh

from sguide.common.config import Config, ConfigError, to_dict
from sguide.common.policy_file import save_policy_file
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import SampledBatch
from sguide.common.viz import Viz
from sguide.services import service_common as sc
from sguide.services.learner.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from sguide.services.learner.learner import Learner

PROG = "sguide learner"
CHECKPOINT = "checkpoint.safetensors"
MAX_BACKOFF_FACTOR = 16  # repeated refusals stretch the pause up to this many backoff_s
LOG_FIELDS = (
    "step",
    "updates_per_s",
    "weight_version",
    "weight_lag_mean",
    "episodes",
    "mean_return",
    "success_rate",
    "critic_loss",
    "actor_loss",
    "refused",
)
VIZ_EVERY = 100  # updates between learner figures in the Rerun view
USAGE_EPISODES = 50  # recent switch episodes in the overall controller shares
SWITCH_FIELDS = ("switch_loss", "baseline_loss", "switch_entropy", "p_ddpg", "p_pid", "p_oa")


def take_replies(
    replies: list[bus.Reply], rejects: m.Rejects, obs_dim: int
) -> tuple[list[SampledBatch], list[str]]:
    """The batches among the replay's `replies`, and the statuses of the refusals
    (``not_ready`` / ``rate_limited``); a bad reply is counted in `rejects` and dropped."""
    batches, refusals = [], []
    for r in replies:
        if not r.ok:
            rejects.add("reply_err", "replay", r.payload[:80].decode(errors="replace"))
            continue
        reply = rejects.decode(m.decode_sample_reply, r.payload, sender=r.key, obs_dim=obs_dim)
        if reply is None:
            continue
        if reply.batch is None:
            refusals.append(reply.status)
        else:
            batches.append(reply.batch)
    return batches, refusals


class Prefetcher:
    """Keeps `depth` sample requests in flight; the decoded batches queue in `ready`."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        cfg: Config,
        obs_dim: int,
        step: Callable[[], int],
        rejects: m.Rejects,
    ) -> None:
        lc = cfg.learner
        self.session, self.key, self.obs_dim = session, keys.replay_sample(run_id), obs_dim
        self.batch_size, self.depth = cfg.ddpg.batch_size, lc.prefetch
        self.timeout, self.backoff = lc.sample_timeout_s, lc.backoff_s
        self.step, self.rejects = step, rejects
        self.ready: queue.Queue[SampledBatch] = queue.Queue()
        self.refused = 0  # not_ready / rate_limited replies
        self.refusals = {"not_ready": 0, "rate_limited": 0}
        self.unanswered = 0  # requests no replay answered in time
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        pending: deque[bus.PendingQuery] = deque()
        hold_until, pause = 0.0, self.backoff
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= hold_until:
                while len(pending) + self.ready.qsize() < self.depth:
                    request = m.encode(
                        m.SampleRequest(batch_size=self.batch_size, step=int(self.step()))
                    )
                    pending.append(
                        bus.start_query(self.session, self.key, request, timeout=self.timeout)
                    )
            if not pending:
                self._stop.wait(max(0.001, min(pause, hold_until - now)))
                continue
            if self._take(pending.popleft().result()):
                pause = self.backoff
            elif time.monotonic() >= hold_until:  # refused again after a pause: pause longer
                hold_until = time.monotonic() + pause
                pause = min(pause * 2, self.backoff * MAX_BACKOFF_FACTOR)

    def _take(self, replies: list[bus.Reply]) -> bool:
        """Queue the batches among `replies`; False if the replay refused or did not answer."""
        if not replies:
            self.unanswered += 1
            return False
        batches, refusals = take_replies(replies, self.rejects, self.obs_dim)
        for status in refusals:
            self.refused += 1
            self.refusals[status] = self.refusals.get(status, 0) + 1
        for batch in batches:
            self.ready.put(batch)
        return bool(batches)

    def get(self, timeout: float) -> SampledBatch | None:
        try:
            return self.ready.get(timeout=timeout)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(self.timeout + 3)


class LearnerService:
    """The Learner, its bus endpoints and its files; `run` until stopped or max updates."""

    def __init__(
        self,
        cfg: Config,
        run_dir: Path,
        resume: bool,
        logger: logging.Logger,
        max_updates: int | None = None,
    ) -> None:
        """Build the Learner, restore its checkpoint and open the view (before connecting:
        a bad config or checkpoint is reported at once). `run` ends at `max_updates`."""
        from sguide.common.sim import layout_for

        self.cfg, self.run_dir, self.logger, self.max_updates = cfg, run_dir, logger, max_updates
        lc = cfg.learner
        torch.set_num_threads(cfg.train.threads)
        torch.manual_seed(cfg.train.seed)
        self.layout = layout_for(cfg.sim, cfg.sim.world)
        self.learner = Learner(self.layout, cfg, cfg.train.seed)
        self.path = sc.service_dir(lc.dir, run_dir, "learner") / CHECKPOINT
        self.policy_path = run_dir / "policy.safetensors"
        self.episodes_seen = 0
        self.checkpoints = 0
        if resume and self.path.exists():
            self.restore()
        self.rejects = m.Rejects("rejects", logger=logger)
        self.recent: deque[tuple[float, bool, int]] = deque(
            maxlen=lc.recent_episodes
        )  # return, reach, lag
        self.pending_episodes: list = []
        self.metrics: dict[str, float] = {}
        self.switch_metrics: dict[str, float] = {}
        self.weight_version = -1
        self.update_rate = sc.RateMeter()
        self.viz = Viz.open(cfg.viz, cfg.bus.run_id, "learner", 0, run_dir)
        self.viz_rate = sc.RateMeter()  # its own: the stats' meter is read at another pace
        self.usage: deque[np.ndarray] = deque(maxlen=USAGE_EPISODES)  # decisions per controller

    def connect(self, session: zenoh.Session, stop: threading.Event | None = None) -> None:
        """Declare the subscribers, publishers and the prefetcher on `session`."""
        run, lc = self.cfg.bus.run_id, self.cfg.learner
        self.episodes = bus.Inbox.subscribe(session, keys.episodes(run), capacity=1024)
        self.priorities = bus.declare_publisher(session, keys.replay_priorities(run))
        self.weights = bus.LatestPublisher(session, keys.weights(run))
        self.presence = sc.Presence(
            session,
            run,
            sc.PresenceConfig("learner", "0", lc.stats_every_s, lc.log_every_s, LOG_FIELDS),
            self.logger,
        )
        self.prefetch = Prefetcher(
            session, run, self.cfg, self.layout.dim, lambda: self.learner.step, self.rejects
        )

    # ------------------------------------------------------------------ learning
    def broadcast(self) -> None:
        step = self.learner.step
        msg = m.WeightsMessage(
            version=step, step=step, time=time.time(), weights=self.learner.policy_weights()
        )
        self.weights.put(m.encode(msg))
        self.weight_version = step

    def update(self, batch: SampledBatch) -> None:
        priorities, self.metrics = self.learner.update(batch)
        step = self.learner.step
        self.priorities.put(m.encode(m.PriorityUpdate(batch.indices, batch.keys, priorities, step)))
        lc = self.cfg.learner
        if step % lc.broadcast_every == 0:
            self.broadcast()
        if step % VIZ_EVERY == 0 and self.viz.enabled:
            self.view_stats()
        if step % lc.checkpoint_every == 0:
            self.checkpoint()
        elif step % lc.policy_every == 0:
            self.save_policy()

    def take_episodes(self) -> None:
        received = self.episodes.drain_decoded(
            m.decode_episode, self.rejects, max_items=256, obs_dim=self.layout.dim
        )
        for key, msg in received:
            ep = msg.episode
            self.episodes_seen += 1
            self.recent.append(
                (ep.episode_return, ep.event == "reach", self.weight_version - msg.version)
            )
            self.pending_episodes.append((key, ep))
            self.usage.append(np.bincount(ep.decision, minlength=3)[:3])
        if received and self.viz.enabled:
            self.viz.usage_overall(np.sum(self.usage, axis=0), self.learner.step, timeline="update")
        n = self.cfg.switch.episodes_per_update
        while len(self.pending_episodes) >= n:
            batch, self.pending_episodes = self.pending_episodes[:n], self.pending_episodes[n:]
            try:
                self.switch_metrics = (
                    self.learner.update_switch([ep for _, ep in batch]) or self.switch_metrics
                )
            except ValueError as e:  # e.g. a decision for a controller not in play
                self.rejects.add("episode", batch[0][0], str(e))

    def view_stats(self) -> None:
        """The learner's figures in the Rerun view, on the ``update`` timeline."""
        recent = self.recent
        values = {
            "updates_per_s": self.viz_rate(self.learner.step),
            "weight_lag": float(np.mean([r[2] for r in recent])) if recent else 0.0,
        }
        for k in ("critic_loss", "actor_loss", "q_mean", "td_abs_mean"):
            if k in self.metrics:
                values[k] = self.metrics[k]
        values.update(
            {k: self.switch_metrics[k] for k in SWITCH_FIELDS if k in self.switch_metrics}
        )
        self.viz.learner_stats(values, self.learner.step)

    # ------------------------------------------------------------------ files
    def save_policy(self) -> None:
        save_policy_file(
            self.policy_path,
            self.learner.policy_weights(),
            self.cfg,
            {"learner_step": self.learner.step},
        )

    def checkpoint(self) -> None:
        meta = {
            "config": json.dumps(to_dict(self.cfg)),
            "step": str(self.learner.step),
            "episodes_seen": str(self.episodes_seen),
        }
        save_checkpoint(self.path, self.learner.state_dict(), meta)
        self.checkpoints += 1
        self.save_policy()

    def restore(self) -> None:
        try:
            tensors, meta = load_checkpoint(self.path)
            self.learner.load_state_dict(tensors)
            self.episodes_seen = int(meta.get("episodes_seen", "0"))
        except (CheckpointError, ValueError, KeyError) as e:
            raise ConfigError(
                f"cannot restore the learner checkpoint {self.path} ({e}); "
                "fix it, move it away or start with --no-resume"
            ) from None
        self.logger.info("restored %s at step %d", self.path, self.learner.step)

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict[str, float]:
        recent = self.recent
        values = {
            "step": self.learner.step,
            "updates_per_s": self.update_rate(self.learner.step),
            "switch_step": self.learner.switch_step,
            "weight_version": self.weight_version,
            "weight_lag_mean": float(np.mean([r[2] for r in recent])) if recent else 0.0,
            "episodes": self.episodes_seen,
            "mean_return": float(np.mean([r[0] for r in recent])) if recent else 0.0,
            "success_rate": float(np.mean([r[1] for r in recent])) if recent else 0.0,
            "refused": self.prefetch.refused,
            "unanswered": self.prefetch.unanswered,
            "rate_limited": self.prefetch.refusals.get("rate_limited", 0),
            "not_ready": self.prefetch.refusals.get("not_ready", 0),
            "prefetched": self.prefetch.ready.qsize(),
            "rejected": self.rejects.total,
            "checkpoints": self.checkpoints,
        }
        for k in ("critic_loss", "actor_loss", "q_mean", "td_abs_mean"):
            if k in self.metrics:
                values[k] = self.metrics[k]
        for k in SWITCH_FIELDS:
            if k in self.switch_metrics:
                values[k] = self.switch_metrics[k]
        return values

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        max_updates = self.max_updates
        self.update_rate(self.learner.step)
        self.viz_rate(self.learner.step)
        self.broadcast()
        self.logger.info(
            "learning from %s at step %d (%s engine); weights on %s",
            keys.replay_sample(self.cfg.bus.run_id),
            self.learner.step,
            self.learner.impl,
            keys.weights(self.cfg.bus.run_id),
        )
        while not stop.is_set() and (max_updates is None or self.learner.step < max_updates):
            self.take_episodes()
            batch = self.prefetch.get(timeout=0.02)
            if batch is not None:
                self.update(batch)
            self.presence.tick(self.stats)

    def close(self) -> None:
        """Checkpoint and undeclare everything (before the session closes); close the view."""
        if not hasattr(self, "prefetch"):  # connect failed part-way: nothing was learned
            self.viz.close()
            return
        try:
            self.prefetch.close()
            self.checkpoint()
            self.broadcast()
            self.presence.publish(self.stats())
            self.presence.log("final: ")
            self.logger.info("checkpoint written to %s", self.path)
        finally:
            self.presence.close()
            self.episodes.close()
            self.weights.close()
            self.priorities.undeclare()
            self.viz.close()


def build_parser() -> argparse.ArgumentParser:
    p = sc.parser(
        PROG,
        "Run the learner: DDPG on batches sampled from the replay service, REINFORCE on "
        "the actors' switch episodes, versioned weight broadcasts; checkpoints under "
        "<run dir>/learner, the policy in <run dir>/policy.safetensors.",
    )
    p.add_argument(
        "--max-updates",
        type=int,
        metavar="N",
        help="stop once the learner step reaches N (default: run until stopped)",
    )
    p.add_argument(
        "--resume",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="restore <run dir>/learner/checkpoint.safetensors if it exists (default: yes)",
    )
    return p


def check_config(cfg: Config, max_updates: int | None) -> None:
    lc = cfg.learner
    sc.positive(
        "learner",
        lc,
        (
            "broadcast_every",
            "prefetch",
            "checkpoint_every",
            "policy_every",
            "sample_timeout_s",
            "backoff_s",
            "recent_episodes",
            "stats_every_s",
            "log_every_s",
        ),
    )
    sc.positive("switch", cfg.switch, ("episodes_per_update",))
    sc.positive("train", cfg.train, ("threads",))
    sc.require(
        max_updates is None or max_updates >= 0,
        "--max-updates",
        f"must be >= 0, got {max_updates!r}",
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        cfg, run_dir = sc.load_service_config(args)
        check_config(cfg, args.max_updates)
        logger = sc.setup_logging("learner")
        service = sc.construct(
            lambda: LearnerService(cfg, run_dir, args.resume, logger, args.max_updates)
        )
        return sc.serve(cfg, service, logger)

    return sc.run_guarded(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
