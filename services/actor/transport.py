"""The actor's Zenoh side of the role interfaces (common/interfaces.py).

- `ZenohSink` (a TransitionSink): each batch of transitions the loop flushes becomes one
  TransitionChunk on ``sg/<run>/transitions/<actor>``, stamped with the actor id, the
  chunk's sequence number (0, 1, 2, ... per actor process), the sequence number of its
  first transition and the weights version the actor acted with; each finished episode's
  switch decisions become an EpisodeMessage on ``sg/<run>/episodes/<actor>``. Both use
  BLOCK congestion control (nothing is dropped under load). Each chunk is kept in the
  outbox (services/actor/outbox.py; on disk under the run directory) before it is sent,
  until the replay acknowledges it as durable.
- The weights come through `ZenohWeightSource` (services/weights.py, shared with the
  evaluator).
- `ZenohLimiter` + `Pacer`: the replay's limiter state (``sg/<run>/replay/limiter``, newest
  only) and the decision whether the actor may take its next env step. Each message is a
  snapshot: the insert allowance, the live actors who share it, and per actor the
  transitions the replay has counted. This actor may step while its transitions beyond
  those counted (its partial chunk and chunks on the way) stay below its share
  (allowance / actors), so all actors together stay within the allowance (up to one
  step each, and a share taken twice by an actor that joins before the replay counts it).
  Its own unsent partial chunk counts against it: the actor flushes it when held (else
  a share smaller than a chunk would never be reached). No message for `stale_s` (no
  replay, or it went away): step freely (the data can then outrun the learner; nothing
  is lost).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import SwitchEpisode, TransitionBatch
from sguide.services.actor.outbox import Leftover, Outbox, OutboxFiles
from sguide.services.chunklog import outbox_folder
from sguide.services.service_common import wait_until

LIMITER_RING = 64  # newest limiter messages queued for the actor's next poll


class ZenohSink:
    """Publishes an actor's transition chunks and switch episodes."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        actor_id: int,
        outbox_chunks: int = 400,
        resend_after_s: float = 2.0,
        outbox_root: Path | None = None,
        on_sent: Callable[[], None] | None = None,
        source: str = "sim",
        fingerprint: str = "",
    ) -> None:
        """`outbox_root` (RunDir.outbox): keep the outbox on disk there too (None: in memory
        only). `on_sent` is called after a chunk is counted as sent, before it is published.
        `source` (messages.SOURCES) tags every chunk and episode: a sim's or a robot's;
        `fingerprint` stamps them with the actor's experience (common/experience.py)."""
        self.actor_id = int(actor_id)
        self.source, self.fingerprint = source, fingerprint
        self._chunks = bus.declare_publisher(session, keys.transitions(run_id, self.actor_id))
        self._episodes = bus.declare_publisher(session, keys.episodes(run_id, self.actor_id))
        self.incarnation = int.from_bytes(os.urandom(7), "little")  # this process's chunks
        files = None
        if outbox_root is not None:
            files = OutboxFiles(outbox_folder(outbox_root, self.actor_id, self.incarnation))
        self.outbox = Outbox(self.actor_id, self.incarnation, outbox_chunks, resend_after_s, files)
        # Earlier processes' unacknowledged chunks, delivered before this one's (service.py).
        self.leftovers: list[Leftover] = []
        self.on_sent = on_sent
        self.chunks_sent = 0  # also the next chunk's sequence number
        self.transitions_sent = 0  # also the next transition's sequence number
        self.episodes_sent = 0

    @property
    def subscribed(self) -> bool:
        """Whether anyone (the replay) subscribes to this actor's transitions now."""
        return bool(self._chunks.matching_status.matching)

    def wait_for_subscriber(
        self,
        timeout: float,
        stop: threading.Event | None = None,
        idle: Callable[[], None] | None = None,
    ) -> bool:
        """Wait up to `timeout` s for a subscriber of the transitions (calling `idle` now and
        then); True once there is one."""
        return wait_until(lambda: self.subscribed, timeout, stop, idle)

    def add_transitions(self, batch: TransitionBatch, version: int) -> None:
        chunk = m.TransitionChunk(
            actor=self.actor_id,
            seq=self.chunks_sent,
            first=self.transitions_sent,
            version=max(0, int(version)),
            batch=batch,
            incarnation=self.incarnation,
            source=self.source,
            fingerprint=self.fingerprint,
        )
        payload = m.encode(chunk)
        # Kept (on disk) and counted before it goes out: a kill after this loses nothing.
        self.outbox.add(chunk.seq, payload, time.monotonic())
        self.chunks_sent += 1
        self.transitions_sent += batch.size
        if self.on_sent is not None:
            self.on_sent()
        self._chunks.put(payload)

    def take_limiter(self, msg: m.LimiterMessage) -> int:
        """Forget what the replay holds durably; send again what it may have lost (the
        oldest leftover of an earlier process first; it is deleted once all acknowledged).
        Returns how many chunks were sent again."""
        now = time.monotonic()
        again = []
        if self.leftovers:
            again = self.leftovers[0].outbox.take(msg, now)
            if not self.leftovers[0].outbox:
                self.leftovers.pop(0).discard()
        again += self.outbox.take(msg, now)
        for payload in again:
            self._chunks.put(payload)
        return len(again)

    def add_switch_episode(self, episode: SwitchEpisode, version: int) -> None:
        msg = m.EpisodeMessage(
            actor=self.actor_id,
            seq=self.episodes_sent,
            version=max(0, int(version)),
            episode=episode,
            source=self.source,
            fingerprint=self.fingerprint,
        )
        self._episodes.put(m.encode(msg))
        self.episodes_sent += 1

    def close(self) -> None:
        self._chunks.undeclare()
        self._episodes.undeclare()
        self.outbox.close()


class SameBytesDecoder:
    """A decoder that keeps the last payload it decoded and its message: the actors of a load
    group (services/load_actor.py) each subscribe to the limiter on their own, and 16 of
    them decoding the same limiter messages (and, before `WeightFeed`, weights) under one
    interpreter lock made those decodes the most of the group's Python time and the tail of
    the weights' delay. An equal payload (bytes compared, ~10 us) is the same message; any
    other is decoded (under the lock: the others then find it); a bad one raises each time,
    so each receiver counts its own rejects. One per process and message kind."""

    def __init__(self, decoder: Callable[[bytes], Any]) -> None:
        self._decoder = decoder
        self._lock = threading.Lock()
        self._payload: bytes | None = None
        self._msg: Any = None

    def __call__(self, payload: bytes) -> Any:
        with self._lock:
            if payload != self._payload:
                self._msg = self._decoder(payload)  # a MessageError leaves the last one
                self._payload = payload
            return self._msg


DECODE_LIMITER = SameBytesDecoder(m.decode_limiter)


class Pacer:
    """Whether actor `actor_id` may step now, from the newest limiter message (pure: no bus)."""

    def __init__(self, actor_id: int, stale_s: float) -> None:
        self.actor_id = str(actor_id)
        self.stale_s = float(stale_s)
        self.latest: m.LimiterMessage | None = None
        self.share = 0.0  # this actor's part of the allowance in the newest message
        self._received = -float("inf")  # monotonic time of the newest message

    def update(self, msg: m.LimiterMessage, now: float) -> None:
        """Take a newer limiter message."""
        self.latest = msg
        self.share = msg.allowance / max(1, msg.actors)
        self._received = now

    def fresh(self, now: float) -> bool:
        """A limiter message arrived within `stale_s`."""
        return now - self._received <= self.stale_s

    def uncounted(self, produced: int, sent: int) -> int:
        """This actor's transitions the replay had not counted at the newest message, of
        `produced` so far (`sent` of them published)."""
        counted = self.latest.counted.get(self.actor_id, 0) if self.latest is not None else 0
        if counted > sent:  # a count from an earlier run of this actor id (it restarted)
            counted = 0
        return produced - counted

    def may_step(self, produced: int, sent: int, now: float) -> bool:
        """True unless the limiter is fresh and this actor's uncounted transitions have
        reached its share."""
        return not self.fresh(now) or self.uncounted(produced, sent) < self.share


def limiter_feed(session: zenoh.Session, run_id: str) -> bus.SharedLatest:
    """One subscription to the run's limiter for all the ZenohLimiters of a process."""
    return bus.SharedLatest(session, keys.replay_limiter(run_id), LIMITER_RING)


class ZenohLimiter:
    """The newest valid LimiterMessage of the run's replay (`poll` never blocks)."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        logger: logging.Logger | None = None,
        shared: bus.SharedLatest | None = None,
    ) -> None:
        """`shared`: a load group's one subscription to the limiter (`limiter_feed`)."""
        self.rejects = m.Rejects("limiter", logger=logger)
        self.received = 0
        if shared is not None:
            self._inbox = shared.inbox()
        else:
            self._inbox = bus.Inbox.subscribe(
                session, keys.replay_limiter(run_id), capacity=LIMITER_RING, latest_only=True
            )

    def poll(self, wait_s: float = 0.0) -> m.LimiterMessage | None:
        """The newest message queued since the last poll (None if nothing new and valid);
        with `wait_s`, waits that long for one when none is queued (without polling)."""
        newest = None
        if wait_s > 0 and (first := self._inbox.recv(wait_s)) is not None:
            newest = self.rejects.decode(DECODE_LIMITER, first.payload, sender=first.key)
        for _key, msg in self._inbox.drain_decoded(DECODE_LIMITER, self.rejects):
            newest = msg
        if newest is None:
            return None
        self.received += 1
        return newest

    def close(self) -> None:
        self._inbox.close()


def other_runs(session: zenoh.Session, run_id: str, timeout: float = 1.0) -> list[str]:
    """Run ids of the replays alive on this router mesh other than `run_id` (the run id is
    the second chunk of a replay's liveliness key, ``sg/<run>/alive/replay/<id>``)."""
    found = bus.alive_keys(session, f"{keys.PREFIX}/*/alive/replay/*", timeout)
    return sorted({key.split("/")[1] for key in found} - {run_id})
