"""Opening a Zenoh session from config, and the publish / subscribe / query helpers.

Rules these helpers encode (eclipse-zenoh 1.10.2):
- Always close sessions: ``with open_session(cfg) as s:`` (a callback subscriber or
  queryable left open at interpreter exit hangs the process).
- No Python callbacks on hot paths: subscribers and queryables use a zenoh FifoChannel /
  RingChannel; the consumer drains it in its own thread (``Inbox.recv`` / ``drain``).
- BLOCK congestion control for transitions, priorities and weights (DROP is the default).
- The latest weights reach late joiners through a zenoh.ext advanced publisher with a
  one-sample cache and an advanced subscriber with history; that needs timestamping,
  which every session opened here enables.
- ``connect/timeout_ms`` (-1: wait) makes a client start before its router; peer mode
  connects later by itself.
- A router that refuses a session (usrpwd auth: wrong or no credentials) makes a waiting
  client retry for ever: `open_bus_session` tells that from "not up yet" and raises.
- Processes must be started with the ``spawn`` method (forking a process that opened a
  session hangs the child): use common/processes.py ``spawn_process``.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import zenoh
from zenoh import ext

from sguide.common.config import BusConfig, choices_of

BLOCK = zenoh.CongestionControl.BLOCK
DROP = zenoh.CongestionControl.DROP
_POLL_MIN_S = 0.0002
_POLL_MAX_S = 0.005
# How long closing an Inbox waits for zenoh to undeclare it (a service's whole stop has 5 s).
UNDECLARE_WAIT_S = 2.0
# A client that waits for its router opens in attempts of this length: a router that accepts
# TCP but refuses the session (wrong or no credentials) makes zenoh retry forever otherwise.
OPEN_ATTEMPT_MS = 3000
REFUSALS_BEFORE_ERROR = 3  # a slow handshake or two under load is not yet a refusal


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
    connect_timeout_ms: int = -1,
    shared_memory: bool = True,
    base: zenoh.Config | None = None,
) -> zenoh.Config:
    """A zenoh.Config with explicit endpoints (listen is set even when empty, so a peer
    never binds all interfaces by default) and timestamping on, set over `base` (e.g. a
    credentials file: its auth, TLS and access control stay) or over the defaults."""
    modes = choices_of(BusConfig, "mode")
    if mode not in modes:
        raise ValueError(f"zenoh mode {mode!r} is not one of {', '.join(modes)}")
    if mode == "client" and not connect:
        raise ValueError("zenoh client mode needs at least one connect endpoint")
    for endpoint in [*connect, *listen]:
        if not isinstance(endpoint, str) or "/" not in endpoint:
            raise ValueError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")
    c = zenoh.Config() if base is None else base
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    c.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_ms)))
    if mode != "client":
        # Keep retrying unreachable endpoints in the background (a router or peer started
        # before the one it meshes with). With timeout_ms 0 zenoh 1.10 never retries.
        c.insert_json5("connect/exit_on_failure", "false")
    c.insert_json5("timestamping/enabled", "true")
    c.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    return c


class SessionRefused(zenoh.ZError):
    """A router answered but refused the session (wrong or no credentials)."""


def load_zenoh_file(path: str | Path, what: str = "credentials") -> zenoh.Config:
    """A Zenoh config file (JSON5) as a zenoh.Config; ValueError naming the file otherwise."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{what} file {str(p)!r} does not exist")
    try:
        return zenoh.Config.from_file(str(p))
    except zenoh.ZError as e:
        raise ValueError(f"{what} file {str(p)!r} is not a Zenoh config: {e}") from None


def bus_zenoh_config(cfg: BusConfig, connect_timeout_ms: int | None = None) -> zenoh.Config:
    """The zenoh.Config of a service's session (over its credentials file, if any)."""
    return zenoh_config(
        cfg.mode,
        cfg.connect,
        cfg.listen,
        cfg.multicast_scouting,
        cfg.connect_timeout_ms if connect_timeout_ms is None else connect_timeout_ms,
        cfg.shared_memory,
        base=load_zenoh_file(cfg.credentials) if cfg.credentials else None,
    )


def _accepts_tcp(endpoint: str) -> bool:
    """Whether something listens at a tcp/ or tls/ endpoint (host:port) right now."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.split("#")[0].rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return False
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=1.0):
            return True
    except OSError:
        return False


def open_bus_session(cfg: BusConfig) -> zenoh.Session:
    """Open a service's session. A client that waits for its router (connect_timeout_ms
    -1) tries in attempts of OPEN_ATTEMPT_MS; when a router answers at the TCP level but
    refuses the session REFUSALS_BEFORE_ERROR times in a row, a zenoh.ZError says which
    credentials file (or none) was refused and what zenoh answered, instead of waiting for
    ever. Any other failure is also raised with the credentials file named."""
    used = f"credentials {cfg.credentials!r}" if cfg.credentials else "no credentials"
    waits = cfg.mode == "client" and cfg.connect_timeout_ms < 0
    refusals = 0
    while True:
        try:
            attempt_ms = OPEN_ATTEMPT_MS if waits else None
            return zenoh.open(bus_zenoh_config(cfg, attempt_ms))
        except zenoh.ZError as e:
            reachable = [ep for ep in cfg.connect if _accepts_tcp(ep)]
            if waits and not reachable:
                refusals = 0  # the router is not up yet: keep waiting, as -1 asks
                continue
            refusals += 1
            if waits and refusals < REFUSALS_BEFORE_ERROR:
                continue
            if not reachable:
                raise zenoh.ZError(
                    f"no router answered at {', '.join(cfg.connect)} ({used}); zenoh said: {e}"
                ) from None
            hint = "" if cfg.credentials else " (a secured router needs --credentials FILE)"
            raise SessionRefused(
                f"the router at {', '.join(reachable)} refused a session with {used}{hint}; "
                f"zenoh said: {e}"
            ) from None


@contextmanager
def open_session(cfg: BusConfig | zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a session (a client waits for its router as `open_bus_session` does) and
    always close it."""
    session = zenoh.open(cfg) if isinstance(cfg, zenoh.Config) else open_bus_session(cfg)
    try:
        yield session
    finally:
        session.close()


# ----------------------------------------------------------------------------- publish


def declare_publisher(
    session: zenoh.Session, key: str, *, block: bool = True, express: bool = False
) -> zenoh.Publisher:
    """A publisher; BLOCK congestion control unless `block` is False (stats, heartbeats)."""
    return session.declare_publisher(
        key, congestion_control=BLOCK if block else DROP, express=express
    )


class LatestPublisher:
    """Publishes a value that late joiners get at once (the weights): an advanced
    publisher with a one-sample cache, BLOCK congestion control, publisher detection."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._pub = ext.declare_advanced_publisher(
            session,
            key,
            congestion_control=BLOCK,
            cache=ext.CacheConfig(1),
            publisher_detection=True,
        )

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()


# ----------------------------------------------------------------------------- receive


class Received(NamedTuple):
    key: str  # the concrete key expression (tells the sender, e.g. the actor id)
    payload: bytes


def _to_received(sample: zenoh.Sample) -> Received:
    return Received(str(sample.key_expr), sample.payload.to_bytes())


class _Ring:
    """A zenoh callback handler keeping the newest `capacity` samples, with a `recv` that
    blocks until one arrives. zenoh's RingChannel has no recv with a timeout, and polling
    it costs a wake-up per try: 64 load actors in one process, each polling its weights
    and limiter keys, spent most of the machine's CPU in the kernel doing that."""

    def __init__(self, capacity: int) -> None:
        self._items: deque[Received] = deque(maxlen=_checked_capacity(capacity))
        self._arrived = threading.Condition(threading.Lock())

    def __call__(self, sample: zenoh.Sample) -> None:  # in zenoh's receive thread
        self.put(_to_received(sample))

    def put(self, item: Received) -> None:
        with self._arrived:
            self._items.append(item)
            self._arrived.notify_all()

    def try_recv(self) -> Received | None:
        with self._arrived:
            return self._items.popleft() if self._items else None

    def recv(self, timeout: float) -> Received | None:
        with self._arrived:
            if not self._items:
                self._arrived.wait(timeout)
            return self._items.popleft() if self._items else None


class SharedLatest:
    """One latest-only subscription for several inboxes in one process (the K actors of a
    load group: the router then sends the process one copy of each sample, not K, and zenoh
    calls back into Python once). `inbox()` is an Inbox like ``Inbox.subscribe(...,
    latest_only=True)``'s, each with its own `capacity` ring; closing it leaves the others.
    Close the shared subscription after its inboxes."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int) -> None:
        self.capacity = _checked_capacity(capacity)
        self._lock = threading.Lock()
        self._rings: list[_Ring] = []
        self._sub = session.declare_subscriber(key, self._deliver)

    def _deliver(self, sample: zenoh.Sample) -> None:  # in zenoh's receive thread
        item = _to_received(sample)
        with self._lock:
            rings = list(self._rings)
        for ring in rings:
            ring.put(item)

    def inbox(self) -> Inbox:
        ring = _Ring(self.capacity)
        with self._lock:
            self._rings.append(ring)
        return Inbox(_SharedSource(self, ring), ring)

    def _leave(self, ring: _Ring) -> None:
        with self._lock:
            if ring in self._rings:
                self._rings.remove(ring)

    def close(self) -> None:
        self._sub.undeclare()


class _SharedSource:
    """An inbox's share of a SharedLatest: undeclaring it leaves the subscription."""

    def __init__(self, shared: SharedLatest, ring: _Ring) -> None:
        self._shared, self._ring = shared, ring

    def undeclare(self) -> None:
        self._shared._leave(self._ring)


class Inbox:
    """Samples of a subscriber, queued for you to drain in your own thread. ``latest_only``
    keeps only the newest `capacity` samples (`_Ring`: `recv` waits without polling);
    otherwise a full queue blocks the sender (zenoh's FifoChannel: back-pressure, no loss;
    no Python callback) -- and with it this session's receive thread, so drain promptly.
    Close it (``with`` or ``close()``) before closing the session."""

    def __init__(self, source: Any, ring: _Ring | None = None) -> None:
        self._source = source  # a zenoh Subscriber / AdvancedSubscriber
        self._ring = ring  # its handler if latest_only, else None: a FifoChannel

    @classmethod
    def subscribe(
        cls, session: zenoh.Session, key: str, *, capacity: int = 1024, latest_only: bool = False
    ) -> Inbox:
        if latest_only:
            ring = _Ring(capacity)
            return cls(session.declare_subscriber(key, ring), ring)
        fifo = zenoh.handlers.FifoChannel(_checked_capacity(capacity))
        return cls(session.declare_subscriber(key, fifo))

    @classmethod
    def latest(cls, session: zenoh.Session, key: str, *, capacity: int = 4) -> Inbox:
        """Subscribe to a LatestPublisher's key: the cached value arrives at once, also from
        a publisher that starts later; only the newest `capacity` samples are kept."""
        ring = _Ring(capacity)
        sub = ext.declare_advanced_subscriber(
            session,
            key,
            ring,
            history=ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
        return cls(sub, ring)

    @classmethod
    def history(cls, session: zenoh.Session, key: str, *, capacity: int = 32) -> Inbox:
        """Subscribe to a TRANSIENT_LOCAL ROS topic's key (services/robot/link.py): what the
        AdvancedPublishers with a cache on `key` hold arrives at once, also from one that
        starts later; only the newest `capacity` samples are kept."""
        ring = _Ring(capacity)
        sub = ext.declare_advanced_subscriber(
            session, key, ring, history=ext.HistoryConfig(detect_late_publishers=True)
        )
        return cls(sub, ring)

    def query_into(self, session: zenoh.Session, selector: str, timeout: float = 5.0) -> None:
        """Query `selector` (an older publisher's cache queryable) now: its replies arrive
        in this (latest-only) inbox as samples do. Rare, so a callback is fine here."""
        ring = self._ring
        if ring is None:
            raise ValueError("query_into needs a latest-only inbox")

        def take(reply: zenoh.Reply) -> None:  # in zenoh's receive thread
            if reply.ok is not None:
                ring(reply.ok)

        session.get(
            selector,
            take,
            timeout=timeout,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            accept_replies=zenoh.ReplyKeyExpr.ANY,  # a cache replies on the topic's own key
        )

    def try_recv(self) -> Received | None:
        if self._ring is not None:
            return self._ring.try_recv()
        sample = self._source.try_recv()
        return None if sample is None else _to_received(sample)

    def recv(self, timeout: float) -> Received | None:
        """The next sample, or None after `timeout` seconds."""
        if self._ring is not None:
            return self._ring.recv(timeout)
        return _poll(self.try_recv, timeout)

    def drain(self, max_items: int = 1 << 30) -> list[Received]:
        """Everything queued now (up to `max_items`), without waiting."""
        out: list[Received] = []
        while len(out) < max_items:
            item = self.try_recv()
            if item is None:
                break
            out.append(item)
        return out

    def drain_decoded(
        self, decoder: Callable[..., Any], rejects: Any, max_items: int = 1 << 30, **kwargs: Any
    ) -> list[tuple[str, Any]]:
        """Drain and decode: ``[(key, message)]`` of the valid ones; each bad one is counted
        and logged by `rejects` (a messages.Rejects) with its key as the sender, then dropped."""
        out = []
        for key, payload in self.drain(max_items):
            msg = rejects.decode(decoder, payload, sender=key, **kwargs)
            if msg is not None:
                out.append((key, msg))
        return out

    def newest(self) -> Received | None:
        """Drain the queue and return only its newest sample (None if empty)."""
        items = self.drain()
        return items[-1] if items else None

    def close(self) -> None:
        """Undeclare the subscriber while discarding what still arrives: with a full FIFO
        and BLOCK publishers, zenoh's receive thread waits on the channel, and a plain
        undeclare (or session close) would wait with it. Waits at most UNDECLARE_WAIT_S
        (the session's close then ends the subscription anyway)."""
        done = threading.Event()

        def undeclare() -> None:
            try:
                self._source.undeclare()
            finally:
                done.set()

        threading.Thread(target=undeclare, name="inbox-undeclare", daemon=True).start()
        deadline = time.monotonic() + UNDECLARE_WAIT_S
        while not done.wait(0.001) and time.monotonic() < deadline:
            try:
                self.drain()
            except (zenoh.ZError, RuntimeError):
                # Undeclared meanwhile; pyo3 reports the concurrent undeclare as a
                # RuntimeError ("Already mutably borrowed"). Either way nothing is left to drain.
                break
        done.wait(max(0.0, deadline - time.monotonic()))

    def __enter__(self) -> Inbox:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _checked_capacity(capacity: int) -> int:
    if capacity < 1:
        raise ValueError(f"channel capacity must be >= 1, got {capacity}")
    return capacity


def _poll(try_recv: Callable[[], Any], timeout: float) -> Any:
    """Poll a non-blocking receive with a short backoff until `timeout` (the zenoh channels'
    blocking recv has no timeout and cannot be interrupted by a shutdown event)."""
    deadline = time.monotonic() + timeout
    pause = _POLL_MIN_S
    while True:
        item = try_recv()
        if item is not None:
            return item
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        time.sleep(min(pause, left))
        pause = min(pause * 2, _POLL_MAX_S)


# ----------------------------------------------------------------------------- queries


class Reply(NamedTuple):
    key: str
    payload: bytes
    ok: bool  # False: the replier answered with reply_err


class PendingQuery:
    """A get in flight: replies are gathered by zenoh in the background."""

    def __init__(self, handler: Any) -> None:
        self._handler = handler

    def result(self) -> list[Reply]:
        """All replies (blocks until every replier answered or the query's timeout)."""
        out = []
        for reply in self._handler:
            if reply.ok is not None:
                out.append(Reply(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), True))
            else:
                out.append(Reply("", reply.err.payload.to_bytes(), False))
        return out


def start_query(
    session: zenoh.Session, key: str, payload: bytes | None = None, *, timeout: float = 2.0
) -> PendingQuery:
    """Send a query now; collect the replies later with ``.result()`` (prefetching)."""
    # No consolidation: several repliers on one key (replay shards) must all be heard.
    return PendingQuery(
        session.get(
            key,
            zenoh.handlers.FifoChannel(64),
            payload=payload,
            timeout=timeout,
            congestion_control=BLOCK,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
    )


def query(
    session: zenoh.Session, key: str, payload: bytes | None = None, *, timeout: float = 2.0
) -> list[Reply]:
    """Query `key` and wait for the replies (at most `timeout` seconds)."""
    return start_query(session, key, payload, timeout=timeout).result()


class QueryInbox:
    """A queryable whose queries are queued (no Python callback). Answer each with
    ``query.reply(query.key_expr, payload)`` or ``reply_err``, then ``query.drop()`` (the
    querier waits until every query is dropped or its timeout)."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int = 64) -> None:
        self._queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity))

    def recv(self, timeout: float) -> zenoh.Query | None:
        return _poll(self._queryable.try_recv, timeout)

    def close(self) -> None:
        self._queryable.undeclare()


def query_payload(q: zenoh.Query) -> bytes:
    """A query's payload as bytes (empty when it has none)."""
    return b"" if q.payload is None else q.payload.to_bytes()


# ----------------------------------------------------------------------------- liveliness


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """A liveliness token, visible to others while this session is open and the returned
    token is referenced: keep it (a dropped token is undeclared)."""
    return session.liveliness().declare_token(key)


def alive_keys(session: zenoh.Session, pattern: str, timeout: float = 2.0) -> list[str]:
    """Keys of the liveliness tokens matching `pattern` alive now, sorted, deduplicated (a
    session sees its own tokens twice). A snapshot: a token declared a moment ago may not
    be listed yet -- wait for one with AliveWatch."""
    replies = session.liveliness().get(pattern, timeout=timeout)
    return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})


class AliveWatch:
    """Tracks the liveliness tokens matching `pattern` (existing ones included)."""

    def __init__(self, session: zenoh.Session, pattern: str) -> None:
        self._sub = session.liveliness().declare_subscriber(
            pattern, zenoh.handlers.FifoChannel(1024), history=True
        )
        self._alive: set[str] = set()

    def update(self) -> set[str]:
        """Apply the changes queued so far; the keys alive now."""
        while (sample := self._sub.try_recv()) is not None:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(key)
            else:
                self._alive.discard(key)
        return set(self._alive)

    def wait_for(self, condition: Callable[[set[str]], bool], timeout: float) -> bool:
        """Poll until condition(alive keys) is true; False after `timeout` seconds."""
        return _poll(lambda: True if condition(self.update()) else None, timeout) is not None

    def close(self) -> None:
        self._sub.undeclare()
