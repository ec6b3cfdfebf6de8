"""The learner's weights as a process receives them: `ZenohWeightSource` (a WeightSource,
common/interfaces.py) fed by a `WeightFeed`, for the actors and the evaluator alike.

The feed is an advanced subscriber with history on ``sg/<run>/weights`` (a late joiner gets
the learner's latest weights at once) whose background thread decodes and checks each
message against the policy's weight names and shapes (one feed per process, or one for a
whole load group); the source keeps the newest in a locked slot; `poll` only reads that
slot, so it never blocks and the loop swaps new weights in between steps. Weights of other
experience (their fingerprint differs from this process's config's, common/experience.py)
are refused like malformed ones (``weights_rejected``), the log naming the fields that differ.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import zenoh

from sguide.common.experience import Experience, differences
from sguide.common.interfaces import Weights
from sguide.common.policy import AVERAGED_MODULES, split_average
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.services.service_common import RecentDelays, wait_until

DELAY_WINDOW_S = 10.0  # seconds of weight arrivals the actor's delay percentiles cover
WEIGHTS_RING = 16  # newest weight messages queued for the decoding thread (~180 KB each)


class WeightFeed:
    """One subscription to a run's weights (``sg/<run>/weights``, an advanced subscriber with
    history: a late joiner gets the learner's latest at once) and one thread that decodes
    each message and checks it against the policy's weight names and shapes, for every
    `ZenohWeightSource` of the process that listens to it. An actor process has its own; a
    load group (services/load_actor.py) shares one among its K actors, so the router sends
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
        return wait_until(lambda: self.version >= 0, timeout, stop, idle)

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
