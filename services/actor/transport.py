"""The actor's Zenoh side of the role interfaces (common/interfaces.py).

- `ZenohSink` (a TransitionSink): each batch of transitions the loop flushes becomes one
  TransitionChunk on ``sg/<run>/transitions/<actor>``, stamped with the actor id, the
  chunk's sequence number (0, 1, 2, ... per actor process), the sequence number of its
  first transition and the weights version the actor acted with; each finished episode's
  switch decisions become an EpisodeMessage on ``sg/<run>/episodes/<actor>``. Both use
  BLOCK congestion control (nothing is dropped under load).
- `ZenohWeightSource` (a WeightSource): an advanced subscriber with history on
  ``sg/<run>/weights`` (a late joiner gets the learner's latest weights at once). A
  background thread decodes and checks each message against the policy's weight names
  and shapes and keeps the newest in a locked slot; `poll` only reads that slot, so it
  never blocks and the loop swaps new weights in between steps.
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

import zenoh

from sguide.common.interfaces import Weights
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import SwitchEpisode, TransitionBatch
from sguide.services.actor.outbox import Outbox


class ZenohSink:
    """Publishes an actor's transition chunks and switch episodes."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        actor_id: int,
        outbox_chunks: int = 400,
        resend_after_s: float = 2.0,
    ) -> None:
        self.actor_id = int(actor_id)
        self._chunks = bus.declare_publisher(session, keys.transitions(run_id, self.actor_id))
        self._episodes = bus.declare_publisher(session, keys.episodes(run_id, self.actor_id))
        self.incarnation = int.from_bytes(os.urandom(7), "little")  # this process's chunks
        self.outbox = Outbox(self.actor_id, self.incarnation, outbox_chunks, resend_after_s)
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
        return _wait(lambda: self.subscribed, timeout, stop, idle)

    def add_transitions(self, batch: TransitionBatch, version: int) -> None:
        chunk = m.TransitionChunk(
            actor=self.actor_id,
            seq=self.chunks_sent,
            first=self.transitions_sent,
            version=max(0, int(version)),
            batch=batch,
            incarnation=self.incarnation,
        )
        payload = m.encode(chunk)
        self._chunks.put(payload)
        self.outbox.add(chunk.seq, payload, time.monotonic())
        self.chunks_sent += 1
        self.transitions_sent += batch.size

    def take_limiter(self, msg: m.LimiterMessage) -> int:
        """Forget what the replay holds durably; send again what it may have lost.
        Returns how many chunks were sent again."""
        again = self.outbox.take(msg, time.monotonic())
        for payload in again:
            self._chunks.put(payload)
        return len(again)

    def add_switch_episode(self, episode: SwitchEpisode, version: int) -> None:
        msg = m.EpisodeMessage(
            actor=self.actor_id,
            seq=self.episodes_sent,
            version=max(0, int(version)),
            episode=episode,
        )
        self._episodes.put(m.encode(msg))
        self.episodes_sent += 1

    def close(self) -> None:
        self._chunks.undeclare()
        self._episodes.undeclare()


class ZenohWeightSource:
    """The newest valid weights from the learner, for `poll` (never blocks)."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        shapes: dict[str, tuple[int, ...]],
        logger: logging.Logger | None = None,
    ) -> None:
        self.shapes = shapes
        self.rejects = m.Rejects("weights", logger=logger)
        self.received = 0  # messages that brought a newer version
        self._lock = threading.Lock()
        self._version = -1
        self._generation = -1
        self._renewed = False  # weights of a newer learner generation not yet polled
        self._weights: Weights = {}
        self._inbox = bus.Inbox.latest(session, keys.weights(run_id))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="weights", daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            item = self._inbox.recv(0.05)
            if item is None:
                continue
            msg = self.rejects.decode(m.decode_weights, item.payload, sender=item.key)
            if msg is None:
                continue
            try:
                m.check_weights(msg.weights, self.shapes)
            except m.MessageError as e:  # another run's or another network's weights
                self.rejects.reject(e, item.key)
                continue
            self.take(msg)

    def take(self, msg: m.WeightsMessage) -> bool:
        """Keep `msg` (checked already) if it is newer: a newer learner generation, or a
        higher version of the same one. True if kept."""
        with self._lock:
            if (msg.generation, msg.version) <= (self._generation, self._version):
                return False
            if msg.generation > self._generation and self._version >= 0:
                self._renewed = True  # a restarted learner: take it whatever its step
            self._generation = msg.generation
            self._version, self._weights = msg.version, msg.weights
            self.received += 1
            return True

    @property
    def version(self) -> int:
        with self._lock:
            return self._version

    def offer(self, version: int, weights: Weights) -> None:
        """Use `weights` unless something newer has arrived (the actor's local start weights)."""
        with self._lock:
            if version > self._version:
                self._version, self._weights = version, weights

    def wait(
        self,
        timeout: float,
        stop: threading.Event | None = None,
        idle: Callable[[], None] | None = None,
    ) -> bool:
        """Wait up to `timeout` s for the first weights (calling `idle` now and then); True
        once there are some."""
        return _wait(lambda: self.version >= 0, timeout, stop, idle)

    def poll(self, have: int) -> tuple[int, Weights] | None:
        """The newest weights if their version is above `have`, or if a restarted learner
        (a newer generation) sent them — its versions may be below what the actor had."""
        with self._lock:
            if self._version > have or self._renewed:
                self._renewed = False
                return self._version, self._weights
        return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._inbox.close()


def _wait(
    done: Callable[[], bool],
    timeout: float,
    stop: threading.Event | None,
    idle: Callable[[], None] | None,
) -> bool:
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
            return False
        if idle is not None:
            idle()
        time.sleep(0.02)
    return True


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


class ZenohLimiter:
    """The newest valid LimiterMessage of the run's replay (`poll` never blocks)."""

    def __init__(
        self, session: zenoh.Session, run_id: str, logger: logging.Logger | None = None
    ) -> None:
        self.rejects = m.Rejects("limiter", logger=logger)
        self.received = 0
        self._inbox = bus.Inbox.subscribe(
            session, keys.replay_limiter(run_id), capacity=64, latest_only=True
        )

    def poll(self) -> m.LimiterMessage | None:
        """The newest message queued since the last poll (None if nothing new and valid)."""
        newest = None
        for _key, msg in self._inbox.drain_decoded(m.decode_limiter, self.rejects):
            newest = msg
        if newest is None:
            return None
        self.received += 1
        return newest

    def close(self) -> None:
        self._inbox.close()
