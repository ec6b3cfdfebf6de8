"""`sguide replay`: the prioritized replay table (services/replay/table.py) as a Zenoh service.

- Transition chunks from any number of actors arrive on ``sg/<run>/transitions/*``. Each is
  decoded and validated (common.messages); a bad one, or one whose ``actor`` field is not
  the actor id in its key, is dropped, counted in `Rejects` and logged with its sender,
  never fatal. Per actor, chunk sequence numbers are tracked (`SeqTracker`): gaps (chunks
  never seen) and duplicates (not inserted twice) are counted and published. A chunk with
  seq 0 from an actor already seen means that actor restarted: its tracking starts over.
  A chunk made with other experience (its fingerprint differs from this replay's config's,
  common/experience.py) is refused before anything of it is counted or stored
  (``refused_experience``; one log line per actor and fingerprint names the fields that
  differ, from the values the actor announces in its stats). A chunk from before
  per-transition discounts (chunk logs, outboxes of an earlier version) reads with this
  config's gamma^n, 0 where terminal.
  Inserted transitions are also counted per the chunk's source (sim or robot: stats
  ``source.<source>.transitions``, kept in the checkpoint).
- Sample requests arrive on the queryable ``sg/<run>/replay/sample`` (one SampleRequest →
  one SampleReply; a learner keeps several in flight). A request asks for ``batches``
  batches; the reply carries as many as the limiter allows now (at least one, else a
  refusal), each sampled and counted as a request of one batch would be.
- Priority updates arrive on ``sg/<run>/replay/priorities``, each holding those of one or
  more learner updates; each update's part is applied to the table as its own call (as if
  sent alone). The table's key check skips entries for slots overwritten since they were
  sampled (counted as stale_priorities).
- The rate limiter (`RateLimiter`, after Reverb's SampleToInsertRatio) counts in *updates*:
  a request of b transitions is b / ddpg.batch_size updates. With R =
  replay_service.samples_per_insert (default 1.0: one update of batch 32 per inserted
  transition = per env step, as in the paper), a request is served only if
  ``inserted >= replay.min_size`` and ``sampled + request <= R*(inserted - min_size) +
  error_buffer``; otherwise it gets an explicit reply (status ``not_ready`` before
  min_size, else ``rate_limited``) and the learner retries after a short pause.
- The other side of the ratio (Reverb blocks the inserter): inserts are never refused
  (nothing is lost); instead, every replay_service.limiter_every_s, a LimiterMessage on
  ``sg/<run>/replay/limiter`` (DROP) gives the insert allowance
  ``min_size + (sampled + error_buffer)/R - inserted``, the live actors (liveliness) who
  share it and each actor's counted transitions; throttled actors pace their steps by
  it (services/actor/transport.py `Pacer`), so ``R*(inserted - min_size) - sampled``
  stays within the error buffer. An unthrottled actor (throttle off, or no limiter heard
  for actor.limiter_stale_s) lets the data outrun the learner: the excess shows as
  ``data_outrun`` (beyond the error buffer) and ``learner_behind``.
- The table, counters, limiter and per-actor sequence state are checkpointed atomically
  (safetensors, temp file + rename) every checkpoint_every_s and on shutdown into
  ``<run dir>/replay/checkpoint.safetensors``, and restored on restart (unless --no-resume).
- The Rerun view (common.viz, sink from viz.*; default a file
  ``<run dir>/viz/replay-0.rrd``): size, insert and sample rates, samples per insert,
  learner_behind and refusals, with every stats message.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import zenoh

from sguide.common.atomic import write_or_keep
from sguide.common.config import Config, ConfigError, ReplayConfig
from sguide.common.experience import Experience
from sguide.common.rundir import RunDir
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import SampledBatch, TransitionBatch
from sguide.common.viz import Viz
from sguide.services import service_common as sc
from sguide.services.chunklog import ChunkLog, log_files, read_records
from sguide.services.replay.checkpoint import (
    ReplayBooks,
    ReplayCheckpointError,
    load_replay,
    save_replay,
)
from sguide.services.replay.latency import FirstSampleClock
from sguide.services.replay.limiter import RateLimiter, SeqTracker
from sguide.services.replay.table import make_table

PROG = "sguide replay"
RATE_LIMITED = "rate_limited"  # the reply to a request beyond the limiter's budget
MAX_ACTOR_STATS = 100  # actors with their own per-actor stats entries
# How long the loop waits for a query when nothing came: briefly while work is coming (a
# learner's next request is a millisecond away), longer once idle a while (polled every 2 ms,
# an idle replay took 8 % of a core; a query or chunk then waits at most IDLE_WAIT_S more).
QUICK_WAIT_S = 0.002
IDLE_WAIT_S = 0.02
IDLE_AFTER_S = 0.1
LOG_FIELDS = (
    "size",
    "inserted",
    "insert_per_s",
    "sample_per_s",
    "samples_per_insert",
    "rate_limited",
    "learner_behind",
    "rejected",
    "gaps",
    "duplicates",
    "actors",
)
VIZ_FIELDS = (
    "size",
    "insert_per_s",
    "sample_per_s",
    "samples_per_insert",
    "learner_behind",
    "data_outrun",
    "rate_limited",
    "not_ready",
    "rejected",
    "gaps",
)


@dataclass
class Counters:
    sampled_transitions: int = 0
    sample_requests: int = 0
    rate_limited: int = 0
    not_ready: int = 0
    priority_updates: int = 0
    checkpoints: int = 0
    checkpoint_failures: int = 0  # writes that failed (a full disk): logged, not fatal
    # Transitions inserted per chunk source (messages.SOURCES): a sim's or a robot's.
    source_transitions: dict[str, int] = field(default_factory=dict)


def warm_table_kernels(cfg: ReplayConfig, obs_dim: int) -> None:
    """Call each numba kernel of a `cfg.kind` table once, on a small throwaway table. The
    first call compiles it (or loads numba's cache): ~30 s under load on a fresh checkout.
    Here, before connecting, a stop still ends the process at once; in the serving loop
    the compile would hold a stop that long."""
    table = make_table(replace(cfg, capacity=64, resort_every=1), obs_dim)
    n, obs = 8, np.zeros((8, obs_dim), np.float32)
    zeros = np.zeros(n, np.float32)
    table.insert(
        TransitionBatch(
            obs, np.zeros((n, 2), np.float32), zeros, obs, zeros, zeros, np.zeros(n, np.int8)
        )
    )
    drawn = table.sample(4, np.random.default_rng(0))
    table.update_priorities(drawn.indices, drawn.keys, np.full(4, 2.0))


class ReplayService:
    """The table, the limiter and the bus endpoints; `run` until the stop event is set."""

    def __init__(self, cfg: Config, run_dir: Path, resume: bool, logger: logging.Logger) -> None:
        """Build the table and restore its checkpoint (before connecting: a bad config or
        checkpoint is reported at once)."""
        from sguide.common.sim import layout_for  # the observation size of the configured world

        self.cfg, self.run_dir, self.logger = cfg, run_dir, logger
        layout = layout_for(cfg.sim, cfg.sim.world)
        self.obs_dim = layout.dim
        self.batch_size = cfg.ddpg.batch_size
        self.table = make_table(cfg.replay, self.obs_dim, layout.kind)
        self.first_samples = FirstSampleClock(cfg.replay.capacity)
        warm_table_kernels(cfg.replay, self.obs_dim)
        rs = cfg.replay_service
        self.limiter = RateLimiter(rs.samples_per_insert, cfg.replay.min_size, rs.error_buffer)
        self.seqs = SeqTracker()
        self.counters = Counters()
        self.rng = np.random.default_rng(cfg.train.seed + 1)
        self.rejects = m.Rejects("rejects", logger=logger)
        self.experience = Experience.of(cfg)
        self.gate = sc.ExperienceGate(self.experience, "chunk(s)", logger)
        self.announced: sc.Announcements | None = None  # the actors' experience (connect)
        self.path = RunDir(run_dir).replay_checkpoint
        # Random per process: actors that see a new epoch send their unacknowledged chunks again.
        self.epoch = int.from_bytes(os.urandom(7), "little")
        self.log_generation = 0
        if not resume:  # a fresh table: the old log belongs to the data thrown away
            for _g, old in log_files(self.path.parent):
                old.unlink()
        if resume and self.path.exists():
            self.restore()
        self.replay_log()
        self.insert_rate, self.sample_rate = sc.RateMeter(), sc.RateMeter()
        self.limiter_sent = 0
        self.viz = Viz.open(cfg.viz, cfg.bus.run_id, "replay", 0, run_dir)
        self.viz_tick = 0

    def connect(self, session: zenoh.Session, stop: threading.Event | None = None) -> None:
        """Declare the subscribers, the queryable and the limiter publisher on `session`."""
        run, rs = self.cfg.bus.run_id, self.cfg.replay_service
        self.chunks = bus.Inbox.subscribe(session, keys.transitions(run), capacity=rs.inbox)
        self.priorities = bus.Inbox.subscribe(session, keys.replay_priorities(run), capacity=1024)
        self.queries = bus.QueryInbox(session, keys.replay_sample(run), capacity=256)
        self.limiter_pub = bus.declare_publisher(
            session, keys.replay_limiter(run), block=False, express=True
        )
        self.actors_alive = bus.AliveWatch(session, keys.alive(run, "actor"))
        self.announced = sc.Announcements(session, run, "actor")
        self.presence = sc.Presence(
            session,
            run,
            sc.PresenceConfig(
                "replay", "0", rs.stats_every_s, rs.log_every_s, LOG_FIELDS, self.experience
            ),
            self.logger,
        )

    # ------------------------------------------------------------------ handling
    def take_chunk(self, item: bus.Received) -> None:
        self.insert_chunk(item.payload, item.key)

    def insert_chunk(self, payload: bytes, key: str | None) -> bool:
        """Decode, check and insert one chunk (`key` None: re-inserted from the chunk log);
        a new one goes into the log. True if it was inserted."""
        sender = key or "chunk log"
        chunk = self.rejects.decode(
            m.decode_transition_chunk,
            payload,
            sender=sender,
            obs_dim=self.obs_dim,
            old_discount=self.cfg.ddpg.bootstrap_gamma,
        )
        if chunk is None:
            return False
        if key is not None and str(chunk.actor) != keys.last_chunk(key):
            self.rejects.add(
                "actor", key, f"chunk of actor {chunk.actor} on the key of another actor"
            )
            return False
        theirs = self.announced.values(chunk.fingerprint) if self.announced else None
        if not self.gate.admit(chunk.fingerprint, f"actor {chunk.actor} ({sender})", theirs):
            return False
        if not self.seqs.accept(chunk.actor, chunk.seq, chunk.incarnation):
            return False
        try:
            self.table.insert(chunk.batch, chunk.priorities)
        except ValueError as e:  # validated already; a table-side refusal is still not fatal
            self.rejects.add("insert", sender, str(e))
            return False
        n = chunk.batch.size
        self.first_samples.inserted(self.table.store.next_key, n, time.monotonic())
        self.seqs.inserted(chunk.actor, n, chunk.first + n)
        self.limiter.inserted += n
        by_source = self.counters.source_transitions
        by_source[chunk.source] = by_source.get(chunk.source, 0) + n
        if key is not None:
            self.log.append(bytes(payload))
        return True

    def replay_log(self) -> None:
        """Re-insert what the chunk log holds beyond the checkpoint, then keep logging."""
        files = log_files(self.path.parent, self.log_generation)
        replayed = 0
        for _g, path in files:
            for record in read_records(path):
                replayed += self.insert_chunk(record, None)
        generation = max([self.log_generation] + [g for g, _ in files])
        self.log = ChunkLog(self.path.parent, generation)
        self.seqs.mark_durable()
        if replayed:
            self.logger.info(
                "re-inserted %d chunk(s) from the chunk log (what arrived after the checkpoint)",
                replayed,
            )

    def take_priorities(self, item: bus.Received) -> None:
        upd = self.rejects.decode(m.decode_priority_update, item.payload, sender=item.key)
        if upd is None:
            return
        # One table call per learner update, as when each came alone (the rank table
        # re-sorts every resort_every calls).
        for indices, keys_, priorities in m.split_priority_update(upd):
            try:
                self.table.update_priorities(indices, keys_, priorities)
            except ValueError as e:  # e.g. indices beyond the capacity: not fatal
                self.rejects.add("priorities", item.key, str(e))
                return
            self.counters.priority_updates += 1

    def answer(self, q: zenoh.Query) -> None:
        try:
            req = self.rejects.decode(
                m.decode_sample_request, bus.query_payload(q), sender="sample query"
            )
            if req is None:
                q.reply_err(b"bad sample request")
                return
            c, lim = self.counters, self.limiter
            c.sample_requests += 1
            updates = req.batch_size / self.batch_size  # per batch
            if not lim.ready() or len(self.table) == 0:
                c.not_ready += 1
                reply = m.SampleReply(status="not_ready", table_size=len(self.table))
            elif (n := lim.batches_allowed(updates, req.batches)) == 0:
                c.rate_limited += 1
                reply = m.SampleReply(status=RATE_LIMITED, table_size=len(self.table))
            else:
                batches = [self.sample(req.batch_size, updates) for _ in range(n)]
                reply = m.SampleReply(status="ok", table_size=len(self.table), batches=batches)
            reply.fingerprint = self.experience.fingerprint
            q.reply(q.key_expr, m.encode(reply))
        finally:
            q.drop()

    def sample(self, batch_size: int, updates: float) -> SampledBatch:
        """One batch of `batch_size` transitions, counted as `updates` by the limiter."""
        batch = self.table.sample(batch_size, self.rng)
        self.first_samples.sampled_keys(batch.keys, time.monotonic())
        self.limiter.sampled += updates
        self.counters.sampled_transitions += batch_size
        return batch

    def publish_limiter(self) -> None:
        alive = {keys.last_chunk(k) for k in self.actors_alive.update()}
        limit = m.DEFAULT_LIMITS.max_entries
        msg = self.limiter.message(self.limiter_sent, len(alive), self.seqs.counted(alive, limit))
        msg.epoch, msg.durable = self.epoch, self.seqs.durable_map(alive, limit)
        self.limiter_pub.put(m.encode(msg))
        self.limiter_sent += 1

    # ------------------------------------------------------------------ stats
    def stats_and_view(self) -> dict[str, float]:
        """The stats (for Presence), also logged to the Rerun view."""
        values = self.stats()
        if self.viz.enabled:
            self.viz.replay_stats({k: values[k] for k in VIZ_FIELDS}, self.viz_tick)
            self.viz_tick += 1
        return values

    def stats(self) -> dict[str, float]:
        lim, c = self.limiter, self.counters
        actors = self.seqs.actors
        values = {
            "size": len(self.table),
            "inserted": lim.inserted,
            "sampled": c.sampled_transitions,
            "sampled_updates": lim.sampled,
            "insert_per_s": self.insert_rate(lim.inserted),
            "sample_per_s": self.sample_rate(c.sampled_transitions),
            "rejected": self.rejects.total,
            "refused_experience": self.gate.refused,
            "rate_limited": c.rate_limited,
            "not_ready": c.not_ready,
            "sample_requests": c.sample_requests,
            "samples_per_insert": lim.sampled / lim.inserted if lim.inserted else 0.0,
            "samples_per_insert_target": lim.ratio,
            "error_buffer": lim.error_buffer,
            "min_size": lim.min_size,
            "sample_budget": lim.budget(),
            "learner_behind": lim.behind(),
            "insert_allowance": lim.insert_allowance(),
            "limiter_sent": self.limiter_sent,
            "data_outrun": max(0.0, lim.behind() - lim.error_buffer),
            "priority_updates": c.priority_updates,
            "stale_priorities": getattr(self.table, "stale_updates", 0),
            "actors": len(actors),
            "chunks": sum(s.chunks for s in actors.values()),
            "gaps": sum(s.gaps for s in actors.values()),
            "duplicates": sum(s.duplicates for s in actors.values()),
            "actor_restarts": sum(s.restarts for s in actors.values()),
            "checkpoints": c.checkpoints,
            "checkpoint_failures": c.checkpoint_failures,
        }
        values.update(self.first_samples.percentiles_ms(time.monotonic()))
        values.update({f"rejected.{reason}": n for reason, n in self.rejects.counts().items()})
        values.update({f"source.{s}.transitions": n for s, n in c.source_transitions.items()})
        for a in sorted(actors)[:MAX_ACTOR_STATS]:
            s = actors[a]
            values.update(
                {
                    f"actor.{a}.chunks": s.chunks,
                    f"actor.{a}.transitions": s.transitions,
                    f"actor.{a}.gaps": s.gaps,
                    f"actor.{a}.duplicates": s.duplicates,
                }
            )
        return values

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self) -> bool:
        """The table and its books; the chunk log starts a new generation first, so the
        checkpoint holds everything of the older ones, which are then deleted. A write that
        fails (a full disk) is logged and changes nothing: the previous checkpoint and the
        log files from its generation on still hold everything. True if written."""
        generation = self.log.rotate()
        books = ReplayBooks(
            log_generation=generation,
            inserted=self.limiter.inserted,
            sampled=self.limiter.sampled,
            seqs=self.seqs.state(),
            rng=self.rng.bit_generator.state,
            counters={**asdict(self.counters), "checkpoints": self.counters.checkpoints + 1},
            replay_config=asdict(self.cfg.replay),
            experience=self.experience,
        )
        what = f"the replay checkpoint {self.path}"
        if not write_or_keep(lambda: save_replay(self.path, self.table, books), what, self.logger):
            self.counters.checkpoint_failures += 1
            return False
        self.counters.checkpoints += 1
        self.seqs.mark_durable()
        self.log.drop_before(generation)
        return True

    def restore(self) -> None:
        try:
            books = load_replay(self.path, self.table, self.cfg)
            self.seqs.load_state(books.seqs)
            if books.rng is not None:
                self.rng.bit_generator.state = books.rng
            self.counters = Counters(**books.counters)
        except (ReplayCheckpointError, TypeError, ValueError, KeyError) as e:
            raise ConfigError(
                f"cannot restore the replay checkpoint {self.path} ({e}); "
                "fix it, move it away or start with --no-resume"
            ) from None
        self.limiter.inserted, self.limiter.sampled = books.inserted, books.sampled
        self.log_generation = books.log_generation
        self.logger.info(
            "restored %s: %d transitions, %d inserted, %d actors",
            self.path,
            len(self.table),
            self.limiter.inserted,
            len(self.seqs.actors),
        )

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        every = self.cfg.replay_service.checkpoint_every_s
        limiter_every = self.cfg.replay_service.limiter_every_s
        next_checkpoint = time.monotonic() + every if every > 0 else float("inf")
        next_limiter = time.monotonic()
        sync_every = self.cfg.replay_service.log_sync_s
        next_sync = time.monotonic() + sync_every
        self.logger.info(
            "serving %s (table %s, capacity %d, min_size %d, R %g, error buffer %g)",
            keys.replay_sample(self.cfg.bus.run_id),
            self.cfg.replay.kind,
            self.cfg.replay.capacity,
            self.limiter.min_size,
            self.limiter.ratio,
            self.limiter.error_buffer,
        )
        last_busy = time.monotonic()
        while not stop.is_set():
            busy = False
            self.announced.update()  # before the chunks: a first chunk finds its announcement
            for item in self.chunks.drain(64):
                self.take_chunk(item)
                busy = True
            for item in self.priorities.drain(256):
                self.take_priorities(item)
                busy = True
            idle = time.monotonic() - last_busy >= IDLE_AFTER_S
            for _ in range(64):
                q = self.queries.recv(0 if busy else IDLE_WAIT_S if idle else QUICK_WAIT_S)
                if q is None:
                    break
                self.answer(q)
                busy = True
            if busy:
                last_busy = time.monotonic()
            if time.monotonic() >= next_sync:
                if self.log.sync():  # what arrived is durable now: tell the actors
                    self.seqs.mark_durable()
                next_sync = time.monotonic() + sync_every
            if time.monotonic() >= next_limiter:
                self.publish_limiter()
                next_limiter = time.monotonic() + limiter_every
            self.presence.tick(self.stats_and_view)
            if time.monotonic() >= next_checkpoint:
                self.checkpoint()
                next_checkpoint = time.monotonic() + every

    def close(self) -> None:
        """Checkpoint, then undeclare everything (before the session closes); close the view."""
        try:
            if not hasattr(self, "presence"):  # connect failed part-way: nothing was served
                return
            self.presence.publish(self.stats_and_view())
            self.presence.log("final: ")
            self.queries.close()
            self.chunks.close()
            self.priorities.close()
            self.limiter_pub.undeclare()
            self.actors_alive.close()
            self.announced.close()
            self.presence.close()
            if self.checkpoint():
                self.logger.info("checkpoint written to %s", self.path)
        finally:
            self.log.close()
            self.viz.close()


def build_parser() -> argparse.ArgumentParser:
    p = sc.parser(
        PROG,
        "Run the prioritized replay service: transition chunks in, sampled batches out "
        "(rate-limited), priority updates in; checkpoints under <run dir>/replay.",
    )
    p.add_argument(
        "--resume",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="restore <run dir>/replay/checkpoint.safetensors if it exists (default: yes)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def body() -> int:
        cfg, run_dir = sc.load_service_config(args)  # every value checked by its config field
        logger = sc.setup_logging("replay")
        service = sc.construct(lambda: ReplayService(cfg, run_dir, args.resume, logger))
        return sc.serve(cfg, service, logger)

    return sc.run_guarded(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
