"""Two machines on one: network namespaces joined by a veth pair, a meshed router in each.

Namespace A ("machine-a") runs `sguide router --config deploy/zenoh/router-a.toml`, the
replay and the learner; namespace B ("machine-b") runs `sguide router --config
deploy/zenoh/router-b.toml` and an actor. The shipped configs are used as they are: each
namespace gets its own /etc/hosts (``ip netns exec`` bind-mounts /etc/netns/<name>/hosts)
naming its own machine by its veth address and the other by a relay's (tests/link_relay.py,
in the namespace, forwarding to the other machine's veth address). The run trains across
the link; then the link gets 20 ms delay and 1 % loss: tc netem where the kernel has
sch_netem, else the relays emulate it (each byte held 20 ms per direction, each lost TCP
segment costing the stream a 200 ms retransmission timeout, which is what a lost packet
does to TCP); then it goes down for 10 s and up again: the actor
keeps stepping (its outbox holds what it sends), training goes on, and the run's books
show nothing lost. Each service is an ``ip netns exec NS sguide SERVICE`` process (a
supervisord stack is one machine's whole stack; here each machine runs its own part), and
the test watches through ``sguide status --json`` asked inside a namespace.

deploy/README.md ("Two machines on one") walks through the same set-up by hand.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from helpers import REPO, small_stack_sets, wait_until

from sguide import deploy
from sguide.services.books import run_books

PREFIX = "sgtm"  # every namespace, veth and /etc/netns entry of this test starts with it
ADDRESSES = {"a": "192.0.2.1", "b": "192.0.2.2"}  # TEST-NET-1: never a real network
ENDPOINT = "tcp/127.0.0.1:7447"  # each namespace has its own loopback: the configs' port
PORT = 7447  # the shipped configs' router port
RELAY_ADDRESS = "127.0.0.2"  # in each namespace, the relay that stands for the other machine
RELAY = Path(__file__).with_name("link_relay.py")
OUTAGE_S = 10.0


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def _remove(prefix: str) -> None:
    """Delete namespaces (their processes first) and /etc/netns entries named `prefix`*."""
    listed = _ip("netns", "list", check=False).stdout.split()
    for name in (n for n in listed if n.startswith(prefix)):
        for pid in _ip("netns", "pids", name, check=False).stdout.split():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (OSError, ValueError):
                pass
        _ip("netns", "del", name, check=False)
    netns_etc = Path("/etc/netns")
    for entry in netns_etc.glob(f"{prefix}*"):
        shutil.rmtree(entry, ignore_errors=True)
    if netns_etc.is_dir() and not any(netns_etc.iterdir()):
        netns_etc.rmdir()


def _remove_stale() -> None:
    """Namespaces this test left behind in an earlier, killed run (its pid is in the name)."""
    for name in _ip("netns", "list", check=False).stdout.split():
        parts = name.split("-")
        if parts[0] == PREFIX and len(parts) == 3 and parts[1].isdigit():
            if not Path(f"/proc/{parts[1]}").exists():
                _remove(f"{PREFIX}-{parts[1]}-")


class Link:
    """Namespaces <prefix>-a and <prefix>-b joined by a veth pair (veth <tag>a / <tag>b)."""

    def __init__(self, prefix: str, tag: str) -> None:
        self.ns = {side: f"{prefix}{side}" for side in "ab"}
        self.dev = {side: f"{tag}{side}" for side in "ab"}  # interface names: <= 15 chars
        self.relays: dict[str, subprocess.Popen] = {}
        self.relay_logs: dict[str, Path] = {}

    def create(self) -> None:
        for side, ns in self.ns.items():
            other = "b" if side == "a" else "a"
            _ip("netns", "add", ns)
            etc = Path("/etc/netns") / ns
            etc.mkdir(parents=True, exist_ok=True)
            (etc / "hosts").write_text(
                f"127.0.0.1 localhost\n{ADDRESSES[side]} machine-{side}\n"
                f"{RELAY_ADDRESS} machine-{other}\n"
            )
        _ip("link", "add", self.dev["a"], "type", "veth", "peer", "name", self.dev["b"])
        for side, ns in self.ns.items():
            _ip("link", "set", self.dev[side], "netns", ns)
            _ip("-n", ns, "addr", "add", f"{ADDRESSES[side]}/24", "dev", self.dev[side])
            _ip("-n", ns, "link", "set", "lo", "up")
        self.set_up(True)

    def set_up(self, up: bool) -> None:
        for side, ns in self.ns.items():
            _ip("-n", ns, "link", "set", self.dev[side], "up" if up else "down")

    def start_relays(self, logs: Path) -> None:
        """In each namespace, the relay that stands for the other machine (clean at first)."""
        for side, ns in self.ns.items():
            other = "b" if side == "a" else "a"
            self.relay_logs[side] = logs / f"relay-{side}.log"
            with self.relay_logs[side].open("w") as log:
                self.relays[side] = subprocess.Popen(
                    ["ip", "netns", "exec", ns, sys.executable, str(RELAY),
                     "--listen", f"{RELAY_ADDRESS}:{PORT}", "--to", f"{ADDRESSES[other]}:{PORT}",
                     "--delay-ms", "20", "--loss", "0.01", "--seed", str(ord(side))],
                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                )  # fmt: skip
        self.wait_for_relays("listening")

    def direct_connections(self) -> list[str]:
        """Established TCP connections to the other machine's router port that are not a
        relay's own (`ss` in each namespace): there should be none."""
        found = []
        for side, ns in self.ns.items():
            other = ADDRESSES["b" if side == "a" else "a"]
            done = subprocess.run(
                ["ip", "netns", "exec", ns, "ss", "-tnpH", "state", "established",
                 "dst", f"{other}:{PORT}"],
                capture_output=True, text=True, timeout=30, check=True,
            )  # fmt: skip
            relay = f"pid={self.relays[side].pid},"
            found += [f"{side}: {line}" for line in done.stdout.splitlines() if relay not in line]
        return found

    def relay_report(self, side: str) -> dict:
        """The relay's last JSON line ({} before its first)."""
        lines = self.relay_logs[side].read_text().splitlines()
        return json.loads(lines[-1]) if lines and lines[-1].startswith("{") else {}

    def relay_totals(self) -> dict[str, dict]:
        """Each relay's totals so far (SIGUSR2 makes it clean and report them)."""
        for relay in self.relays.values():
            relay.send_signal(signal.SIGUSR2)
        self.wait_for_relays("clean")
        return {side: self.relay_report(side) for side in self.relays}

    def wait_for_relays(self, event: str) -> None:
        """Until each relay's last line reports `event`."""
        for side in self.relays:
            wait_until(
                f"relay {side}: {event}",
                lambda side=side: self.relay_report(side).get("event") == event,
                30,
                details=lambda side=side: self.relay_logs[side].read_text(),
            )

    def impair(self) -> str:
        """20 ms delay and 1 % loss on both ends: tc netem if the kernel has it, else the
        relays' emulation. Says which."""
        for side, ns in self.ns.items():
            done = subprocess.run(
                ["ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", self.dev[side], "root",
                 "netem", "delay", "20ms", "loss", "1%"],
                capture_output=True, text=True, timeout=30,
            )  # fmt: skip
            if done.returncode != 0:
                for relay in self.relays.values():
                    relay.send_signal(signal.SIGUSR1)
                return (
                    f"the relays' emulation (tc netem on {self.dev[side]}: {done.stderr.strip()})"
                )
        return "tc netem"


class Machine:
    """`sguide` processes inside one namespace, each in its own process group and log."""

    def __init__(self, ns: str, logs: Path) -> None:
        self.ns, self.logs = ns, logs
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> None:
        with (self.logs / f"{name}.log").open("w") as log:
            self.procs[name] = subprocess.Popen(
                ["ip", "netns", "exec", self.ns, sys.executable, "-m", "sguide.cli", *args],
                cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip

    def check_running(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise AssertionError(f"{name} exited ({proc.returncode}):\n{self.log(name)}")

    def stop(self, name: str, timeout: float = 60.0) -> int:
        """SIGTERM (a clean stop: the actor drains, the replay checkpoints); its exit code."""
        proc = self.procs.pop(name)
        proc.send_signal(signal.SIGTERM)
        return proc.wait(timeout)

    def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")[-3000:]

    def status(self, run_id: str) -> dict:
        """`sguide status --json` asked on this machine's router ({} if nothing answered)."""
        done = subprocess.run(
            ["ip", "netns", "exec", self.ns, sys.executable, "-m", "sguide.cli", "status",
             "--run-id", run_id, "--connect", ENDPOINT, "--json", "--timeout", "1.5"],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        return json.loads(done.stdout) if done.returncode == 0 else {}


@contextmanager
def two_machines(logs: Path) -> Iterator[tuple[Link, Machine, Machine]]:
    """The link and a Machine per namespace; everything removed on the way out."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2's `ip`")
    _remove_stale()
    prefix = f"{PREFIX}-{os.getpid()}-"
    link = Link(prefix, f"{PREFIX}{uuid.uuid4().hex[:6]}")
    machines = (Machine(link.ns["a"], logs), Machine(link.ns["b"], logs))
    try:
        try:
            link.create()
        except (subprocess.CalledProcessError, OSError) as e:  # OSError: /etc/netns read-only
            why = e.stderr if isinstance(e, subprocess.CalledProcessError) else e
            pytest.skip(f"this machine does not allow network namespaces / veth: {why}")
        yield link, *machines
    finally:
        for machine in machines:
            machine.kill_all()
        _remove(prefix)
        _ip("link", "del", link.dev["a"], check=False)  # if creation failed before the move


def actor_figures(snap: dict) -> dict:
    """Actor 0's stats as `sguide status` relays them ({} before it reports)."""
    return snap.get("stats", {}).get("actor/0", {})


@pytest.mark.slow
def test_two_machines_train_across_a_link_that_slows_and_fails(tmp_path: Path) -> None:
    run_id, run_dir = f"tm{uuid.uuid4().hex[:6]}", tmp_path / "run"
    common = ["--run-id", run_id, "--run-dir", str(run_dir), "--connect", ENDPOINT]
    common += small_stack_sets(300, 1.0, 200.0)
    with two_machines(tmp_path) as (link, a, b):
        link.start_relays(tmp_path)
        a.start("router-a", "router", "--config", str(deploy.ROOT / "zenoh" / "router-a.toml"))
        b.start("router-b", "router", "--config", str(deploy.ROOT / "zenoh" / "router-b.toml"))
        a.start("replay", "replay", *common)
        a.start("learner", "learner", *common)
        b.start("actor", "actor", "--id", "0", *common)
        snap: dict = {}

        def wait(what: str, on: Machine, cond: Callable[[dict], bool], timeout: float) -> None:
            def reached() -> bool:
                a.check_running(), b.check_running()
                snap.clear()
                snap.update(on.status(run_id))
                return bool(snap) and cond(snap)

            def logs() -> str:
                # The services' logs, then the routers' (the last lines are what CI shows).
                names = sorted([*a.procs, *b.procs], key=lambda n: n.startswith("router"))
                machine = {n: a if n in a.procs else b for n in names}
                brief = {k: v for k, v in snap.items() if k not in ("stats", "services")}
                return f"last status {brief}\n" + "\n".join(
                    f"===== {n}\n{machine[n].log(n)[-2000:]}" for n in names
                )

            wait_until(what, reached, timeout, details=logs, poll_s=0.5)

        # Trains across the link: B's transitions reach A's replay, A's weights reach B's actor.
        wait(
            "training across the link",
            a,
            lambda s: (
                (s["learner_step"] or 0) > 0
                and (s["replay_inserted"] or 0) >= 300
                and (actor_figures(s).get("weight_version") or 0) > 0
            ),
            timeout=240,
        )
        # A slow, lossy link: training and the weight broadcast go on.
        impaired_by = link.impair()
        step, version = snap["learner_step"], actor_figures(snap)["weight_version"]
        wait(
            f"progress over 20 ms delay and 1 % loss ({impaired_by})",
            a,
            lambda s: (
                (s["learner_step"] or 0) > step + 500
                and (actor_figures(s).get("weight_version") or 0) > version
            ),
            timeout=120,
        )
        if impaired_by != "tc netem":  # the relays carried the traffic and lost some of it
            assert link.direct_connections() == [], "a router linked past the relays"
            totals = link.relay_totals()
            assert sum(t["lost"] for t in totals.values()) > 0, totals
            link.impair()  # and on again, for the outage
        # The link down for 10 s: the actor steps on with its outbox filling, then it drains.
        before = dict(snap)
        link.set_up(False)
        down_at = time.monotonic()
        wait(
            "the actor stepping while cut off",
            b,
            lambda s: (
                actor_figures(s).get("env_step", 0) > actor_figures(before)["env_step"] + 200
                and actor_figures(s).get("outbox", 0) > 0
            ),
            timeout=OUTAGE_S,
        )
        time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - down_at)))
        cut_off = dict(snap)
        link.set_up(True)
        wait(
            "training going on after the outage, every chunk acknowledged",
            a,
            lambda s: (
                (s["replay_inserted"] or 0) > actor_figures(cut_off)["transitions_sent"]
                and (s["learner_step"] or 0) > before["learner_step"] + 500
                and actor_figures(s).get("outbox", 1) < 5
            ),
            timeout=180,
        )
        # Stop in order (the actor drains its outbox, the replay checkpoints): the books.
        # What the actor's drain at exit could not deliver in actor.drain_s over this link
        # stays in its outbox folder; its next process delivers that first (here one with
        # no steps of its own), so in the end the replay holds every chunk sent.
        assert b.stop("actor") == 0, b.log("actor")
        b.start("actor-again", "actor", "--id", "0", "--steps", "0", *common)
        try:
            assert b.procs["actor-again"].wait(180) == 0, b.log("actor-again")
        except subprocess.TimeoutExpired:
            raise AssertionError(f"not delivered in 180 s:\n{b.log('actor-again')}") from None
        assert a.stop("replay") == 0, a.log("replay")
        assert a.stop("learner") == 0, a.log("learner")
        books = run_books(run_dir)
        details = f"{books}\n" + "\n".join(
            f"===== {n}\n{b.log(n)[-2000:]}" for n in ("actor", "actor-again")
        )
    assert books["transitions_lost"] == 0 and books["duplicates_stored"] == 0, details
    assert books["chunks_stored"] == books["chunks_sent"] > 0, details
    assert books["chunks_pending"] == 0, details


# ----------------------------------------------------------------------------- bad input


def sguide(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sguide.cli", *args],
        cwd=REPO, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_a_router_meshed_with_its_own_endpoint_is_refused(tmp_path: Path, free_port: int) -> None:
    own = f"tcp/127.0.0.1:{free_port}"
    done = sguide("router", "--listen", own, "--connect", f"tcp/localhost:{free_port}")
    assert done.returncode == 2, done.stdout + done.stderr
    assert f"own endpoint tcp/localhost:{free_port}" in done.stderr
    config = tmp_path / "router.toml"  # the same mistake in a config: listening on all
    config.write_text(f'[router]\nlisten = ["tcp/0.0.0.0:{free_port}"]\nconnect = ["{own}"]\n')
    done = sguide("router", "--config", str(config))
    assert done.returncode == 2 and f"own endpoint {own}" in done.stderr, done.stderr


def test_an_actor_with_another_runs_id_is_refused(tmp_path: Path, zenoh_router) -> None:
    """The router serves run A's replay; an actor started with run id B hears no replay of
    its run and is told which runs the router serves, instead of acting for nobody."""
    endpoint, run_a = zenoh_router.endpoint, f"a{uuid.uuid4().hex[:6]}"
    common = ["--connect", endpoint, "--run-dir", str(tmp_path / "run"), "--set", "viz.sink=off"]
    replay = subprocess.Popen(
        [sys.executable, "-m", "sguide.cli", "replay", "--run-id", run_a, *common],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        from sguide.common.transport import bus, keys

        session = zenoh_router.session
        wait_until(
            "the replay's liveliness token",
            lambda: bus.alive_keys(session, keys.alive(run_a, "replay"), 0.5),
            timeout=120,
        )
        done = sguide(
            "actor", "--id", "0", "--run-id", "b-run", "--steps", "10", *common,
            "--set", "actor.replay_wait_s=0.5",
        )  # fmt: skip
    finally:
        replay.terminate()
        replay.wait(60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "no replay of run 'b-run'" in done.stderr and repr(run_a) in done.stderr, done.stderr
