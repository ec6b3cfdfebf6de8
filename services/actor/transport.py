"""The actor's Zenoh side of the role interfaces (common/interfaces.py).

- `ZenohSink` (a TransitionSink): each batch of transitions the loop flushes becomes one
  TransitionChunk on ``sg/<run>/transitions/<actor>``, stamped with the actor id, the
  chunk's sequence number (0, 1, 2, ... per actor process), the sequence number of its
  first transition and the weights version the actor acted with; each finished episode's
  switch decisions become an EpisodeMessage on ``sg/<run>/episodes/<actor>``. Both use
  BLOCK congestion control (nothing is dropped under load). Each chunk is kept in the
  outbox (services/actor/outbox.py; on disk under the run directory) before it is sent,
  until the replay acknowledges it as durable.
- `ZenohWeightSource` (a WeightSource), fed by a `WeightFeed`: an advanced subscriber with
  history on ``sg/<run>/weights`` (a late joiner gets the learner's latest weights at
  once) whose background thread decodes and checks each message against the policy's
  weight names and shapes (one feed per actor process, or one for a whole load group);
  the source keeps the newest in a locked slot; `poll` only reads that slot, so it never
  blocks and the loop swaps new weights in between steps. Weights of other experience
  (their fingerprint differs from this process's config's, common/experience.py) are
  refused like malformed ones (``weights_rejected``), the log naming the fields that differ.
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

from sguide.common.experience import Experience, differences
from sguide.common.interfaces import Weights
from sguide.common.policy import AVERAGED_MODULES, split_average
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import SwitchEpisode, TransitionBatch
from sguide.services.actor.outbox import Leftover, Outbox, OutboxFiles, outbox_folder
from sguide.services.service_common import RecentDelays

DELAY_WINDOW_S = 10.0  # seconds of weight arrivals the actor's delay percentiles cover
WEIGHTS_RING = 16  # newest weight messages queued for the decoding thread (~180 KB each)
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
        return _wait(lambda: self.subscribed, timeout, stop, idle)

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
    group (services/actor/load.py) each subscribe to the limiter on their own, and 16 of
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


class WeightFeed:
    """One subscription to a run's weights (``sg/<run>/weights``, an advanced subscriber with
    history: a late joiner gets the learner's latest at once) and one thread that decodes
    each message and checks it against the policy's weight names and shapes, for every
    `ZenohWeightSource` of the process that listens to it. An actor process has its own; a
    load group (services/actor/load.py) shares one among its K actors, so the router sends
    the process one copy of each broadcast, not K, and it is decoded and checked once. A bad
    message is counted by every listener (each actor's `weights_rejected`), and so are weights
    of other experience than `experience` (None: any)."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        shapes: dict[str, tuple[int, ...]],
        experience: Experience | None = None,
    ) -> None:
        self.shapes, self.experience = shapes, experience
        self._lock = threading.Lock()
        self._listeners: list[ZenohWeightSource] = []
        self._newest: m.WeightsMessage | None = None  # for listeners that join later
        # The thread drains it at once; the room is for bursts (the fuzz bench sends them).
        self._inbox = bus.Inbox.latest(session, keys.weights(run_id), capacity=WEIGHTS_RING)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="weights", daemon=True)
        self._thread.start()

    def listen(self, source: ZenohWeightSource) -> None:
        with self._lock:
            self._listeners.append(source)
            newest = self._newest
        if newest is not None:
            source.arrive(newest)

    def unlisten(self, source: ZenohWeightSource) -> None:
        with self._lock:
            if source in self._listeners:
                self._listeners.remove(source)

    def _receive(self) -> None:
        while not self._stop.is_set():
            item = self._inbox.recv(0.05)
            if item is None:
                continue
            try:
                msg = self.checked(item.payload)
            except m.MessageError as e:  # malformed, or another run's / network's weights
                with self._lock:
                    listeners = list(self._listeners)
                for source in listeners:
                    source.rejects.reject(e, item.key)
                continue
            with self._lock:
                self._newest = msg
                listeners = list(self._listeners)
            for source in listeners:
                source.arrive(msg)

    def checked(self, payload: bytes) -> m.WeightsMessage:
        """The decoded message, its weights checked (MessageError if anything is wrong)."""
        msg = m.decode_weights(payload)
        mine = self.experience
        if msg.fingerprint and mine is not None and msg.fingerprint != mine.fingerprint:
            named = "; ".join(differences(mine.values, msg.experience)) or "not sent"
            raise m.MessageError(
                "experience",
                f"weights v{msg.version} made with other experience (fingerprint "
                f"{msg.fingerprint}, mine {mine.fingerprint}): refused; fields that differ: "
                f"{named}",
            )
        # The online weights exactly; the learner's average (ddpg.policy_average), if it
        # sends one, of the perception and actor among them. Either way: an actor trained
        # with or without averaging can join any run.
        online, averaged = split_average(msg.weights)
        m.check_weights(online, self.shapes)
        if averaged:
            m.check_weights(averaged, {k: v for k, v in self.shapes.items() if k in averaged})
            if set(averaged) != {k for k in online if k.split(".")[0] in AVERAGED_MODULES}:
                raise m.MessageError("weights", "the averaged tensors are incomplete")
        return msg

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._inbox.close()


class ZenohWeightSource:
    """The newest valid weights from the learner, for `poll` (never blocks). It listens to
    `feed` (a load group's shared one) or, without one, to a feed of its own."""

    def __init__(
        self,
        session: zenoh.Session,
        run_id: str,
        shapes: dict[str, tuple[int, ...]],
        logger: logging.Logger | None = None,
        feed: WeightFeed | None = None,
        experience: Experience | None = None,
    ) -> None:
        """Weights of `shapes` and of `experience` (None: any) from `feed`, or from a feed
        of its own."""
        self.shapes = shapes
        self.rejects = m.Rejects("weights", logger=logger)
        self.received = 0  # messages that brought a newer version
        # From the learner's send (its wall clock) to arrival, of recent new versions.
        self.delays = RecentDelays(DELAY_WINDOW_S)
        self._lock = threading.Lock()
        self._version = -1
        self._generation = -1
        self._renewed = False  # weights of a newer learner generation not yet polled
        self._weights: Weights = {}
        if feed is not None and (feed.shapes != shapes or feed.experience != experience):
            raise ValueError("a shared weight feed must check the same weight shapes")
        self._own_feed = feed is None
        self._feed = feed if feed is not None else WeightFeed(session, run_id, shapes, experience)
        self._feed.listen(self)

    def arrive(self, msg: m.WeightsMessage) -> None:
        """A checked message from the feed."""
        if self.take(msg) and self.received > 1:  # the first may be the cached one: old
            self.delays.add(time.monotonic(), [max(0.0, time.time() - msg.time)])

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

    def delay_ms(self) -> dict[str, float]:
        """{"weight_delay_p50_ms", "weight_delay_p99_ms"} of the new versions of the last
        DELAY_WINDOW_S, from the learner's send to their arrival here (one clock on one
        machine; across machines, as far as their clocks agree); empty before any."""
        return self.delays.percentiles_ms("weight_delay", time.monotonic())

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
        self._feed.unlisten(self)
        if self._own_feed:
            self._feed.close()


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
