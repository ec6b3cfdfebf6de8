"""`sguide actor --id I`: one actor process: the ActorLoop with a source, over Zenoh.

The loop (services/actor/loop.py) steps its observation source (common/interfaces.py
`ActorSource`: the sim or a ROS 2 robot, services/sources.py; or a recording) and hands experience to a `ZenohSink` and takes weights
from a `ZenohWeightSource` (services/weights.py). At start it waits at most
actor.replay_wait_s for the replay to subscribe to its transitions (so the first chunks
are not sent to nobody); if none does but the router mesh has replays of other runs (their
liveliness keys name the run), its --run-id is wrong: it exits 2 naming them. It never waits on the learner: at start it waits at most
actor.weights_wait_s for the learner's (cached) weights, then
acts with locally initialised ones, version 0 (the learner's own step-0 weights: same
seed, same construction) until newer ones arrive. Seeded with train.seed + actor id (and differently
for a restarted process of the same id, so it does not repeat its predecessor's experience).

Pacing (actor.throttle, default on): before each step the actor checks its share of the
replay's insert allowance (``sg/<run>/replay/limiter``, services/actor/transport.py
`Pacer`) and, while it is used up, waits in small sleeps (still publishing stats, still
honouring a stop) until the learner has sampled enough: the data does not outrun the
learner, and nothing is lost. With no limiter message for actor.limiter_stale_s (no
replay, or it is down) it steps unthrottled (then the data can outrun the learner). It
never waits on the learner's weights.

The Rerun view (common.viz, sink from viz.*; default ``<run dir>/viz/actor-<id>.rrd``):
the world, and the loop's episodes and steps through its observer hook (trajectories
coloured by controller, robot, laser, goal, returns, usage).

Zero loss: each sent chunk stays in the outbox (in memory and under
``<run dir>/outbox/``) until the replay acknowledges it as durable; a restarted actor first
delivers what its predecessors left there (`deliver_leftovers`), then acts. With its step
budget done it waits (at most actor.deliver_s) until the replay has acknowledged every
chunk, also when no replay has started yet (`deliver`).

``--load RATE --recording FILE`` makes it a load actor (services/load_actor.py): a real
run's recorded transitions at RATE env steps/s instead of the sim, through all of the above.

Stats on ``sg/<run>/stats/actor/<id>`` about once a second, a liveliness token on
``sg/<run>/alive/actor/<id>``, a status line on stdout every few seconds. ``--steps N``
stops after N env steps; otherwise it runs until SIGTERM / SIGINT. Either way the last
partial chunk is flushed, final stats are sent and the session is closed; exit code 0.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import zenoh

from sguide.common.config import ActorServiceConfig, Config, ConfigError, check_value
from sguide.common.experience import Experience
from sguide.common.interfaces import ActorSource
from sguide.common.policy import Policy, acting_weight_shapes
from sguide.common.rundir import RunDir
from sguide.common.transport.bus import SharedLatest
from sguide.common.viz import Viz
from sguide.services import service_common as sc
from sguide.services.actor.loop import ActorLoop
from sguide.services.actor.outbox import load_leftovers
from sguide.services.actor.transport import Pacer, ZenohLimiter, ZenohSink, other_runs
from sguide.services.books import books_dir, write_actor_books
from sguide.services.weights import WeightFeed, ZenohWeightSource

PROG = "sguide actor"
LOG_FIELDS = (
    "env_step",
    "steps_per_s",
    "episodes",
    "weight_version",
    "weights_received",
    "chunks_sent",
    "throttled_s",
    "episode_return",
    "success_rate",
)
# Pause after the last chunk before closing, so zenoh sends what is still queued.
CLOSE_LINGER_S = 0.5
THROTTLE_SLEEP_S = 0.005  # one pause while waiting for acknowledgements (deliver, drain)
# The longest wait for the next limiter message while the insert allowance is used up (the
# allowance only changes when one arrives; the wait ends as soon as it does).
LIMITER_WAIT_S = 0.05
RESTART_SEED_STRIDE = 100_003  # seed offset per earlier process of the same actor id
WAIT_REPORT_S = 5.0  # a wait without progress this long is logged, with whom it waits for


def initial_weights(source: ActorSource, cfg: Config) -> dict:
    """The learner's step-0 policy weights, built locally: the networks only, no targets
    or optimisers (torch only on this path)."""
    import torch

    from sguide.common.nets import initial_policy_weights

    torch.set_num_threads(1)
    return initial_policy_weights(source.layout, cfg, cfg.train.seed)


class ActorService:
    """One ActorLoop wired to Zenoh, with stats."""

    experience_source = "sim"  # the source tag of its chunks and episodes (messages.SOURCES)

    def __init__(
        self,
        cfg: Config,
        actor_id: int,
        logger: logging.Logger,
        run_dir: Path | None = None,
        steps: int | None = None,
        *,
        source: ActorSource,
    ) -> None:
        """Step `source` (opened by the caller: services/sources.py `make_source`) and open
        the view (before connecting: a bad world is reported at once). `run` ends after
        `steps` env steps (None: when stopped)."""
        self.cfg, self.actor_id, self.logger, self.steps = cfg, actor_id, logger, steps
        self.source = source
        self.recent: deque[bool] = deque(maxlen=cfg.actor.recent_episodes)
        self.last_return = 0.0
        self.step_rate = sc.RateMeter()
        self.pacer = Pacer(actor_id, cfg.actor.limiter_stale_s)
        self.paced = False  # whether the last pacing check had a fresh limiter
        self.throttled_s = 0.0  # time spent waiting for the allowance
        self.throttle_waits = 0
        self.viz = self._open_viz(run_dir)
        self.run_dir = run_dir
        self.experience = Experience.of(cfg)
        # A load group's shared subscriptions (services/load_actor.py); else its own.
        self.weight_feed: WeightFeed | None = None
        self.limiter_feed: SharedLatest | None = None

    def _open_viz(self, run_dir: Path | None) -> Viz:
        viz = Viz.open(self.cfg.viz, self.cfg.bus.run_id, "actor", self.actor_id, run_dir)
        world = getattr(self.source, "world", None)  # a robot has no world file
        if world is not None:
            viz.log_world(world)
        viz.set_laser_angles(self.actor_id, self.source.layout.beam_angles())
        return viz

    def connect(self, session: zenoh.Session, stop: threading.Event) -> None:
        """Declare the sink, the weight source and the stats on `session`; take the first
        weights (at most actor.weights_wait_s from the learner, else local ones)."""
        cfg, run, layout = self.cfg, self.cfg.bus.run_id, self.source.layout
        outbox_root = RunDir(self.run_dir).outbox if self.run_dir is not None else None
        leftovers = []  # read before the sink makes this process's own outbox folder
        if outbox_root is not None:
            leftovers = load_leftovers(
                outbox_root,
                self.actor_id,
                layout.dim,
                cfg.actor.resend_after_s,
                self.logger,
                old_discount=cfg.ddpg.bootstrap_gamma,
            )
        self.sink = ZenohSink(
            session,
            run,
            self.actor_id,
            cfg.actor.outbox_chunks,
            cfg.actor.resend_after_s,
            outbox_root,
            on_sent=self.write_books,
            source=self.experience_source,
            fingerprint=self.experience.fingerprint,
        )
        self.sink.leftovers = leftovers
        self.weights = ZenohWeightSource(
            session,
            run,
            acting_weight_shapes(layout, cfg),
            self.logger,
            self.weight_feed,
            self.experience,
        )
        self.limiter = ZenohLimiter(session, run, self.logger, self.limiter_feed)
        self.presence = sc.Presence(
            session,
            run,
            sc.PresenceConfig(
                "actor",
                str(self.actor_id),
                cfg.actor.stats_every_s,
                cfg.actor.log_every_s,
                LOG_FIELDS,
                self.experience,
            ),
            self.logger,
        )

        def starting() -> None:  # stats while waiting: alive, not stepping yet
            self.presence.tick(
                lambda: {
                    "env_step": 0,
                    "starting": 1,
                    "replay_subscribed": float(self.sink.subscribed),
                }
            )

        replay_subscribed = self.sink.wait_for_subscriber(cfg.actor.replay_wait_s, stop, starting)
        if stop.is_set():
            return  # stopped while waiting: build nothing more (`run` returns at once)
        if not replay_subscribed:
            others = other_runs(session, run)
            if others:  # a wrong --run-id: its chunks would go to nobody, forever
                raise ConfigError(
                    f"no replay of run {run!r} within {cfg.actor.replay_wait_s:g}s, but this "
                    f"router mesh serves run(s) {', '.join(map(repr, others))}: is --run-id "
                    f"(bus.run_id) right?"
                )
            self.logger.info(
                "no replay subscribed within %gs: acting anyway (the replay will report "
                "the chunks it missed as gaps)",
                cfg.actor.replay_wait_s,
            )
        if not self.weights.wait(cfg.actor.weights_wait_s, stop, starting):
            if stop.is_set():
                return
            self.logger.info(
                "no weights from the learner within %gs: acting with local version-0 weights",
                cfg.actor.weights_wait_s,
            )
            self.weights.offer(0, self.initial_weights())
        self.loop = self.make_loop()
        self.step_rate(0)

    def initial_weights(self) -> dict:
        """The weights to act with while the learner's have not come."""
        return initial_weights(self.source, self.cfg)

    def make_loop(self) -> ActorLoop:
        """What `run` steps (services/load_actor.py steps a recording instead)."""
        return ActorLoop(
            self.source,
            self.source.layout,
            self.cfg,
            Policy(self.source.layout, self.cfg),
            self.sink,
            self.weights,
            seed=self.seed(),
            actor_id=self.actor_id,
            observer=self.viz.observe if self.viz.enabled else None,
        )

    def seed(self) -> int:
        """train.seed + actor id; a restarted actor process (an earlier one of this id left
        its books in the run) draws other episodes, or it would repeat its predecessor's
        experience transition for transition."""
        earlier = 0
        if self.run_dir is not None:
            earlier = len(list(books_dir(self.run_dir).glob(f"actor-{self.actor_id}-*.json")))
        return self.cfg.train.seed + self.actor_id + RESTART_SEED_STRIDE * earlier

    def stats(self) -> dict[str, float]:
        loop, sink = self.loop, self.sink
        return {
            "env_step": loop.env_step,
            "steps_per_s": self.step_rate(loop.env_step),
            "episodes": loop.episodes,
            "weight_version": loop.version,
            "weights_received": self.weights.received,
            "weights_rejected": self.weights.rejects.total,
            **self.weights.delay_ms(),
            "chunks_sent": sink.chunks_sent,
            "outbox": len(sink.outbox),
            "outbox_leftover": sum(len(left.outbox) for left in sink.leftovers),
            "chunks_resent": sink.outbox.resent,
            "transitions_sent": sink.transitions_sent,
            "episodes_sent": sink.episodes_sent,
            "episode_return": self.last_return,
            "replay_subscribed": float(sink.subscribed),
            "success_rate": sum(self.recent) / len(self.recent) if self.recent else 0.0,
            "throttle": float(self.cfg.actor.throttle),
            "paced": float(self.paced),
            "throttled_s": self.throttled_s,
            "throttle_waits": self.throttle_waits,
            "limiter_received": self.limiter.received,
            "limiter_rejected": self.limiter.rejects.total,
            "insert_share": self.pacer.share,
        }

    def take_limiter(self, wait_s: float = 0.0) -> bool:
        """Take the newest limiter message (waiting up to `wait_s` for one if none is
        queued); True while the limiter is fresh (logs changes)."""
        msg = self.limiter.poll(wait_s)
        now = time.monotonic()
        if msg is not None:
            self.pacer.update(msg, now)
            resent = self.sink.take_limiter(msg)
            if resent:
                self.logger.info(
                    "sent %d unacknowledged chunk(s) again (replay epoch %x, it had counted %d "
                    "of my %d transitions)",
                    resent,
                    msg.epoch,
                    msg.counted.get(str(self.actor_id), 0),
                    self.sink.transitions_sent,
                )
        fresh = self.pacer.fresh(now)
        if fresh != self.paced:
            self.paced = fresh
            if fresh:
                lim = self.pacer.latest
                self.logger.info(
                    "pacing to the replay's rate limiter (R %g, error buffer %g, %d actor(s))",
                    lim.samples_per_insert,
                    lim.error_buffer,
                    lim.actors,
                )
            else:
                self.logger.info(
                    "no limiter message for %gs: stepping unthrottled (the data can outrun the "
                    "learner; nothing is lost)",
                    self.pacer.stale_s,
                )
        return fresh

    def may_step(self) -> bool:
        """False while the outbox is full (the replay has not acknowledged enough) or, with
        throttle on and a fresh limiter, while this actor's insert share is used up."""
        if self.sink.outbox.full:
            return False
        fresh = self.pacer.fresh(time.monotonic())
        if not (self.cfg.actor.throttle and fresh):
            return True
        return self.pacer.may_step(
            self.loop.transitions, self.sink.transitions_sent, time.monotonic()
        )

    def pace(self, stop: threading.Event) -> None:
        """Before a step: wait while `may_step` says no. Its partial chunk goes out first, so
        that the replay (and the learner) can count it. A wait that sees no progress for
        WAIT_REPORT_S says whom it waits for (and the outbox sends again what may be lost)."""
        self.take_limiter()
        if self.may_step():
            return
        started = report_at = time.monotonic()
        self.throttle_waits += 1
        self.loop.flush()
        while not stop.is_set():
            self.take_limiter(LIMITER_WAIT_S)
            if self.may_step():
                break
            self.presence.tick(self.stats)
            now = time.monotonic()
            if now - report_at >= WAIT_REPORT_S:
                report_at = now
                self.logger.warning("waiting %.0fs: %s", now - started, self.waiting_for())
        self.throttled_s += time.monotonic() - started

    def waiting_for(self) -> str:
        """Who this actor waits for, in words (for the log)."""
        outbox, lim = self.sink.outbox, self.pacer.latest
        if outbox.full:
            return (
                f"the replay to acknowledge {len(outbox)} sent chunk(s) as durable (outbox full; "
                f"replay epoch {outbox.epoch if outbox.epoch is None else f'{outbox.epoch:x}'})"
            )
        uncounted = self.pacer.uncounted(self.loop.transitions, self.sink.transitions_sent)
        return (
            f"the learner: the replay's insert allowance is used up (my uncounted transitions "
            f"{uncounted} >= my share {self.pacer.share:.0f}; replay inserted {lim.inserted}, "
            f"learner sampled {lim.sampled:.0f} updates)"
        )

    def drain(self, timeout: float) -> int:
        """Wait up to `timeout` s for the replay to acknowledge every sent chunk; returns how
        many are still unacknowledged."""
        deadline = time.monotonic() + timeout
        while len(self.sink.outbox) and time.monotonic() < deadline:
            if not self.take_limiter():  # no replay to hear from: waiting cannot help
                break
            time.sleep(0.02)
        return len(self.sink.outbox)

    def run(self, stop: threading.Event) -> None:
        if not hasattr(self, "loop"):  # stopped while connecting
            return
        steps, throttle = self.steps, self.cfg.actor.throttle
        self.logger.info(
            "actor %d acting (source %s, weights version %d, %s)",
            self.actor_id,
            self.cfg.actor.source,
            self.loop.version,
            "paced by the replay's limiter" if throttle else "throttle off",
        )
        self.deliver_leftovers(stop)
        while not stop.is_set() and (steps is None or self.loop.env_step < steps):
            self.pace(stop)
            if stop.is_set():
                break
            summary = self.loop.step()
            if summary is not None:
                self.recent.append(summary.event == "reach")
                self.last_return = summary.episode_return
            self.presence.tick(self.stats)
        if not stop.is_set():  # its step budget is done: deliver everything before leaving
            self.loop.flush(final=True)
            self.write_books()
            self.deliver(stop)

    def deliver(self, stop: threading.Event) -> None:
        """Wait, until stopped or for actor.deliver_s, for the replay to acknowledge every
        sent chunk (sending again what it lost): an actor whose budget is done must not take
        unacknowledged chunks with it, e.g. while the router is down, or before a slow
        replay has started (then its first limiter message has every chunk sent again).
        What is left stays in the outbox folder for the next process of this actor id."""
        outbox = self.sink.outbox

        def whom() -> str:
            if outbox.epoch is None:
                run = self.cfg.bus.run_id
                return (
                    f"a replay of run {run!r} to acknowledge {len(outbox)} sent chunk(s) before "
                    "exiting (none heard from yet)"
                )
            return f"the replay to acknowledge {len(outbox)} sent chunk(s) before exiting"

        waited = self.wait_for(lambda: len(outbox) > 0, whom, stop, self.cfg.actor.deliver_s)
        if len(outbox) and not stop.is_set():
            self.logger.warning(
                "%d sent chunk(s) not acknowledged by a replay within %gs (actor.deliver_s): "
                "exiting; they stay in the outbox folder for the next process of actor %d",
                len(outbox),
                waited,
                self.actor_id,
            )

    def deliver_leftovers(self, stop: threading.Event) -> None:
        """Before its first own chunk, and until stopped: send what earlier processes of this
        actor id left unacknowledged (their outbox on disk: killed before the replay
        acknowledged it, e.g. right after a router restart) and wait for the replay to
        acknowledge it. First, because the replay follows one process of an actor id at a
        time: the earlier one's chunks must be in before this one's begin."""
        sink = self.sink
        if not sink.leftovers:
            return
        total = sum(len(left.outbox) for left in sink.leftovers)
        self.logger.info(
            "delivering %d unacknowledged chunk(s) left by %d earlier process(es) of actor %d",
            total,
            len(sink.leftovers),
            self.actor_id,
        )
        self.wait_for(
            lambda: bool(sink.leftovers),
            lambda: (
                f"the replay to acknowledge {sum(len(x.outbox) for x in sink.leftovers)} "
                "chunk(s) left by an earlier process of this actor"
            ),
            stop,
        )
        if not sink.leftovers:
            self.logger.info("delivered the %d chunk(s) earlier processes left", total)

    def wait_for(
        self,
        waiting: Callable[[], bool],
        whom: Callable[[], str],
        stop: threading.Event,
        timeout: float = math.inf,
    ) -> float:
        """Take limiter messages (acknowledgements, resends) while `waiting()`, until stopped
        or `timeout` s have passed; says `whom` it waits for every WAIT_REPORT_S. Returns the
        seconds waited."""
        started = report_at = time.monotonic()
        deadline = started + timeout
        while waiting() and time.monotonic() < deadline and not stop.wait(THROTTLE_SLEEP_S):
            self.take_limiter()
            self.presence.tick(self.stats)
            now = time.monotonic()
            if now - report_at >= WAIT_REPORT_S:
                report_at = now
                self.logger.warning("waiting %.0fs: %s", now - started, whom())
        return time.monotonic() - started

    def write_books(self) -> None:
        """What this process has sent, for the run's books (services/books.py); the sink
        calls it for every chunk, before publishing it."""
        if self.run_dir is not None:
            sink = self.sink
            write_actor_books(
                self.run_dir,
                self.actor_id,
                sink.incarnation,
                sink.chunks_sent,
                sink.transitions_sent,
            )

    def close(self) -> None:
        """Flush the partial chunk, send final stats, undeclare (before the session
        closes), close the view and the observation source."""
        try:
            if hasattr(self, "loop"):
                self.loop.flush(final=True)
                self.write_books()
                left = self.drain(self.cfg.actor.drain_s)
                if left:
                    self.logger.warning(
                        "%d sent chunk(s) not acknowledged as durable by the replay within %gs",
                        left,
                        self.cfg.actor.drain_s,
                    )
                self.presence.publish({**self.stats(), "stopped": 1})
                self.presence.log("final: ")
                time.sleep(CLOSE_LINGER_S)
        finally:
            for part in ("presence", "limiter", "weights", "sink"):
                if hasattr(self, part):
                    getattr(self, part).close()
            self.viz.close()
            self.source.close()


def check_config(cfg: Config, steps: int | None) -> None:
    """What load_config could not check: --id (set after it) and --steps."""
    check_value(ActorServiceConfig, "actor", "id", cfg.actor.id, "--id")
    sc.require(steps is None or steps >= 0, "--steps", f"must be >= 0, got {steps!r}")
