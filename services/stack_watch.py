"""What `sguide up` does while a stack runs: its progress lines and its watch over the
processes (`watch_until_stopped`).

Every GUARD_EVERY_S it reads supervisord's view of the programs (restarts, exits, failures
to start: `_process_events`, each restart counted in the run's books, services/books.py)
and the services' heartbeats over Zenoh (`connect_watch`, services/status.py); `StuckGuard`
restarts, through supervisord, a service process whose loop has not moved for up.stuck_s.
"""

from __future__ import annotations

import os
import sys
import time
import xmlrpc.client
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sguide.services.books import write_up_books
from sguide.services.stack import Stack, rpc

SERVICE_GROUPS = ("replay", "learner", "evaluator", "actor")  # programs that send heartbeats
GUARD_EVERY_S = 1.0  # how often `sguide up` looks at supervisord and the heartbeats
# No heartbeat from any service for this long: it is `sguide up`'s own link that is down (the
# router restarting), not every service at once; silence is not judged until they come back.
BLIND_S = 5.0


def program_name(p: dict[str, Any]) -> str:
    """The name supervisord's XML-RPC takes for a process of getAllProcessInfo: ``replay``,
    or ``actor:actor_00`` for one of a group."""
    return p["name"] if p["group"] == p["name"] else f"{p['group']}:{p['name']}"


@dataclass
class Restarts:
    """What one `sguide up` counted: service processes it saw supervisord start again, and
    those it restarted itself as stuck; written to the run's books as they change."""

    run_dir: Path
    restarts: int = 0
    stuck_restarts: int = 0

    def write(self) -> None:
        write_up_books(self.run_dir, os.getpid(), self.restarts, self.stuck_restarts)


class StuckGuard:
    """Restarts, through supervisord, a service process whose main loop has not moved for
    `stuck_s` seconds (`Beat.loop_age`: what its last heartbeat said, plus the time since, so
    a stopped process that sends none counts too). A process is matched to its heartbeats
    by pid and role; one that has sent none yet, or whose heartbeats say its loop does not
    run yet (starting: waiting for its peers, importing torch), is left alone, unless its
    heartbeats themselves stop for `stuck_s`. While no service at all is heard (BLIND_S:
    the router is restarting, and with it this watch's link) nothing is judged."""

    def __init__(self, stack: Stack, stuck_s: float, books: Restarts) -> None:
        self.stack, self.stuck_s, self.books = stack, stuck_s, books
        self.killed: set[int] = set()
        self.judge_from = 0.0  # monotonic time from which silence counts (after a blind spell)

    def check(self, procs: list[dict[str, Any]], watch: Any, now: float) -> list[str]:
        """Restart what is stuck now; the lines saying so."""
        if self.stuck_s <= 0 or watch is None or not watch.beats:
            return []
        if now - max(b.received for b in watch.beats.values()) > BLIND_S:
            # Nothing heard from anyone: the watch's own link is down. Once it is back, every
            # service gets BLIND_S to be heard again before its silence counts.
            self.judge_from = now + BLIND_S
            return []
        if now < self.judge_from:
            return []
        beats = {b.message.pid: (svc, b) for (svc, _i), b in watch.beats.items() if b.message.pid}
        lines = []
        for p in procs:
            pid = int(p["pid"])
            if (
                p["statename"] != "RUNNING"
                or p["group"] not in SERVICE_GROUPS
                or pid in self.killed
            ):
                continue
            service, beat = beats.get(pid, (None, None))
            if beat is None or service != p["group"]:  # none yet, or another machine's pid
                continue
            if beat.message.running is False and beat.age(now) <= self.stuck_s:
                continue  # starting or closing (loading, waiting for its peers): not judged
            still = beat.loop_age(now)
            if still <= self.stuck_s:
                continue
            name = program_name(p)
            try:
                rpc(self.stack.socket).supervisor.signalProcess(name, "KILL")
            except (OSError, xmlrpc.client.Error) as e:
                lines.append(f"{name} (pid {pid}) is stuck, but supervisord did not kill it: {e}")
                continue
            self.killed.add(pid)
            self.books.stuck_restarts += 1
            self.books.write()
            lines.append(
                f"{name} (pid {pid}) stuck: its loop has not moved for {still:.0f} s (last "
                f"heartbeat {beat.age(now):.0f} s ago; up.stuck_s {self.stuck_s:g}): killed, "
                f"supervisord starts it again"
            )
        return lines


def connect_watch(
    endpoint: str, run_id: str, timeout: float = 1.0, credentials: str = ""
) -> tuple[Any, Any] | None:
    """A client session (with a credentials file, if given) and a StackWatch on it (close
    both: watch first), or None if the router does not answer within `timeout` s (not up yet)."""
    import zenoh

    from sguide.services.status import StackWatch, open_client

    try:
        session = open_client([endpoint], timeout, credentials)
    except zenoh.ZError:
        return None
    return session, StackWatch(session, run_id)


def _process_events(
    procs: list[dict[str, Any]],
    last: dict[str, tuple[str, int]],
    log_dir: Path,
    books: Restarts | None = None,
) -> list[str]:
    """Lines about restarts and failures since the previous look at supervisord; each
    restart of a service is counted in `books`."""
    lines = []
    for p in procs:
        name, state, pid = p["name"], p["statename"], int(p["pid"])
        before = last.get(name)
        last[name] = (state, pid or (before[1] if before else 0))  # remember the last live pid
        if before is None or p["group"] == "viewer-proxy" and state == "STOPPED":
            continue
        log = os.path.relpath(log_dir / f"{name}.log")
        if before[1] and pid and pid != before[1]:
            lines.append(f"{name} restarted by supervisord (pid {before[1]} -> {pid})")
            if books is not None and p["group"] != "viewer-proxy":
                books.restarts += 1
                books.write()
        elif state == before[0]:
            continue
        elif state == "EXITED" and p["exitstatus"] == 0:
            lines.append(f"{name} finished")
        elif state == "EXITED":
            lines.append(f"{name} exited with status {p['exitstatus']}; see {log}")
        elif state == "BACKOFF":
            lines.append(f"{name} exited while starting, supervisord retries; see {log}")
        elif state == "FATAL":
            lines.append(f"{name} kept failing to start, supervisord gave up on it; see {log}")
    return lines


def watch_until_stopped(stack: Stack, stop: Any, every: float, stuck_s: float = 0.0) -> int:
    """Print a progress line every `every` s until `stop` is set (0), the step budget is
    done (0) or supervisord dies (1); every GUARD_EVERY_S report restarts and restart what
    has been stuck for `stuck_s` (0: never). Leaves stopping the stack to the caller."""
    from sguide.services.status import one_line

    opts = stack.opts
    rel = os.path.relpath(stack.run_dir)
    print(
        f"sguide up: run {opts.run_id!r}: router {opts.endpoint}, replay, learner, evaluator, "
        f"{opts.actors} actor(s)"
        + (f", {opts.steps} env steps in all" if opts.steps else ", until Ctrl-C")
        + (f", continuing at env step {opts.steps_done}" if opts.steps_done else ""),
        flush=True,
    )
    print(
        f"sguide up: logs {rel}/logs/, config {rel}/supervisord.conf; watch with "
        f"`sguide status --run-id {opts.run_id} --connect {opts.endpoint}`",
        flush=True,
    )
    status_credentials = opts.credentials("status")
    if status_credentials:
        print(
            f"sguide up: secure run: credentials per role in {os.path.relpath(opts.secrets_dir)}/ "
            f"(sguide status --credentials {os.path.relpath(status_credentials)})",
            flush=True,
        )
    start = time.monotonic()
    next_line, next_guard = start + every, start
    opened = None
    states: dict[str, tuple[str, int]] = {}
    books = Restarts(stack.run_dir)
    guard = StuckGuard(stack, stuck_s, books)
    try:
        while not stop.wait(0.25):
            if not stack.running():
                print(
                    f"sguide up: supervisord exited unexpectedly (code {stack.proc.returncode}); "
                    f"see {rel}/logs/supervisord.log",
                    file=sys.stderr,
                    flush=True,
                )
                return 1
            if opened is None:
                opened = connect_watch(opts.endpoint, opts.run_id, credentials=status_credentials)
            else:
                opened[1].update()
            now = time.monotonic()
            if now >= next_guard:
                next_guard = now + GUARD_EVERY_S
                procs = stack.processes()
                watch = opened[1] if opened is not None else None
                for line in _process_events(procs, states, stack.log_dir, books):
                    print(f"sguide up: {line}", flush=True)
                for line in guard.check(procs, watch, now):
                    print(f"sguide up: {line}", file=sys.stderr, flush=True)
            if now < next_line:
                continue
            next_line = now + every
            refused = [
                p["name"] for p in procs if p["statename"] == "EXITED" and p["exitstatus"] == 2
            ]
            if refused:  # a refused configuration or checkpoint: retrying cannot help
                print(
                    f"sguide up: {', '.join(refused)} refused the run's configuration or "
                    f"checkpoint (exit status 2; the reason is the last line of "
                    f"{', '.join(f'{rel}/logs/{n}.log' for n in refused)}); stopping",
                    file=sys.stderr,
                    flush=True,
                )
                return 1
            elapsed = time.strftime("%H:%M:%S", time.gmtime(now - start))
            if opened is not None and opened[1].seen:
                print(f"[{elapsed}] {one_line(opened[1].snapshot())}", flush=True)
            else:
                waiting = ", ".join(
                    f"{p['name']} {p['statename']}" for p in procs if p["group"] != "viewer-proxy"
                )
                print(f"[{elapsed}] starting: {waiting}", flush=True)
            if opts.steps is not None and stack.actors_done():
                print(
                    f"sguide up: every actor finished its share of {opts.steps} env steps",
                    flush=True,
                )
                return 0
        return 0
    finally:
        if opened is not None:
            opened[1].close()
            opened[0].close()
