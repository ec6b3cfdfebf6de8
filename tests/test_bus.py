"""Real Zenoh on 127.0.0.1: explicit endpoints, multicast off, a free port per test.

Every wait is bounded (timeouts, not sleeps that assume a speed)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zenoh
from helpers import REPO, Stack, make_chunk, wait_until

from sguide.common import processes
from sguide.common.config import BusConfig
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m


def recv_decoded(inbox: bus.Inbox, decoder, rejects: m.Rejects, timeout: float = 5.0, **kw):
    """The first valid message within `timeout` (bad ones are dropped and counted)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        item = inbox.recv(0.1)
        if item is not None:
            msg = rejects.decode(decoder, item.payload, sender=item.key, **kw)
            if msg is not None:
                return item.key, msg
    return None


def test_chunk_through_router_arrives_intact(bus_config: BusConfig) -> None:
    run = bus_config.run_id
    chunk = make_chunk(actor=4, seq=3, n=50, rng=3, version=2)
    with bus.open_session(bus_config) as pub_s, bus.open_session(bus_config) as sub_s:
        inbox = bus.Inbox.subscribe(sub_s, keys.transitions(run))
        pub = bus.declare_publisher(pub_s, keys.transitions(run, 4))
        assert pub.congestion_control == zenoh.CongestionControl.BLOCK
        got = None
        deadline = time.monotonic() + 10
        while got is None and time.monotonic() < deadline:  # until the subscription has propagated
            pub.put(m.encode(chunk))
            got = recv_decoded(
                inbox, m.decode_transition_chunk, m.Rejects(), timeout=0.5, obs_dim=124
            )
        assert got is not None, "no chunk delivered through the router"
        key, msg = got
        assert key == keys.transitions(run, 4) and keys.last_chunk(key) == "4"
        np.testing.assert_array_equal(msg.batch.obs, chunk.batch.obs)
        np.testing.assert_array_equal(msg.batch.controller, chunk.batch.controller)
        assert (msg.actor, msg.seq, msg.first, msg.version) == (
            4,
            chunk.seq,
            chunk.first,
            chunk.version,
        )


def test_malformed_payload_dropped_and_counted_good_one_delivered(bus_config: BusConfig) -> None:
    run = bus_config.run_id
    with bus.open_session(bus_config) as pub_s, bus.open_session(bus_config) as sub_s:
        inbox = bus.Inbox.subscribe(sub_s, keys.transitions(run))
        pub = bus.declare_publisher(pub_s, keys.transitions(run, 1))
        # Wait for the route: a probe that is itself garbage, then exactly one bad + one good.
        deadline = time.monotonic() + 10
        while inbox.recv(0.2) is None and time.monotonic() < deadline:
            pub.put(b"probe")
        inbox.drain()
        rejects = m.Rejects("replay")
        good = make_chunk(actor=1, seq=3, n=10, rng=3, version=2)
        pub.put(b"\x93\x01\x02 definitely not a chunk")
        pub.put(m.encode(good))
        got = recv_decoded(inbox, m.decode_transition_chunk, rejects, timeout=5)
        assert got is not None
        assert got[1].seq == good.seq
        assert rejects["garbage"] == 1 and rejects.total == 1


def test_drain_decoded_counts_rejects(bus_config: BusConfig) -> None:
    run = bus_config.run_id
    with bus.open_session(bus_config) as s:
        inbox = bus.Inbox.subscribe(s, keys.episodes(run))
        deadline = time.monotonic() + 10
        while inbox.recv(0.2) is None and time.monotonic() < deadline:
            s.put(keys.episodes(run, 0), b"probe")
        inbox.drain()
        chunk = m.encode(make_chunk(actor=0, seq=3, n=3, rng=3, version=2))
        for payload in (chunk, b"bad", chunk):
            s.put(keys.episodes(run, 0), payload, congestion_control=bus.BLOCK)
        rejects = m.Rejects()
        got: list = []
        deadline = time.monotonic() + 5
        while len(got) + rejects.total < 3 and time.monotonic() < deadline:
            got += inbox.drain_decoded(m.decode_transition_chunk, rejects)
            time.sleep(0.01)
        assert len(got) == 2 and rejects["garbage"] == 1


def test_the_latest_only_ring_keeps_the_newest_and_its_recv_wakes_on_arrival() -> None:
    """bus._Ring, zenoh's callback (fed here by hand): the newest `capacity` samples in
    order, a recv that returns None when nothing comes and one put while it waits."""

    def sample(key: str, payload: bytes) -> SimpleNamespace:
        return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))

    ring = bus._Ring(2)
    for payload in (b"1", b"2", b"3"):
        ring(sample("k/0", payload))
    assert [ring.try_recv().payload, ring.try_recv().payload] == [b"2", b"3"]  # 1 overwritten
    assert ring.try_recv() is None and ring.recv(0.05) is None
    later = threading.Timer(0.2, lambda: ring(sample("k/5", b"late")))
    later.start()
    item = ring.recv(30.0)
    later.join()
    assert item == bus.Received("k/5", b"late")
    with pytest.raises(ValueError, match="capacity must be >= 1"):
        bus._Ring(0)


def test_a_latest_only_inbox_receives_what_is_put_while_it_waits(bus_config: BusConfig) -> None:
    run = bus_config.run_id
    with bus.open_session(bus_config) as s:
        inbox = bus.Inbox.subscribe(s, keys.episodes(run), capacity=2, latest_only=True)
        deadline = time.monotonic() + 10
        while inbox.recv(0.2) is None and time.monotonic() < deadline:  # routed
            s.put(keys.episodes(run, 0), b"probe")
        later = threading.Timer(0.2, lambda: s.put(keys.episodes(run, 5), b"late"))
        later.start()
        got = []
        deadline = time.monotonic() + 30
        while b"late" not in got and time.monotonic() < deadline:
            item = inbox.recv(10.0)  # late probes may come first
            got += [] if item is None else [item.payload]
        later.join()
        assert b"late" in got and set(got) <= {b"probe", b"late"}


def test_a_shared_subscription_gives_each_inbox_every_sample(bus_config: BusConfig) -> None:
    """bus.SharedLatest: one subscription, an inbox per reader, each with its own ring; a
    closed inbox leaves the others receiving."""
    run = bus_config.run_id
    with bus.open_session(bus_config) as s, bus.open_session(bus_config) as sender:
        shared = bus.SharedLatest(s, keys.replay_limiter(run), capacity=4)
        a, b = shared.inbox(), shared.inbox()
        deadline = time.monotonic() + 10
        while a.recv(0.2) is None and time.monotonic() < deadline:  # routed
            sender.put(keys.replay_limiter(run), b"probe")
        time.sleep(0.3)
        a.drain(), b.drain()
        for i in range(6):
            sender.put(keys.replay_limiter(run), b"%d" % i)

        # The last sample in both rings, not merely four samples: on a loaded machine the
        # first four arrive before the last two.
        def last_in(inbox: bus.Inbox) -> bool:
            items = list(inbox._ring._items)
            return len(items) == 4 and items[-1].payload == b"5"

        wait_until("the last sample in both full rings", lambda: last_in(a) and last_in(b), 10)
        got_a, got_b = a.drain(), b.drain()
        assert [x.payload for x in got_a] == [b"2", b"3", b"4", b"5"]  # the newest 4, in order
        assert [x.payload for x in got_b] == [b"2", b"3", b"4", b"5"]
        assert all(x is y for x, y in zip(got_a, got_b, strict=True))  # received once
        a.close()
        sender.put(keys.replay_limiter(run), b"after")
        item = b.recv(10.0)
        assert item is not None and item.payload == b"after"
        assert a.try_recv() is None  # it left: nothing more arrives there
        b.close()
        shared.close()


def test_late_joiner_gets_latest_weights(bus_config: BusConfig) -> None:
    run = bus_config.run_id
    with (
        bus.open_session(bus_config) as learner,
        bus.open_session(bus_config) as early,
        bus.open_session(bus_config) as actor,
    ):
        pub = bus.LatestPublisher(learner, keys.weights(run))
        w = {"actor.w": np.zeros((4, 3), np.float32)}
        # An early subscriber proves the puts have gone through the router (and waits out
        # the subscription's propagation); the late one subscribes only after that.
        early_inbox = bus.Inbox.subscribe(early, keys.weights(run))
        seen = 0
        deadline = time.monotonic() + 10
        while seen < 3 and time.monotonic() < deadline:
            seen += 1
            w["actor.w"][:] = seen
            pub.put(
                m.encode(
                    m.WeightsMessage(version=seen, step=seen * 10, time=time.time(), weights=w)
                )
            )
            item = early_inbox.recv(0.5)
            if item is None:
                seen = 0  # not routed yet: start the sequence again
            else:
                assert m.decode_weights(item.payload).version == seen
        assert seen == 3
        inbox = bus.Inbox.latest(actor, keys.weights(run))
        item = inbox.recv(5.0)
        assert item is not None, "late joiner got no weights"
        msg = m.decode_weights(item.payload)
        assert msg.version == 3 and float(msg.weights["actor.w"][0, 0]) == 3.0
        assert inbox.try_recv() is None  # only the latest, not the history
        pub.put(m.encode(m.WeightsMessage(version=4, step=40, time=time.time(), weights=w)))
        item = inbox.recv(5.0)
        assert item is not None and m.decode_weights(item.payload).version == 4
        pub.close()


def test_liveliness_token_appears_and_disappears(bus_config: BusConfig) -> None:
    run = bus_config.run_id
    with bus.open_session(bus_config) as watcher:
        watch = bus.AliveWatch(watcher, keys.alive(run, "actor"))
        actor_session = zenoh.open(bus.bus_zenoh_config(bus_config))
        try:
            token = bus.declare_token(actor_session, keys.alive(run, "actor", 7))  # noqa: F841 (kept alive)
            assert watch.wait_for(lambda alive: keys.alive(run, "actor", 7) in alive, timeout=5)
            # The snapshot query may lag the subscription by a moment: poll it, bounded.
            expected = [keys.alive(run, "actor", 7)]
            wait_until(
                f"the tokens {expected}",
                lambda: bus.alive_keys(watcher, keys.alive(run)) == expected,
                5,
                details=lambda: str(bus.alive_keys(watcher, keys.alive(run))),
            )
            assert bus.alive_keys(actor_session, keys.alive(run)) == expected  # own token once
        finally:
            actor_session.close()
        assert watch.wait_for(lambda alive: not alive, timeout=5)
        assert bus.alive_keys(watcher, keys.alive(run), timeout=1) == []


def test_query_round_trip(bus_config: BusConfig) -> None:
    run = bus_config.run_id
    with bus.open_session(bus_config) as replay, bus.open_session(bus_config) as learner:
        queries = bus.QueryInbox(replay, keys.replay_sample(run))
        stop = threading.Event()

        def serve() -> None:
            while not stop.is_set():
                q = queries.recv(0.1)
                if q is None:
                    continue
                req = m.decode_sample_request(bus.query_payload(q))
                reply = m.SampleReply(status="not_ready", table_size=req.batch_size * 10)
                q.reply(q.key_expr, m.encode(reply))
                q.drop()

        server = threading.Thread(target=serve)
        server.start()
        try:
            replies: list = []
            deadline = time.monotonic() + 10
            while not replies and time.monotonic() < deadline:  # until the queryable is known
                replies = bus.query(
                    learner,
                    keys.replay_sample(run),
                    m.encode(m.SampleRequest(batch_size=32)),
                    timeout=1.0,
                )
            assert len(replies) == 1 and replies[0].ok
            assert m.decode_sample_reply(replies[0].payload).table_size == 320
        finally:
            stop.set()
            server.join(5)


def test_client_started_before_router_connects(free_port: int) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port}"
    cfg = BusConfig(run_id="early", connect=[endpoint], connect_timeout_ms=20000)
    opened: dict = {}

    def open_client() -> None:
        try:
            opened["session"] = zenoh.open(bus.bus_zenoh_config(cfg))
        except Exception as e:  # reported below
            opened["error"] = e

    t = threading.Thread(target=open_client, daemon=True)
    t.start()
    t.join(1.0)
    assert t.is_alive(), f"client open returned before any router existed: {opened}"
    router = zenoh.open(bus.zenoh_config("router", listen=[endpoint]))
    try:
        t.join(20)
        assert "session" in opened, f"client did not connect: {opened}"
        session = opened["session"]
        try:
            assert len(session.info.routers_zid()) == 1
        finally:
            session.close()
    finally:
        router.close()


def test_routers_mesh_even_when_started_in_the_wrong_order(free_port_factory) -> None:
    """Router B lists router A in `connect` but starts first; clients on A and B talk once A is up."""
    a_end, b_end = (f"tcp/127.0.0.1:{free_port_factory()}" for _ in range(2))
    router_b = zenoh.open(
        bus.zenoh_config("router", connect=[a_end], listen=[b_end], connect_timeout_ms=300)
    )
    router_a = zenoh.open(bus.zenoh_config("router", listen=[a_end]))
    try:
        with (
            bus.open_session(BusConfig(connect=[a_end], connect_timeout_ms=5000)) as on_a,
            bus.open_session(BusConfig(connect=[b_end], connect_timeout_ms=5000)) as on_b,
        ):
            inbox = bus.Inbox.subscribe(on_b, "sg/mesh/ping")
            got = None
            deadline = time.monotonic() + 15
            while got is None and time.monotonic() < deadline:
                on_a.put("sg/mesh/ping", b"across")
                got = inbox.recv(0.2)
            assert got is not None and got.payload == b"across"
            inbox.close()
    finally:
        router_a.close()
        router_b.close()


def test_client_without_router_times_out(free_port: int) -> None:
    cfg = BusConfig(connect=[f"tcp/127.0.0.1:{free_port}"], connect_timeout_ms=300)
    with pytest.raises(zenoh.ZError, match="Timeout"):
        with bus.open_session(cfg):
            pass


def test_zenoh_config_refuses_bad_settings() -> None:
    with pytest.raises(ValueError, match="mode"):
        bus.zenoh_config("broker", connect=["tcp/127.0.0.1:1"])
    with pytest.raises(ValueError, match="endpoint"):
        bus.zenoh_config("client", connect=["127.0.0.1:7447"])
    with pytest.raises(ValueError, match="connect endpoint"):
        bus.zenoh_config("client", connect=[])
    cfg = bus.zenoh_config("peer")
    assert cfg.get_json("listen/endpoints") == "[]"  # never the default tcp/[::]:0
    assert cfg.get_json("scouting/multicast/enabled") == "false"


def publish_one_chunk(endpoint: str, run: str, actor: int) -> None:
    """Runs in a spawned child: its own session, one chunk, then exit."""
    cfg = BusConfig(run_id=run, connect=[endpoint], connect_timeout_ms=10000)
    with bus.open_session(cfg) as s:
        pub = bus.declare_publisher(s, keys.transitions(run, actor))
        for seq in range(200):  # until the parent has received one: it then stops the child
            pub.put(m.encode(make_chunk(actor=actor, seq=seq, n=20, rng=seq, version=2)))
            time.sleep(0.05)


def test_spawned_process_publishes(zenoh_router) -> None:
    cfg = zenoh_router.bus_config()
    with bus.open_session(cfg) as s:
        inbox = bus.Inbox.subscribe(s, keys.transitions(cfg.run_id))
        child = processes.spawn_process(publish_one_chunk, zenoh_router.endpoint, cfg.run_id, 5)
        try:
            got = recv_decoded(inbox, m.decode_transition_chunk, m.Rejects(), timeout=30)
        finally:
            child.terminate()
            child.join(10)
        assert got is not None and got[1].actor == 5 and got[1].batch.size == 20


def test_shutdown_event_set_by_sigterm() -> None:
    previous = signal.getsignal(signal.SIGTERM)
    try:
        stop = processes.install_shutdown((signal.SIGTERM,))
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.wait(5)
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_a_stop_signal_while_the_main_thread_holds_the_events_lock_does_not_deadlock() -> None:
    """The signal arrives while the main thread is inside `stop.wait()` (holding the
    Event's lock): a handler that called `stop.set()` there hung the process for good."""
    code = (
        "import os, signal, sys, time\n"
        "from sguide.common import processes\n"
        "stop = processes.install_shutdown()\n"
        "with stop._cond:  # the lock Event.wait holds while it wakes up\n"
        "    os.kill(os.getpid(), signal.SIGINT)\n"
        "    time.sleep(0.3)  # the Python-level handler runs in here\n"
        "sys.exit(0 if stop.wait(10) else 3)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr


@pytest.mark.slow
def test_router_command_starts_and_stops_on_sigterm(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    try:
        stack.start("router", "router", "--listen", stack.endpoint)
        wait_until(
            "the router to be ready",
            lambda: "ready" in stack.log("router") or stack.procs["router"].poll() is not None,
            30,
        )
        assert "ready" in stack.log("router") and stack.endpoint in stack.log("router")
        # A client can use it.
        with bus.open_session(BusConfig(connect=[stack.endpoint], connect_timeout_ms=5000)) as s:
            assert len(s.info.routers_zid()) == 1
        # Another router meshing with it, then gone: the router's log says both, naming it.
        other = zenoh.open(bus.zenoh_config("router", connect=[stack.endpoint]))
        zid = str(other.zid())
        wait_until(
            "the link in the log", lambda: f"linked with router {zid}" in stack.log("router"), 15
        )
        other.close()
        wait_until("the loss in the log", lambda: f"lost router {zid}" in stack.log("router"), 15)
        assert stack.stop("router", timeout=20) == 0, stack.log("router")
        assert "stopped" in stack.log("router")
    finally:
        stack.close()


def test_router_command_rejects_bad_config(tmp_path: Path) -> None:
    bad = tmp_path / "run.toml"
    bad.write_text("[router]\nlisten = 5\n")
    proc = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "router", "--config", str(bad)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2 and "router.listen" in proc.stderr
