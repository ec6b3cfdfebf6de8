"""Plumbing the Zenoh services (`sguide replay | learner | actor`) share.

- The common command-line options (`add_common_args`) and how they become a Config and a
  run directory (`load_service_config`): ``--config FILE``, ``--run-id ID`` (= bus.run_id),
  ``--connect ENDPOINT`` (repeatable, replaces bus.connect), ``--run-dir DIR`` (default
  ``runs/<run-id>``), ``--credentials FILE`` (= bus.credentials: the role's Zenoh client
  config of a secure run), ``--set section.key=value`` (repeatable). Explicit flags win over
  ``--set``. Any problem is a ConfigError: the service prints it and exits 2.
- `open_session_or_stop`: open the session while SIGTERM / SIGINT stay honoured (a client
  waits for its router, so start order does not matter, and a stop during that wait still
  exits 0).
- `Presence`: one service instance on the bus: its liveliness token
  ``sg/<run>/alive/<service>/<id>``, its stats ``sg/<run>/stats/<service>/<id>`` (a
  StatsMessage about once a second, DROP congestion: stats may be lost, never block; each
  also carries ``uptime_s``, so a restarted instance is told apart, and the service's
  experience fingerprint; the first, every ANNOUNCE_EVERY-th and every status reply also
  the experience's values), an answer to ``sg/<run>/status/<service>`` queries (the latest
  stats), and the same figures as a status line on stdout every few seconds, so
  supervisord's logs show progress. Its `tick`, called from the service's main loop, marks
  that the loop moved (and pings systemd's watchdog: services/sdnotify.py); a heartbeat on
  ``sg/<run>/heartbeat/<service>/<id>``, sent every stats interval by one thread per
  process, says how long ago that was: a loop that hangs shows as a growing loop age, a
  stopped process as heartbeats that stop (`sguide status`, `sguide up`).
- `ExperienceGate` and `Announcements`: refusing what another experience made
  (common/experience.py), and naming the fields it differs in.
- `serve`: the life of a built service (`Service`: connect, run, close) on the bus, the
  same for every service: SIGTERM / SIGINT handler, session, connect, run until stopped,
  close the service, then the session; exit code 0, without the interpreter's teardown.
  Between connect and close its heartbeats say its loop runs (before and after, a still
  loop is a starting or closing one, not a stuck one), and under systemd it notifies
  READY=1 after connecting and STOPPING=1 before closing (services/sdnotify.py).
- `run_guarded`: a service's main; until `serve` takes over, SIGTERM / SIGINT end the
  process at once with exit code 0 (nothing is on the bus or unsaved yet).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn, Protocol, TypeVar

import numpy as np
import zenoh

from sguide.common import processes
from sguide.common.config import Config, ConfigError, describe_config, load_config
from sguide.common.experience import Experience, differences
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.services import sdnotify

LOG_FORMAT = "%(asctime)s %(name)s: %(message)s"


def add_common_args(p: argparse.ArgumentParser) -> None:
    """The options every service takes."""
    p.add_argument("--config", type=Path, metavar="FILE", help="run config TOML (common.config)")
    p.add_argument(
        "--run-id", metavar="ID", help="run id (= bus.run_id): every key lives under sg/<run-id>/"
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; replaces bus.connect)",
    )
    p.add_argument(
        "--run-dir", type=Path, metavar="DIR", help="run directory (default runs/<run-id>)"
    )
    add_credentials_arg(p)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override, e.g. replay.min_size=500 (repeatable)",
    )


def add_credentials_arg(p: argparse.ArgumentParser) -> None:
    """``--credentials FILE`` (= bus.credentials): this role's Zenoh client config."""
    p.add_argument(
        "--credentials",
        metavar="FILE",
        help="Zenoh client config (JSON5) with this role's user and password, e.g. "
        "runs/<run-id>/secrets/learner.json5 of `sguide up --secure` (= bus.credentials)",
    )


def parser(prog: str, description: str) -> argparse.ArgumentParser:
    """An argparse parser with the common options and the config fields in its epilog."""
    p = argparse.ArgumentParser(
        prog=prog,
        description=description,
        epilog="Config sections and fields (use --set SECTION.KEY=VALUE):\n" + describe_config(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_common_args(p)
    return p


def load_service_config(
    args: argparse.Namespace, overrides: Iterable[str] = ()
) -> tuple[Config, Path]:
    """(config, run directory) from the common options; `overrides` come after --set."""
    cfg = load_config(args.config, [*args.set, *overrides])
    if args.run_id is not None:
        cfg.bus.run_id = args.run_id
    if args.connect:
        cfg.bus.connect = list(args.connect)
    if args.credentials is not None:
        cfg.bus.credentials = args.credentials
    try:
        keys.check_chunk(cfg.bus.run_id, "run id")
    except keys.KeyExprError as e:
        raise ConfigError(f"bus.run_id: {e}") from None
    try:
        bus.bus_zenoh_config(cfg.bus)
    except ValueError as e:
        raise ConfigError(f"bus: {e}") from None
    run_dir = args.run_dir if args.run_dir is not None else Path("runs") / cfg.bus.run_id
    return cfg, Path(run_dir)


def require(condition: bool, where: str, problem: str) -> None:
    """ConfigError('<where> <problem>') unless `condition`."""
    if not condition:
        raise ConfigError(f"{where} {problem}")


def setup_logging(name: str) -> logging.Logger:
    """Log lines (status lines, dropped messages) to stdout, timestamped."""
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT, stream=sys.stdout, force=True)
    return logging.getLogger(name)


def open_session_or_stop(
    cfg: Config, stop: threading.Event, logger: logging.Logger
) -> zenoh.Session | None:
    """Open the session in a helper thread; None if a stop came first (the caller then
    leaves with `exit_now`: the abandoned open cannot be cancelled). Raises what open raised."""
    result: dict[str, object] = {}

    def _open() -> None:
        try:
            result["session"] = bus.open_bus_session(cfg.bus)
        except Exception as e:  # re-raised in the caller's thread
            result["error"] = e

    opener = threading.Thread(target=_open, name="zenoh-open", daemon=True)
    opener.start()
    logger.info("connecting to %s (run %s)", ", ".join(cfg.bus.connect) or "peers", cfg.bus.run_id)
    while opener.is_alive():
        if stop.wait(0.1):
            return None
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    return result["session"]  # type: ignore[return-value]


def exit_now(code: int) -> NoReturn:
    """Flush stdout / stderr and end the process at once, skipping the interpreter's
    teardown (see `serve`; a zenoh.open still waiting for its router would hang it too)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, RuntimeError, ValueError):  # closed, or called mid-write by a signal
            pass
    os._exit(code)


def leave_on_stop() -> dict[int, Any]:
    """SIGTERM / SIGINT end the process at once with exit code 0: for a service still
    building its parts (importing torch, loading a checkpoint), which has nothing to save
    yet. `serve` replaces this with its stop event. Returns the handlers it replaced."""

    def _leave(_signum: int, _frame: Any) -> None:
        exit_now(0)

    return {s: signal.signal(s, _leave) for s in processes.STOP_SIGNALS}


class RateMeter:
    """Per-second rate of a growing counter between successive readings."""

    def __init__(self) -> None:
        self._t = time.monotonic()
        self._v = 0.0
        self._first = True

    def __call__(self, value: float) -> float:
        now = time.monotonic()
        if self._first:  # the first reading only sets the origin
            self._first, self._t, self._v = False, now, float(value)
            return 0.0
        dt = max(1e-9, now - self._t)
        rate = (float(value) - self._v) / dt
        self._t, self._v = now, float(value)
        return rate


class RecentDelays:
    """Delays (seconds) seen in the last `window_s` seconds, summed up as p50 / p99 in ms
    (the replay's insert-to-first-sample time, an actor's weight delivery time)."""

    def __init__(self, window_s: float, limit: int = 100_000) -> None:
        self.window_s = float(window_s)
        self._seen: deque[tuple[float, float]] = deque(maxlen=limit)  # (monotonic time, delay)

    def add(self, now: float, delays: Iterable[float]) -> None:
        self._seen.extend((now, float(d)) for d in delays)

    def percentiles_ms(self, name: str, now: float) -> dict[str, float]:
        """{"<name>_p50_ms", "<name>_p99_ms"} of the delays seen since `now` - window_s;
        empty if none. Safe beside `add` in another thread."""
        while self._seen and self._seen[0][0] < now - self.window_s:
            self._seen.popleft()
        seen = list(self._seen)  # one C-level copy: no Python-level iteration of a deque that grows
        if not seen:
            return {}
        p50, p99 = np.percentile([d for _t, d in seen], [50, 99]) * 1000
        return {f"{name}_p50_ms": float(p50), f"{name}_p99_ms": float(p99)}


def wait_until(
    done: Callable[[], bool],
    timeout: float,
    stop: threading.Event | None = None,
    idle: Callable[[], None] | None = None,
) -> bool:
    """Wait up to `timeout` s, calling `idle` now and then, until `done()` (True) or a stop
    (False)."""
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
            return False
        if idle is not None:
            idle()
        time.sleep(0.02)
    return True


def status_line(values: dict[str, float], fields: Iterable[str]) -> str:
    """``name value`` pairs of the named stats, compactly formatted."""
    parts = []
    for name in fields:
        if name in values:
            v = values[name]
            text = str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:.4g}"
            parts.append(f"{name} {text}")
    return ", ".join(parts)


ANNOUNCE_EVERY = 10  # stats messages between two that carry the experience's values
HEARTBEAT_TICK_S = 0.05  # how often the heartbeat thread looks for a heartbeat due


@dataclass
class PresenceConfig:
    service: str  # one of messages.SERVICES
    instance: str
    stats_every_s: float  # also the heartbeat interval
    log_every_s: float
    log_fields: tuple[str, ...]
    experience: Experience | None = None  # what the service makes and reads (its config's)


class Presence:
    """A service instance on the bus: liveliness token, stats, heartbeats, status replies,
    stdout status lines. Call `tick` from the service's own loop (it is cheap when nothing
    is due): it marks that the loop moved. `close` before the session closes."""

    def __init__(
        self, session: zenoh.Session, run_id: str, pc: PresenceConfig, logger: logging.Logger
    ) -> None:
        self.pc, self.run_id, self.logger = pc, run_id, logger
        self.fingerprint = pc.experience.fingerprint if pc.experience is not None else ""
        self._token = bus.declare_token(session, keys.alive(run_id, pc.service, pc.instance))
        self._stats = bus.declare_publisher(
            session, keys.stats(run_id, pc.service, pc.instance), block=False
        )
        self._heartbeat = bus.declare_publisher(
            session, keys.heartbeat(run_id, pc.service, pc.instance), block=False
        )
        self._status = bus.QueryInbox(session, keys.status(run_id, pc.service))
        self._published = 0  # stats messages sent
        self.last: dict[str, float] = {}
        now = self._started = time.monotonic()
        self._next_stats = now
        self._next_log = now + pc.log_every_s
        self.moved = now  # when the service's loop last called `tick`
        self._beat_lock = threading.Lock()  # the heartbeat thread against `close`
        self._beats = 0
        self._next_beat = now
        self._closed = False
        self._notifier = sdnotify.notifier()
        HEARTBEATS.join(self)

    def _message(self, announce: bool) -> bytes:
        experience = self.pc.experience
        return m.encode(
            m.StatsMessage(
                self.pc.service,
                self.pc.instance,
                time.time(),
                self.last,
                fingerprint=self.fingerprint,
                experience=experience.values if announce and experience is not None else {},
            )
        )

    def publish(self, values: dict[str, float]) -> None:
        """Send `values` (non-finite ones are left out) and ``uptime_s`` now."""
        self.last = {k: float(v) for k, v in values.items() if math.isfinite(float(v))}
        self.last["uptime_s"] = time.monotonic() - self._started
        self._stats.put(self._message(self._published % ANNOUNCE_EVERY == 0))
        self._published += 1

    def log(self, prefix: str = "") -> None:
        self.logger.info("%s%s", prefix, status_line(self.last, self.pc.log_fields))

    def tick(self, values: Callable[[], dict[str, float]]) -> None:
        """The loop moved: answer status queries; publish stats (and log a status line) when
        due; ping systemd's watchdog when due."""
        now = self.moved = time.monotonic()
        self._notifier.ping(now)
        while (q := self._status.recv(0)) is not None:
            try:
                q.reply(q.key_expr, self._message(announce=True))
            finally:
                q.drop()
        if now < self._next_stats:
            return
        self._next_stats = now + self.pc.stats_every_s
        self.publish(values())
        if now >= self._next_log:
            self._next_log = now + self.pc.log_every_s
            self.log()

    def heartbeat(self, now: float) -> None:
        """Send a heartbeat if one is due (the heartbeat thread calls it)."""
        with self._beat_lock:
            if self._closed or now < self._next_beat:
                return
            self._next_beat = now + self.pc.stats_every_s
            beat = m.Heartbeat(
                self.pc.service,
                self.pc.instance,
                self._beats,
                time.time(),
                loop_age_s=max(0.0, now - max(self.moved, HEARTBEATS.loop_started)),
                every_s=self.pc.stats_every_s,
                pid=os.getpid(),
                fingerprint=self.fingerprint,
                running=HEARTBEATS.loop_running.is_set(),
            )
            self._heartbeat.put(m.encode(beat))
            self._beats += 1

    def close(self) -> None:
        HEARTBEATS.leave(self)
        with self._beat_lock:
            self._closed = True
        self._status.close()
        self._stats.undeclare()
        self._heartbeat.undeclare()
        self._token.undeclare()


class Heartbeats:
    """One thread per process sends the heartbeats of every open Presence in it (a load
    actor group holds many): a thread of its own, so heartbeats go on while a service's loop
    hangs, and stop only with the process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._members: list[Presence] = []
        self._thread: threading.Thread | None = None
        # Set while the process's service runs its main loop (`serve`: after connecting,
        # until it closes); heartbeats say so, and only then is a still loop a stuck one.
        self.loop_running = threading.Event()
        # When the main loop began (monotonic): a loop's age counts from it at the earliest,
        # so the time `connect` spent after its last tick (building an env, a policy: seconds
        # on a loaded machine) is not taken for a still loop.
        self.loop_started = 0.0

    def start_loop(self) -> None:
        """The process's service enters its main loop."""
        self.loop_started = time.monotonic()
        self.loop_running.set()

    def stop_loop(self) -> None:
        """The process's service has left its main loop."""
        self.loop_running.clear()

    def join(self, presence: Presence) -> None:
        with self._lock:
            self._members.append(presence)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="heartbeats", daemon=True)
                self._thread.start()

    def leave(self, presence: Presence) -> None:
        with self._lock:
            if presence in self._members:
                self._members.remove(presence)

    def _run(self) -> None:
        while True:
            with self._lock:
                members = list(self._members)
            now = time.monotonic()
            for presence in members:
                try:
                    presence.heartbeat(now)
                except (zenoh.ZError, m.MessageError) as e:  # a closing session: not fatal
                    presence.logger.debug("heartbeat not sent: %s", e)
            time.sleep(HEARTBEAT_TICK_S)


HEARTBEATS = Heartbeats()


class Announcements:
    """The experience values other services announce in their stats (`Presence`), by
    fingerprint: what a refusing service needs to name the fields that differ. `update`
    from the service's loop (cheap when nothing came); `close` before the session."""

    def __init__(self, session: zenoh.Session, run_id: str, service: str | None = None) -> None:
        key = keys.stats(run_id, service) if service is not None else keys.stats(run_id)
        self._inbox = bus.Inbox.subscribe(session, key, capacity=64, latest_only=True)
        self.rejects = m.Rejects("announcements")
        self._values: dict[str, dict[str, str]] = {}

    def update(self) -> None:
        for _key, msg in self._inbox.drain_decoded(m.decode_stats, self.rejects):
            if msg.fingerprint and msg.experience:
                self._values[msg.fingerprint] = msg.experience

    def values(self, fingerprint: str) -> dict[str, str] | None:
        """The values announced with `fingerprint`; None if none was heard (yet)."""
        return self._values.get(fingerprint)

    def close(self) -> None:
        self._inbox.close()


class ExperienceGate:
    """Admits what this service's experience made, refuses the rest: a message whose
    fingerprint differs from `mine` (one without a fingerprint is from before the field, and
    admitted). Each refusal is counted; one log line per sender and fingerprint names the
    fields that differ (once the sender's values are known: with the message, or announced
    in its stats; until then the line names the fingerprints, and a second one follows
    when they are heard)."""

    def __init__(self, mine: Experience, what: str, logger: logging.Logger) -> None:
        self.mine, self.what, self.logger = mine, what, logger
        self.refused = 0
        self._told: dict[tuple[str, str], bool] = {}  # (sender, fingerprint): fields named

    def admit(self, fingerprint: str, sender: str, theirs: dict[str, str] | None = None) -> bool:
        if not fingerprint or fingerprint == self.mine.fingerprint:
            return True
        self.refused += 1
        told = self._told.get((sender, fingerprint))
        if told is None or (not told and theirs):
            self._told[(sender, fingerprint)] = bool(theirs)
            self.logger.warning("%s", self.refusal(fingerprint, sender, theirs))
        return False

    def refusal(self, fingerprint: str, sender: str, theirs: dict[str, str] | None) -> str:
        """The log line of a refusal."""
        head = (
            f"refused {self.what} from {sender}: made with other experience (fingerprint "
            f"{fingerprint}, mine {self.mine.fingerprint})"
        )
        if not theirs:
            return f"{head}; which fields differ is logged once it announces them"
        return f"{head}; fields that differ: {'; '.join(differences(self.mine.values, theirs))}"


T = TypeVar("T")


def construct(build: Callable[[], T]) -> T:
    """`build()`, with a ValueError (a bad world, table or learner setting) turned into a
    ConfigError: services build their parts from config before connecting."""
    try:
        return build()
    except ConfigError:
        raise
    except ValueError as e:
        raise ConfigError(str(e)) from None


class Service(Protocol):
    """What `serve` drives: a service built from config, not yet on the bus."""

    def connect(self, session: zenoh.Session, stop: threading.Event) -> None:
        """Declare its publishers, subscribers and queryables (may wait, honouring `stop`)."""

    def run(self, stop: threading.Event) -> None:
        """Work until `stop` is set (or the service's own end, e.g. --steps)."""

    def close(self) -> None:
        """Final stats and checkpoints, undeclare everything; safe after a partial connect
        or none at all."""


def serve(cfg: Config, service: Service, logger: logging.Logger) -> int:
    """Put `service` on the bus until SIGTERM / SIGINT (or its own end): open the session
    (waiting for the router while still honouring a stop), connect, run, and close the
    service, then the session, even when one of them raised (then the error propagates).
    Returns 0 after a clean stop; the `sguide` command then ends a service process at once
    (`exit_now`), skipping the interpreter's teardown."""
    stop = processes.install_shutdown()
    session = open_session_or_stop(cfg, stop, logger)
    if session is None:
        logger.info("stopped before connecting")
        service.close()
        return 0
    notifier = sdnotify.notifier()
    try:
        try:
            service.connect(session, stop)
            notifier.ready()  # systemd (Type=notify): started; the watchdog counts from here
            HEARTBEATS.start_loop()
            service.run(stop)
        finally:
            HEARTBEATS.stop_loop()
            notifier.stopping()
            service.close()
    finally:
        session.close()
    logger.info("stopped")
    return 0


def run_guarded(prog: str, body: Callable[[], int]) -> int:
    """Run a service body; a ConfigError (also one raised while starting) exits 2 with its
    message on stderr, a Zenoh error (e.g. no router within bus.connect_timeout_ms) exits 1.
    A stop before `serve` installs its handler ends the process at once (`leave_on_stop`)."""
    previous = leave_on_stop()
    try:
        return body()
    except ConfigError as e:
        print(f"{prog}: {e}", file=sys.stderr, flush=True)
        return 2
    except zenoh.ZError as e:
        print(f"{prog}: zenoh: {e}", file=sys.stderr, flush=True)
        return 1
    finally:  # a body that returns (an error) leaves the caller's handlers as they were
        for s, handler in previous.items():
            signal.signal(s, handler)
