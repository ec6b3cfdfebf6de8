"""Services that say they are alive: heartbeats with the loop's age, `sguide status` reading
them, and systemd's notify protocol against a real datagram socket.

The heartbeat and notify parts are real (a Zenoh router on 127.0.0.1, the service's own
heartbeat thread, unix datagram sockets); a loop that "hangs" is a test that stops calling
`tick`, or a real service process under SIGSTOP.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
from helpers import START_TIMEOUT, Stack, wait_until

from sguide.common.config import Config
from sguide.common.experience import Experience
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.services import sdnotify
from sguide.services import service_common as sc
from sguide.services.status import Beat, StackWatch


class NotifySocket:
    """systemd's side of sd_notify: a unix datagram socket that collects what arrives."""

    def __init__(self, address: str) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.sock.settimeout(0.05)
        self.received: list[tuple[float, str]] = []

    def drain(self) -> list[str]:
        while True:
            try:
                data = self.sock.recv(4096)
            except (TimeoutError, BlockingIOError):
                break
            self.received.append((time.monotonic(), data.decode()))
        return [text for _, text in self.received]

    def since(self, t: float) -> list[str]:
        self.drain()
        return [text for at, text in self.received if at >= t]

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[NotifySocket]:
    s = NotifySocket(str(tmp_path / "notify"))
    try:
        yield s
    finally:
        s.close()


# ----------------------------------------------------------------------------- sd_notify


def test_notifier_speaks_the_documented_datagram_protocol(notify_socket: NotifySocket) -> None:
    env = {"NOTIFY_SOCKET": notify_socket.address, "WATCHDOG_USEC": "2000000"}
    n = sdnotify.Notifier.from_environment(env)
    assert n.enabled and n.watchdog_s == 2.0
    assert n.ready() and n.ping(now=100.0) and n.stopping()
    assert not n.ping(now=100.1)  # within a quarter of the watchdog interval: not due
    assert n.ping(now=100.6)
    wait_until("4 datagrams", lambda: len(notify_socket.drain()) == 4, 10)
    assert notify_socket.drain() == ["READY=1", "WATCHDOG=1", "STOPPING=1", "WATCHDOG=1"]


def test_notifier_reaches_an_abstract_socket_and_skips_what_is_not_its_own() -> None:
    name = f"@sguide-test-{uuid.uuid4().hex[:8]}"
    s = NotifySocket(name)
    try:
        n = sdnotify.Notifier.from_environment({"NOTIFY_SOCKET": name})
        assert n.ready() and n.watchdog_s is None and not n.ping()  # no watchdog asked for
        wait_until("READY=1", lambda: s.drain() == ["READY=1"], 10)
    finally:
        s.close()
    # The watchdog of another process (WATCHDOG_PID): not this one's to ping.
    other = {"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}
    assert sdnotify.Notifier.from_environment(other).watchdog_s is None
    # Not under systemd: nothing is sent, nothing fails.
    off = sdnotify.Notifier.from_environment({})
    assert not off.enabled and not off.ready() and not off.ping()


def test_a_notify_socket_that_went_away_is_logged_once_and_never_raises(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    n = sdnotify.Notifier(str(tmp_path / "gone"))
    with caplog.at_level(logging.WARNING, logger="sguide.sdnotify"):
        assert not n.ready() and not n.stopping()
    assert len([r for r in caplog.records if "cannot notify systemd" in r.message]) == 1


@pytest.mark.slow
def test_a_service_pings_systemd_from_its_loop_and_stops_when_it_hangs(
    tmp_path: Path, free_port: int, notify_socket: NotifySocket, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real `sguide replay` under a unit's notify environment (WatchdogSec=2): READY=1 once
    it serves, WATCHDOG=1 from its loop, none while SIGSTOPped (systemd would restart it),
    again after SIGCONT, STOPPING=1 at SIGTERM."""
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()  # before the environment: the router is not the unit
        monkeypatch.setenv("NOTIFY_SOCKET", notify_socket.address)
        monkeypatch.setenv("WATCHDOG_USEC", "2000000")
        replay = stack.start_service("replay", "replay", "--set", "viz.sink=off")
        wait_until(
            "READY=1 and watchdog pings",
            lambda: (
                (lines := notify_socket.drain())
                and lines[0] == "READY=1"
                and lines.count("WATCHDOG=1") >= 3
            ),
            START_TIMEOUT,
            details=lambda: f"{notify_socket.drain()}\n{stack.log('replay')}",
        )
        os.kill(replay.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        try:
            wait_until("4 s of the hang", lambda: time.monotonic() - stopped > 4.0, 10)
            assert "WATCHDOG=1" not in notify_socket.since(stopped + 0.5)  # one in flight at most
        finally:
            os.kill(replay.pid, signal.SIGCONT)
        resumed = time.monotonic()
        wait_until(
            "pings again",
            lambda: "WATCHDOG=1" in notify_socket.since(resumed),
            30,
            details=lambda: stack.log("replay"),
        )
        assert stack.stop("replay") == 0
        assert notify_socket.drain()[-1] == "STOPPING=1"
    finally:
        stack.close()


# ----------------------------------------------------------------------------- heartbeats


def beat(loop_age: float, age: float, now: float, running: bool = True) -> Beat:
    msg = m.Heartbeat("replay", "0", 1, 0.0, loop_age_s=loop_age, every_s=1.0, running=running)
    return Beat(msg, now - age)


def test_a_heartbeat_tells_ok_silent_stuck_and_starting_apart() -> None:
    now = 1000.0
    assert beat(0.1, 0.5, now).state(now) == "ok"
    assert beat(0.1, 3.5, now).state(now) == "silent"  # more than 3 intervals without one
    assert beat(2.8, 0.5, now).state(now) == "stuck"  # heartbeats come, the loop is still
    assert beat(2.8, 0.5, now).loop_age(now) == pytest.approx(3.3)
    assert beat(30.0, 0.5, now, running=False).state(now) == "starting"  # not judged yet


def test_status_flags_services_by_their_heartbeats() -> None:
    now = time.monotonic()
    watch = StackWatch.__new__(StackWatch)  # the summary only: no session
    watch.started = now - 60
    mine = "aaaaaaaaaaaa"
    watch.alive = {("replay", "0"), ("learner", "0"), ("actor", "0"), ("actor", "1")}
    watch.beats = {
        ("learner", "0"): Beat(m.Heartbeat("learner", "0", 1, 0.0, fingerprint=mine), now),
        ("replay", "0"): Beat(m.Heartbeat("replay", "0", 1, 0.0, fingerprint=mine), now - 9),
        ("actor", "0"): Beat(m.Heartbeat("actor", "0", 1, 0.0, fingerprint="bbbbbbbbbbbb"), now),
        ("evaluator", "0"): Beat(
            m.Heartbeat("evaluator", "0", 1, 0.0, loop_age_s=8.0, fingerprint=mine), now
        ),
    }
    got = watch.liveness(now)
    assert watch.reference_fingerprint() == mine  # the learner's
    assert got["learner/0"]["state"] == "ok"
    assert got["replay/0"]["state"] == "silent" and "9 s" in got["replay/0"]["why"]
    assert got["actor/0"]["state"] == "other-experience" and mine in got["actor/0"]["why"]
    assert got["evaluator/0"]["state"] == "stuck" and not got["evaluator/0"]["alive"]
    assert got["actor/1"]["state"] == "silent" and got["actor/1"]["heartbeat_age_s"] is None


@pytest.fixture
def running_loop() -> Iterator[None]:
    """This process's service loop runs (as `serve` says after connecting)."""
    sc.HEARTBEATS.start_loop()
    try:
        yield
    finally:
        sc.HEARTBEATS.stop_loop()


@contextlib.contextmanager
def learner_and_watch(zenoh_router) -> Iterator[tuple]:
    """A real learner Presence (heartbeats every 0.2 s) on one session and a StackWatch on
    another: (bus config, experience, the watch's session, presence, watch)."""
    cfg = zenoh_router.bus_config()
    experience = Experience.of(Config())
    with bus.open_session(cfg) as service, bus.open_session(cfg) as watcher:
        pc = sc.PresenceConfig("learner", "0", 0.2, 60.0, (), experience)
        presence = sc.Presence(service, cfg.run_id, pc, logging.getLogger("test"))
        watch = StackWatch(watcher, cfg.run_id)
        try:
            yield cfg, experience, watcher, presence, watch
        finally:
            watch.close()
            presence.close()


def test_heartbeats_go_on_while_the_loop_is_stuck_and_say_for_how_long(
    zenoh_router, running_loop: None, caplog: pytest.LogCaptureFixture
) -> None:
    """A real Presence on a real session: its heartbeat thread keeps sending while the loop
    (this test) does not tick; the watch sees the loop age grow past 3 intervals (stuck),
    then ok again at the next tick. A heartbeat from an unknown role, or on another's key,
    is dropped, counted and logged with its key."""
    with learner_and_watch(zenoh_router) as (cfg, experience, watcher, presence, watch):
        presence.tick(dict)

        def state() -> str | None:
            b = watch.beats.get(("learner", "0"))
            return b.state(time.monotonic()) if b else None

        wait_until("a first heartbeat", lambda: state() == "ok", 30, watch.update)
        b = watch.beats[("learner", "0")].message
        assert b.pid == os.getpid() and b.fingerprint == experience.fingerprint
        assert b.running and b.every_s == 0.2

        # Stuck, not silent: heartbeats keep coming while the loop stands still (on a
        # loaded machine "stuck" may show before the third one arrives: wait for both).
        def stuck_and_beating() -> bool:
            b = watch.beats.get(("learner", "0"))
            return state() == "stuck" and b is not None and b.message.seq >= 3

        wait_until("the still loop flagged as it beats", stuck_and_beating, 30, watch.update)
        assert watch.beats[("learner", "0")].message.loop_age_s > 0.2  # the beat says so
        presence.tick(dict)
        wait_until("ok again after a tick", lambda: state() == "ok", 30, watch.update)
        # Bad heartbeats: an unknown role; a role on another's key.
        pub = bus.declare_publisher(watcher, keys.heartbeat(cfg.run_id, "intruder", "0"))
        obj = {"v": 1, "kind": "heartbeat", "service": "intruder", "id": "0", "seq": 1}
        with caplog.at_level(logging.WARNING, logger="sguide.messages"):
            pub.put(msgpack.packb({**obj, "time": 1.0}))
            other = bus.declare_publisher(watcher, keys.heartbeat(cfg.run_id, "actor", "9"))
            other.put(m.encode(m.Heartbeat("replay", "0", 1, 1.0)))
            wait_until("both rejected", lambda: watch.rejects.total >= 2, 30, watch.update)
        assert watch.rejects["range"] >= 1 and watch.rejects["key"] >= 1
        assert f"sg/{cfg.run_id}/heartbeat/intruder/0" in caplog.text
        assert ("replay", "0") not in watch.beats


def test_a_loop_age_counts_from_the_loop_start_not_from_the_last_tick_while_connecting(
    zenoh_router,
) -> None:
    """`connect` ticks while it waits for its peers, then builds what the loop needs (an env,
    a policy: seconds on a loaded machine) without ticking. A loop that has just started is
    not a still one: its age counts from the start (`HEARTBEATS.start_loop`), so the stuck
    guard does not restart a service that is only slow to begin."""
    with learner_and_watch(zenoh_router) as (cfg, experience, watcher, presence, watch):
        presence.tick(dict)
        presence.moved -= 60.0  # its last tick, while connecting, a minute ago
        sc.HEARTBEATS.start_loop()
        try:

            def running_beat() -> m.Heartbeat | None:
                b = watch.beats.get(("learner", "0"))
                return b.message if b is not None and b.message.running else None

            wait_until("a heartbeat of the running loop", running_beat, 30, watch.update)
            assert running_beat().loop_age_s < 30.0  # from the start, not 60 s
            # The running loop that does not tick ages from its start: a still loop still
            # shows as one.
            wait_until(
                "the still loop flagged",
                lambda: (b := running_beat()) is not None and b.loop_age_s > 0.5,
                30,
                watch.update,
            )
        finally:
            sc.HEARTBEATS.stop_loop()
