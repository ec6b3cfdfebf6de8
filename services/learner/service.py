"""`sguide learner`: the Learner (services/learner/learner.py) as a Zenoh service.

- Batches come from the replay's queryable ``sg/<run>/replay/sample``: a `Prefetcher`
  thread keeps learner.prefetch requests in flight (counting the batches queued, in
  requests' worth), so the round trip overlaps the updates. Each request asks for
  learner.batches_per_request batches; the reply holds up to that many (what the replay's
  limiter allows), queued for the updates one by one. A ``not_ready`` or ``rate_limited``
  reply (the replay's sample-to-insert limiter) makes it pause learner.backoff_s before
  asking again (doubling while refused); no reply (no replay yet) is retried. Both
  refusals are counted (``refused``, ``rate_limited``, ``not_ready``). A reply from a
  replay of other experience (its fingerprint differs from this learner's config's,
  common/experience.py) is refused, as is a switch episode from an actor of other
  experience (``refused_experience``; one log line per sender names the fields, from what
  it announces in its stats).
- The updates' new priorities go back on ``sg/<run>/replay/priorities`` (BLOCK), those of
  learner.priority_batches updates in one message (`ZenohPriorities`). What is held back
  is sent before every checkpoint (a restart resumes from it: nothing of the updates up to
  it is lost), whenever no batch is waiting (no priorities wait on a refused learner) and
  at shutdown. Weight broadcasts need no flush: they go to the actors, not the replay.
- The switch learns from the on-policy switch episodes actors publish on
  ``sg/<run>/episodes/*`` (REINFORCE, switch.episodes_per_update at a time), never from
  the table.
- Weights: `learner.policy_weights()` as safetensors in a WeightsMessage, version = the
  learner step, on ``sg/<run>/weights`` through the latest-value publisher (late joiners
  get the newest at once): at start and every learner.broadcast_every updates; with the
  learner's experience fingerprint and values (an actor of other experience refuses them
  and names the fields).
- Weight lag: for every episode seen, the version last broadcast minus the version the
  actor stamped on it; ``weight_lag_mean`` over the recent episodes.
- Checkpoints (learner.state_dict() + counters, atomic safetensors) in
  ``<run dir>/learner/checkpoint.safetensors`` every learner.checkpoint_every updates and
  on shutdown; restored at start unless --no-resume. ``<run dir>/policy.safetensors``
  (common.policy_file, for ``sguide eval --policy``) every learner.policy_every updates and
  at every checkpoint.
- ``<run dir>/learner/progress.json``: this start's generation (weights of a restarted
  learner carry a higher one, so actors take them whatever their version) and the newest
  step broadcast, rewritten every PROGRESS_EVERY_S. A write that fails (a full disk) is
  logged once per streak and tried again a second later; until this start's generation is
  on disk its weights are held back, since a next start would take the same generation
  and its older versions would be refused.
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

from sguide.common.atomic import RepeatedWrite, atomic_write_bytes
from sguide.common.config import Config, ConfigError
from sguide.common.experience import Experience
from sguide.common.rundir import RunDir
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import SampledBatch
from sguide.common.viz import Viz
from sguide.services import service_common as sc
from sguide.services.learner.checkpoint import CheckpointError
from sguide.services.learner.learner import Learner
from sguide.services.learner.loop import LearningLoop, LoopSchedule

PROG = "sguide learner"
PROGRESS_EVERY_S = 1.0  # learner/progress.json: how stale "updates lost" may be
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


def take_replies(
    replies: list[bus.Reply],
    rejects: m.Rejects,
    obs_dim: int,
    admit: Callable[[m.SampleReply, str], bool] = lambda _reply, _sender: True,
) -> tuple[list[SampledBatch], list[str]]:
    """The batches among the replay's `replies`, and the statuses of the refusals
    (``not_ready`` / ``rate_limited``); a bad reply is counted in `rejects` and dropped, and
    so is one `admit` refuses (a replay of other experience)."""
    batches, refusals = [], []
    for r in replies:
        if not r.ok:
            rejects.add("reply_err", "replay", r.payload[:80].decode(errors="replace"))
            continue
        reply = rejects.decode(m.decode_sample_reply, r.payload, sender=r.key, obs_dim=obs_dim)
        if reply is None or not admit(reply, r.key):
            continue
        if not reply.batches:
            refusals.append(reply.status)
        else:
            batches.extend(reply.batches)
    return batches, refusals


class Prefetcher:
    """Keeps `depth` sample requests of `per_request` batches each in flight, less the
    requests' worth of batches queued in `ready` (decoded, for the updates one by one)."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        cfg: Config,
        obs_dim: int,
        step: Callable[[], int],
        rejects: m.Rejects,
        admit: Callable[[m.SampleReply, str], bool] = lambda _reply, _sender: True,
    ) -> None:
        lc = cfg.learner
        self.admit = admit
        self.session, self.key, self.obs_dim = session, keys.replay_sample(run_id), obs_dim
        self.batch_size, self.depth = cfg.ddpg.batch_size, lc.prefetch
        self.per_request = m.parts_that_fit(
            lc.batches_per_request, self.batch_size, m.sample_row_bytes(obs_dim)
        )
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
                # In batches: a reply may hold fewer than asked for (the replay's limiter).
                while (len(pending) * self.per_request + self.ready.qsize()) < (
                    self.depth * self.per_request
                ):
                    request = m.encode(
                        m.SampleRequest(
                            batch_size=self.batch_size,
                            step=int(self.step()),
                            batches=self.per_request,
                        )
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
        batches, refusals = take_replies(replies, self.rejects, self.obs_dim, self.admit)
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


class ZenohWeights:
    """The WeightSink on the bus: a versioned WeightsMessage through the latest-value
    publisher (late joiners get the newest at once); nothing is sent while `held`."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        generation: int,
        held: bool = False,
        experience: Experience | None = None,
    ) -> None:
        self.publisher = bus.LatestPublisher(session, keys.weights(run_id))
        self.generation, self.held = generation, held
        self.experience = experience

    def publish(self, version: int, weights: dict[str, np.ndarray]) -> None:
        if self.held:
            return
        msg = m.WeightsMessage(
            version=version,
            step=version,
            time=time.time(),
            weights=weights,
            generation=self.generation,
            fingerprint=self.experience.fingerprint if self.experience else "",
            experience=self.experience.values if self.experience else {},
        )
        self.publisher.put(m.encode(msg))

    def close(self) -> None:
        self.publisher.close()


class ZenohPriorities:
    """The PrioritySink on the bus: the priorities of `per_message` updates in one
    PriorityUpdate (concatenated, stamped with the step at sending: the newest update's).
    `flush` sends what is held now; `close` flushes first."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        step: Callable[[], int],
        per_message: int = 1,
    ) -> None:
        self.publisher = bus.declare_publisher(session, keys.replay_priorities(run_id))
        self.step, self.per_message = step, per_message
        self.held: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # one per update
        self.sent = 0  # messages published

    def update_priorities(
        self, indices: np.ndarray, keys_: np.ndarray, priorities: np.ndarray
    ) -> None:
        if self.held and len(indices) != len(self.held[0][0]):
            self.flush()  # a message holds equal parts (PriorityUpdate.updates)
        self.held.append((indices, keys_, priorities))
        if len(self.held) >= self.per_message:
            self.flush()

    def flush(self) -> None:
        """Publish the priorities held, if any."""
        if not self.held:
            return
        indices, keys_, priorities = (
            np.concatenate(parts) for parts in zip(*self.held, strict=True)
        )
        update = m.PriorityUpdate(
            indices, keys_, priorities, int(self.step()), updates=len(self.held)
        )
        self.held = []
        self.publisher.put(m.encode(update))
        self.sent += 1

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.publisher.undeclare()


class LearnerService:
    """The learning loop fed from the replay service; `run` until stopped or max updates."""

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

        self.cfg, self.logger, self.max_updates = cfg, logger, max_updates
        self.run_dir = RunDir(run_dir)
        torch.set_num_threads(cfg.train.threads)
        torch.manual_seed(cfg.train.seed)
        self.layout = layout_for(cfg.sim, cfg.sim.world)
        self.learner = Learner(self.layout, cfg, cfg.train.seed)
        self.rejects = m.Rejects("rejects", logger=logger)
        self.experience = Experience.of(cfg)
        self.episode_gate = sc.ExperienceGate(self.experience, "switch episode(s)", logger)
        self.replay_gate = sc.ExperienceGate(self.experience, "sampled batches", logger)
        self.recent: deque[tuple[float, bool, int]] = deque(
            maxlen=cfg.learner.recent_episodes
        )  # return, reach, lag
        self.update_rate = sc.RateMeter()
        self.viz_rate = sc.RateMeter()  # its own: the stats' meter is read at another pace
        self.viz = Viz.open(cfg.viz, cfg.bus.run_id, "learner", 0, run_dir)
        self.resume = resume
        self.progress_write = RepeatedWrite(
            f"the progress file {self.run_dir.learner_progress}", logger
        )
        self.generation_recorded = False  # this start's generation is on disk
        self.weights: ZenohWeights | None = None  # made by connect
        self.read_progress()

    def connect(self, session: zenoh.Session, stop: threading.Event | None = None) -> None:
        """Declare the subscribers, publishers and the prefetcher on `session`."""
        run, lc = self.cfg.bus.run_id, self.cfg.learner
        self.episodes = bus.Inbox.subscribe(session, keys.episodes(run), capacity=1024)
        self.announced = sc.Announcements(session, run)  # the actors' and the replay's
        self.weights = ZenohWeights(
            session,
            run,
            self.generation,
            held=not self.generation_recorded,
            experience=self.experience,
        )
        self.priorities = ZenohPriorities(
            session,
            run,
            lambda: self.learner.step,
            m.parts_that_fit(lc.priority_batches, self.cfg.ddpg.batch_size, m.PRIORITY_ROW_BYTES),
        )
        self.loop = LearningLoop(
            self.cfg,
            self.learner,
            self.run_dir,
            self.weights,
            self.priorities,
            self.viz,
            LoopSchedule(checkpoint_every=lc.checkpoint_every, policy_every=lc.policy_every),
            view_extra=self.view_extra,
            flush_priorities=self.priorities.flush,
        )
        self.restore()
        self.presence = sc.Presence(
            session,
            run,
            sc.PresenceConfig(
                "learner", "0", lc.stats_every_s, lc.log_every_s, LOG_FIELDS, self.experience
            ),
            self.logger,
        )
        self.prefetch = Prefetcher(
            session,
            run,
            self.cfg,
            self.layout.dim,
            lambda: self.learner.step,
            self.rejects,
            self.admit_reply,
        )

    def admit_reply(self, reply: m.SampleReply, sender: str) -> bool:
        """Whether a sample reply comes from a replay of this learner's experience (the
        prefetch thread asks)."""
        theirs = self.announced.values(reply.fingerprint)
        return self.replay_gate.admit(reply.fingerprint, f"the replay ({sender})", theirs)

    def restore(self) -> None:
        if not self.resume:
            return
        try:
            restored = self.loop.restore()
        except CheckpointError as e:
            raise ConfigError(f"{e}; fix it, move it away or start with --no-resume") from None
        if restored:
            lost = max(0, self.last_run_step - self.learner.step)
            self.logger.info(
                "restored %s at step %d (generation %d): %d update(s) made after that checkpoint "
                "are lost",
                self.run_dir.learner_checkpoint,
                self.learner.step,
                self.generation,
                lost,
            )

    def read_progress(self) -> None:
        """This start's generation (one more than the last start's) and the newest step the
        last one broadcast, from learner/progress.json; written back at once, so a start that
        dies before its first checkpoint still counts (and if that write fails, the weights
        wait for a later one: see write_progress)."""
        path = self.run_dir.learner_progress
        previous = {"generation": 0, "step": 0}
        if self.resume and path.exists():
            try:
                previous = json.loads(path.read_text())
                previous = {
                    "generation": int(previous["generation"]),
                    "step": int(previous["step"]),
                }
            except (OSError, ValueError, KeyError, TypeError) as e:
                self.logger.warning("ignoring unreadable %s (%s)", path, e)
        self.generation = previous["generation"] + 1
        self.last_run_step = previous["step"]
        self.write_progress(previous["step"])

    def write_progress(self, step: int) -> bool:
        """Record this start's generation and `step`; True if written. A failure (a full disk)
        is logged once per streak and harmless: the caller goes on and tries again later.
        The first success releases the weights held back until then."""
        self.progress_at = time.monotonic()
        data = json.dumps({"generation": self.generation, "step": int(step)}).encode()
        # Rewritten every second from the update loop: it must survive a killed process, not a
        # machine crash, so no fsync on that path.
        path = self.run_dir.learner_progress
        if not self.progress_write(lambda: atomic_write_bytes(path, data, fsync=False)):
            return False
        if not self.generation_recorded:
            self.generation_recorded = True
            if self.weights is not None and self.weights.held:
                self.weights.held = False
                self.loop.broadcast()
        return True

    def take_episodes(self) -> None:
        self.announced.update()
        received = [
            (key, msg)
            for key, msg in self.episodes.drain_decoded(
                m.decode_episode, self.rejects, max_items=256, obs_dim=self.layout.dim
            )
            if self.episode_gate.admit(
                msg.fingerprint,
                f"actor {msg.actor} ({key})",
                self.announced.values(msg.fingerprint),
            )
        ]
        for _, msg in received:
            ep = msg.episode
            self.recent.append(
                (ep.episode_return, ep.event == "reach", self.loop.weight_version - msg.version)
            )
        for problem in self.loop.add_episodes(msg.episode for _, msg in received):
            self.rejects.add("episode", received[0][0] if received else "episodes", problem)

    def lag(self) -> float:
        return float(np.mean([r[2] for r in self.recent])) if self.recent else 0.0

    def view_extra(self) -> dict[str, float]:
        return {"updates_per_s": self.viz_rate(self.learner.step), "weight_lag": self.lag()}

    # ------------------------------------------------------------------ stats
    def stats(self) -> dict[str, float]:
        recent, loop = self.recent, self.loop
        values = {
            "step": self.learner.step,
            "updates_per_s": self.update_rate(self.learner.step),
            "switch_step": self.learner.switch_step,
            "weight_version": loop.weight_version,
            "weight_lag_mean": self.lag(),
            "episodes": loop.episodes_seen,
            "mean_return": float(np.mean([r[0] for r in recent])) if recent else 0.0,
            "success_rate": float(np.mean([r[1] for r in recent])) if recent else 0.0,
            "refused": self.prefetch.refused,
            "unanswered": self.prefetch.unanswered,
            "rate_limited": self.prefetch.refusals.get("rate_limited", 0),
            "not_ready": self.prefetch.refusals.get("not_ready", 0),
            "prefetched": self.prefetch.ready.qsize(),
            "rejected": self.rejects.total,
            "refused_experience": self.episode_gate.refused + self.replay_gate.refused,
            "priority_messages": self.priorities.sent,
            "checkpoints": loop.checkpoints,
        }
        values.update(loop.figures())
        return values

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        max_updates = self.max_updates
        self.update_rate(self.learner.step)
        self.viz_rate(self.learner.step)
        self.loop.broadcast()
        self.logger.info(
            "learning from %s at step %d (%s engine on %s); weights on %s",
            keys.replay_sample(self.cfg.bus.run_id),
            self.learner.step,
            self.learner.impl,
            self.learner.device,
            keys.weights(self.cfg.bus.run_id),
        )
        while not stop.is_set() and (max_updates is None or self.learner.step < max_updates):
            self.take_episodes()
            batch = self.prefetch.get(timeout=0.02)
            if batch is not None:
                self.loop.update(batch)
            else:  # none waiting: send the priorities held rather than let them age
                self.priorities.flush()
            # Idle too: weights held back by a failed write must not wait for batches (the
            # actors may need them to make any).
            if time.monotonic() - self.progress_at >= PROGRESS_EVERY_S:
                self.write_progress(self.loop.weight_version)
            self.presence.tick(self.stats)

    def close(self) -> None:
        """Checkpoint and undeclare everything (before the session closes); close the view."""
        if not hasattr(self, "prefetch"):  # connect failed part-way: nothing was learned
            self.viz.close()
            return
        try:
            self.prefetch.close()
            self.loop.checkpoint()
            self.loop.broadcast()
            self.write_progress(self.loop.weight_version)
            self.presence.publish(self.stats())
            self.presence.log("final: ")
            self.logger.info("checkpoint written to %s", self.run_dir.learner_checkpoint)
        finally:
            self.presence.close()
            self.announced.close()
            self.episodes.close()
            self.weights.close()
            self.priorities.close()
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
    """What load_config could not check (its fields check themselves): --max-updates, and
    learner.batches_per_request against the messages' bound."""
    sc.require(
        max_updates is None or max_updates >= 0,
        "--max-updates",
        f"must be >= 0, got {max_updates!r}",
    )
    sc.require(
        cfg.learner.batches_per_request <= m.MAX_SAMPLE_BATCHES,
        "learner.batches_per_request",
        f"must be <= {m.MAX_SAMPLE_BATCHES}, got {cfg.learner.batches_per_request}",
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
