"""`sguide up`: the whole stack on this machine under supervisord, in the foreground.

Fills deploy/supervisord.conf.template into runs/<run-id>/supervisord.conf (a router on
127.0.0.1:<port>, replay, learner, the evaluator and N actors, each restarted if it dies;
per-service logs in runs/<run-id>/logs/), runs ``supervisord -n`` on it as a child process
and prints one progress line every few seconds, read from the services' stats over Zenoh:
among its figures ``guided success`` (the actors' rolling success, switch and heuristics
included) and ``policy success`` (the DDPG policy alone, the evaluator's last
evaluation; the best policy so far is runs/<run-id>/policy_best.safetensors). Ctrl-C or
SIGTERM stops supervisord (which stops the services, actors first), checks that no
process of the stack is left, and exits 0.

supervisord restarts a service that exits; one whose process lives while its loop is stuck
(a deadlock, a blocked call, SIGSTOP) it cannot see. `StuckGuard` can: every service's
heartbeat (services/service_common.py) says how long its loop has not moved, and when that
(or the silence since its last heartbeat) passes ``up.stuck_s``, the guard SIGKILLs the
process through supervisord, which starts it again (nothing is lost: outboxes, chunk log,
checkpoints). Each restart is logged; every restart seen (and those of stuck services
apart) goes into the closing books (services/books.py).

`Stack` is the same thing as a library (``sguide bench system`` and the tests use it).
"""

from __future__ import annotations

import argparse
import ctypes
import hashlib
import json
import math
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import time
import xmlrpc.client
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sguide import deploy
from sguide.common.config import (
    PRESETS,
    ConfigError,
    describe_presets,
    load_config,
    preset_conflicts,
    preset_overrides,
)
from sguide.common.rundir import RunDir
from sguide.common.transport import keys
from sguide.common.transport.bus import install_shutdown
from sguide.services.books import run_books, write_up_books
from sguide.services.replay.checkpoint import ReplayCheckpointError, env_steps_done
from sguide.services.secure import ACTOR_ROLE, ROUTER_FILE, role_file, write_secrets

TEMPLATE = deploy.ROOT / "supervisord.conf.template"  # package data: works from a wheel too
_PLACEHOLDER = re.compile(r"%\(ENV_(SG_[A-Z0-9_]+)\)s")
_MAX_SOCKET_PATH = 100  # sun_path holds 108 bytes on Linux
STACK_MARK = "SG_STACK"  # environment variable every process of a stack inherits
# Placeholders whose values are already in supervisord's syntax (they use %(process_num)d).
RAW_VALUES = frozenset({"SG_ACTOR_CREDENTIALS"})


class StackError(RuntimeError):
    """The stack could not be started or controlled; the message says why and where to look."""


@dataclass
class StackOptions:
    """What `sguide up` starts. Paths are resolved against the current directory."""

    run_id: str = "default"
    run_dir: Path | None = None  # default runs/<run-id>
    port: int = 7447
    actors: int = 2
    config: str | None = None
    overrides: list[str] = field(default_factory=list)
    steps: int | None = None  # total env-step budget, split over the actors
    router_listen: list[str] = field(default_factory=list)
    router_connect: list[str] = field(default_factory=list)
    viewer_port: int = 9876
    steps_done: int = 0  # env steps the run already has (a continued run): from its replay books
    secure: bool = False  # per-run credentials, router with auth + ACL (services/secure.py)

    @property
    def secrets_dir(self) -> Path:
        return self.directory / "secrets"

    def credentials(self, role: str) -> str:
        """The credentials file of `role` when the run is secure, else ""."""
        return str(role_file(self.secrets_dir, role)) if self.secure else ""

    @property
    def directory(self) -> Path:
        return (self.run_dir or Path("runs") / self.run_id).resolve()

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def steps_per_actor(self) -> int | None:
        """Each actor's share of the env steps still to go."""
        if self.steps is None or self.actors == 0:
            return None
        return math.ceil(max(0, self.steps - self.steps_done) / self.actors)


def socket_path(run_dir: Path) -> Path:
    """supervisord's control socket: in the run directory, or under the temp directory when
    that path would be too long for a unix socket."""
    p = Path(run_dir).resolve() / "supervisor.sock"
    if len(str(p)) <= _MAX_SOCKET_PATH:
        return p
    digest = hashlib.sha1(str(p).encode()).hexdigest()[:12]
    return Path(tempfile.gettempdir()) / f"sguide-{digest}.sock"


def template_values(opts: StackOptions) -> dict[str, str]:
    """The SG_* placeholders of the template for these options."""
    run_dir = opts.directory
    common_args = ["--config", str(Path(opts.config).resolve())] if opts.config else []
    for item in opts.overrides:
        common_args += ["--set", item]
    router_args = [w for ep in opts.router_listen for w in ("--listen", ep)]
    router_args += [w for ep in opts.router_connect for w in ("--connect", ep)]
    if opts.secure:
        router_args += ["--zenoh-config", str(opts.secrets_dir / ROUTER_FILE)]
    per_actor = opts.steps_per_actor()

    def credentials(role: str) -> str:
        return shlex.join(["--credentials", opts.credentials(role)]) if opts.secure else ""

    # actor-<id>.json5 (secure.actor_role), the id filled in by supervisord
    actor_prefix = shlex.quote(str(opts.secrets_dir / f"{ACTOR_ROLE}-"))
    return {
        "SG_PYTHON": shlex.quote(sys.executable),
        "SG_BIN": str(Path(sys.executable).parent),
        "SG_WORKDIR": str(Path.cwd()),
        "SG_RUN_ID": opts.run_id,
        "SG_RUN_DIR": str(run_dir),
        "SG_LOG_DIR": str(run_dir / "logs"),
        "SG_SOCKET": str(socket_path(run_dir)),
        "SG_PORT": str(opts.port),
        "SG_ROUTER_ARGS": shlex.join(router_args + common_args),
        "SG_SERVICE_ARGS": shlex.join(common_args),
        "SG_ACTOR_ARGS": shlex.join(["--steps", str(per_actor)] if per_actor is not None else []),
        "SG_ACTORS": str(max(1, opts.actors)),  # numprocs must be >= 1; 0 actors = none autostarted
        "SG_ACTOR_AUTOSTART": "true" if opts.actors > 0 else "false",
        "SG_ACTOR_AUTORESTART": "unexpected" if per_actor is not None else "true",
        "SG_VIEWER_PORT": str(opts.viewer_port),
        "SG_CREDENTIALS_REPLAY": credentials("replay"),
        "SG_CREDENTIALS_LEARNER": credentials("learner"),
        "SG_CREDENTIALS_EVALUATOR": credentials("evaluator"),
        "SG_ACTOR_CREDENTIALS": (
            f"--credentials {actor_prefix.replace('%', '%%')}%(process_num)d.json5"
            if opts.secure
            else ""
        ),
    }


def render_config(template: str, values: dict[str, str]) -> str:
    """The template with every %(ENV_SG_x)s replaced (values escaped for supervisord's
    own %-expansion); supervisord's %(program_name)s and the like stay."""
    missing: set[str] = set()

    def fill(m: re.Match[str]) -> str:
        if m.group(1) not in values:
            missing.add(m.group(1))
            return m.group(0)
        value = values[m.group(1)]
        return value if m.group(1) in RAW_VALUES else value.replace("%", "%%")

    out = _PLACEHOLDER.sub(fill, template)
    if missing:
        raise StackError(f"no value for template placeholder(s) {', '.join(sorted(missing))}")
    return out


def port_in_use(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def rpc(sock: Path) -> Any:
    """An XML-RPC proxy to the supervisord listening on unix socket `sock`."""
    from supervisor.xmlrpc import SupervisorTransport

    return xmlrpc.client.ServerProxy(
        "http://127.0.0.1", transport=SupervisorTransport(None, None, f"unix://{sock}")
    )


def stack_pids(mark: str) -> list[int]:
    """Pids of live processes whose environment carries SG_STACK=`mark` (every process
    supervisord started for one stack, and their children). Linux /proc only."""
    needle = f"{STACK_MARK}={mark}".encode()
    pids = []
    for entry in Path("/proc").iterdir() if Path("/proc").is_dir() else []:
        if not entry.name.isdigit():
            continue
        try:
            if needle in (entry / "environ").read_bytes().split(b"\0"):
                stat = (entry / "stat").read_text()
                if stat.rsplit(")", 1)[1].split()[0] != "Z":  # zombies are dead already
                    pids.append(int(entry.name))
        except OSError:
            continue
    return pids


def _die_with_parent() -> None:
    """In the supervisord child: get SIGTERM if `sguide up` itself dies (Linux prctl)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Stack:
    """One supervisord running the stack of `opts`; `start()`, then `stop()` (or `with`)."""

    def __init__(self, opts: StackOptions) -> None:
        keys.check_chunk(opts.run_id, "run id")
        if opts.actors < 0:
            raise StackError(f"--actors must be >= 0, got {opts.actors}")
        if not 0 < opts.port < 65536:
            raise StackError(f"--port must be in 1..65535, got {opts.port}")
        if opts.steps is not None and opts.steps < 1:
            raise StackError(f"--steps must be >= 1, got {opts.steps}")
        self.opts = opts
        self.run_dir = opts.directory
        try:  # a run begun earlier (by sguide up or sguide train) continues where it stopped
            opts.steps_done = env_steps_done(RunDir(self.run_dir).replay_checkpoint)
        except ReplayCheckpointError as e:
            raise StackError(f"{e}; move it away or pick another --run-id") from None
        self.log_dir = self.run_dir / "logs"
        self.conf = self.run_dir / "supervisord.conf"
        self.socket = socket_path(self.run_dir)
        self.proc: subprocess.Popen | None = None

    # -- start ------------------------------------------------------------------------
    def start(self, timeout: float = 30.0) -> None:
        """Write the config, start supervisord, wait until it answers on its socket."""
        if self.socket.exists() and self._answers():
            raise StackError(
                f"run {self.opts.run_id!r} is already up (supervisord on {self.socket}); "
                f"stop it first, or pick another --run-id"
            )
        if port_in_use(self.opts.port):
            raise StackError(
                f"port {self.opts.port} on 127.0.0.1 is in use (another `sguide up` or "
                f"router?); pick another with --port"
            )
        if not TEMPLATE.is_file():
            raise StackError(f"supervisord template {TEMPLATE} not found")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if self.opts.secure:  # fresh credentials for every start; passwords go to files only
            write_secrets(self.run_dir, self.opts.run_id, self.opts.endpoint, self.opts.actors)
        self.conf.write_text(render_config(TEMPLATE.read_text(), template_values(self.opts)))
        out = (self.log_dir / "supervisord.out").open("wb")
        cmd = [sys.executable, "-m", "supervisor.supervisord", "-n", "-c", str(self.conf)]
        env = {**os.environ, STACK_MARK: self.mark}
        # Own session: a terminal's Ctrl-C reaches only `sguide up`, which stops supervisord
        # in order; supervisord gets SIGTERM should `sguide up` die without doing so.
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform == "linux" else None,
        )
        out.close()
        deadline = time.monotonic() + timeout
        while not self._answers():
            if self.proc.poll() is not None:
                tail = (self.log_dir / "supervisord.out").read_text(errors="replace")[-2000:]
                raise StackError(f"supervisord exited with code {self.proc.returncode}:\n{tail}")
            if time.monotonic() > deadline:
                self.stop()
                raise StackError(
                    f"supervisord did not answer on {self.socket} within {timeout:g} s"
                )
            time.sleep(0.1)

    @property
    def mark(self) -> str:
        return str(self.socket)

    def _answers(self) -> bool:
        try:
            return rpc(self.socket).supervisor.getState()["statename"] == "RUNNING"
        except (OSError, xmlrpc.client.Error):
            return False

    # -- inspect ----------------------------------------------------------------------
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def processes(self) -> list[dict[str, Any]]:
        """supervisord's view: name, group, statename, pid, exitstatus... of every program
        process (the viewer proxy included); [] if supervisord does not answer."""
        try:
            return list(rpc(self.socket).supervisor.getAllProcessInfo())
        except (OSError, xmlrpc.client.Error):
            return []

    def actors_done(self) -> bool:
        """With a step budget: every actor has exited 0 (finished its share)."""
        actors = [p for p in self.processes() if p["group"] == "actor"]
        return bool(actors) and all(
            p["statename"] == "EXITED" and p["exitstatus"] == 0 for p in actors
        )

    # -- stop -------------------------------------------------------------------------
    def stop(self, timeout: float = 120.0) -> list[int]:
        """SIGTERM supervisord (it stops the programs, actors first), wait for it, then kill
        any process of the stack still alive. Returns the pids that had to be killed."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        leftovers = stack_pids(self.mark)
        for pid in leftovers:
            try:
                os.killpg(os.getpgid(pid), signal.SIGKILL)
            except OSError:
                pass
        return leftovers

    def __enter__(self) -> Stack:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()


# ----------------------------------------------------------------------------- foreground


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


# ----------------------------------------------------------------------------- command


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide up",
        description="Train with the whole stack on this machine: a Zenoh router, the replay, the learner,\n"
        "the evaluator and N actors under supervisord (each restarted if it dies). Runs in the\n"
        "foreground with a progress line every few seconds (guided success: the actors' episodes;\n"
        "policy success: the DDPG policy alone); Ctrl-C (or SIGTERM) stops everything and exits 0.\n"
        "Logs and the generated supervisord.conf go to runs/<run-id>/.",
        epilog="Watch from another terminal: sguide status --run-id ID [--connect tcp/127.0.0.1:PORT]\n"
        "Control: supervisorctl -c runs/ID/supervisord.conf status | restart actor:actor_00 | "
        "start viewer-proxy",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--run-id",
        default="default",
        help="run id: keys sg/<run-id>/..., runs/<run-id>/ (default: default)",
    )
    p.add_argument("--run-dir", type=Path, help="run directory (default runs/<run-id>)")
    p.add_argument(
        "--actors", type=int, default=2, help="actor processes (default 2; 0: none here)"
    )
    p.add_argument("--port", type=int, default=7447, help="router port on 127.0.0.1 (default 7447)")
    p.add_argument("--config", help="run config TOML, passed to every service")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="named configuration for every service, after --config and before --set "
        "(paper = the paper's method exactly; authors = the authors' published code; "
        "listed below)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override passed to every service (repeatable)",
    )
    p.add_argument(
        "--steps",
        type=int,
        help="total env-step budget, split over the actors; when every actor "
        "has done its share the stack stops (default: run until Ctrl-C). A killed actor comes "
        "back and does its share again",
    )
    p.add_argument(
        "--router-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="extra endpoint for the router, e.g. tcp/<lan-address>:7447 for other machines",
    )
    p.add_argument(
        "--router-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another machine's router to mesh with (repeatable)",
    )
    p.add_argument(
        "--viewer-port",
        type=int,
        default=9876,
        help="port of the (off by default) Rerun viewer proxy",
    )
    p.add_argument(
        "--secure",
        action="store_true",
        help="authenticate and restrict every service: fresh credentials per role in "
        "runs/<run-id>/secrets/ (mode 0600), router with usrpwd auth and an access-control list "
        "from the key table (see deploy/README.md, Security)",
    )
    p.add_argument(
        "--every", type=float, default=5.0, help="seconds between progress lines (default 5)"
    )
    p.epilog += (
        "\n"
        + describe_presets()
        + (
            "\nA service whose main loop has not moved for up.stuck_s seconds (default 120; "
            "--set up.stuck_s=S, 0: never) is restarted through supervisord; the closing books "
            "count restarts and stuck_restarts."
        )
    )
    return p


def options_from_args(args: argparse.Namespace) -> StackOptions:
    return StackOptions(
        run_id=args.run_id,
        run_dir=args.run_dir,
        port=args.port,
        actors=args.actors,
        config=args.config,
        overrides=preset_overrides(args.preset) + list(args.set),
        steps=args.steps,
        router_listen=list(args.router_listen),
        router_connect=list(args.router_connect),
        viewer_port=args.viewer_port,
        secure=args.secure,
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop = install_shutdown()
    try:
        if not args.every > 0:
            raise StackError(f"--every must be > 0, got {args.every}")
        # a bad file or override fails here, not in every service
        cfg = load_config(args.config, preset_overrides(args.preset) + list(args.set))
        for warning in preset_conflicts(args.preset, list(args.set)):
            print(f"sguide up: {warning}", file=sys.stderr)
        stack = Stack(options_from_args(args))
        opts = stack.opts
        if opts.steps is not None and opts.steps_done >= opts.steps:
            print(
                f"sguide up: run {opts.run_id!r} already has {opts.steps_done} env steps "
                f"(--steps {opts.steps}); nothing to do — give a larger --steps to continue it"
            )
            return 0
        stack.start()
    except (ConfigError, keys.KeyExprError, StackError) as e:
        print(f"sguide up: {e}", file=sys.stderr)
        return 2
    rc = 1
    try:
        rc = watch_until_stopped(stack, stop, args.every, cfg.up.stuck_s)
    finally:
        print("sguide up: stopping (actors, evaluator, learner, replay, router)...", flush=True)
        leftovers = stack.stop()
        if leftovers:
            print(
                f"sguide up: killed {len(leftovers)} process(es) left behind: {leftovers}",
                file=sys.stderr,
            )
        print(f"sguide up: stopped; logs in {os.path.relpath(stack.log_dir)}", flush=True)
        try:  # the run's books, as the last line: what was sent against what was stored
            books = run_books(stack.run_dir)
        except (OSError, ValueError, KeyError) as e:
            books = {"error": f"cannot read the run's books: {e}"}
        run = RunDir(stack.run_dir)
        for what, path in (("policy", run.policy), ("best policy", run.policy_best)):
            if path.is_file():
                rel = os.path.relpath(path)
                print(f"sguide up: {what} {rel} (sguide eval --policy {rel})", flush=True)
        print(json.dumps(books), flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
