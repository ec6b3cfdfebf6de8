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
  also carries ``uptime_s``, so a restarted instance is told apart) with a heartbeat beside them, an answer to ``sg/<run>/status/<service>`` queries (the latest
  stats), and the same figures as a status line on stdout every few seconds, so
  supervisord's logs show progress.
- `serve`: the life of a built service (`Service`: connect, run, close) on the bus, the
  same for every service: SIGTERM / SIGINT handler, session, connect, run until stopped,
  close the service, then the session; exit code 0, without the interpreter's teardown.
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

from sguide.common.config import Config, ConfigError, describe_config, load_config
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m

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


def positive(section: str, obj: object, names: Iterable[str], allow_zero: bool = False) -> None:
    """Each named field of a config section must be > 0 (or >= 0)."""
    for name in names:
        value = getattr(obj, name)
        ok = value >= 0 if allow_zero else value > 0
        require(
            ok, f"{section}.{name}", f"must be {'>= 0' if allow_zero else '> 0'}, got {value!r}"
        )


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

    return {s: signal.signal(s, _leave) for s in bus.STOP_SIGNALS}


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


def status_line(values: dict[str, float], fields: Iterable[str]) -> str:
    """``name value`` pairs of the named stats, compactly formatted."""
    parts = []
    for name in fields:
        if name in values:
            v = values[name]
            text = str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:.4g}"
            parts.append(f"{name} {text}")
    return ", ".join(parts)


@dataclass
class PresenceConfig:
    service: str
    instance: str
    stats_every_s: float
    log_every_s: float
    log_fields: tuple[str, ...]


class Presence:
    """A service instance on the bus: liveliness token, stats + heartbeat, status replies,
    stdout status lines. Call `tick` from the service's own loop (it is cheap when nothing
    is due); `close` before the session closes."""

    def __init__(
        self, session: zenoh.Session, run_id: str, pc: PresenceConfig, logger: logging.Logger
    ) -> None:
        self.pc, self.run_id, self.logger = pc, run_id, logger
        self._token = bus.declare_token(session, keys.alive(run_id, pc.service, pc.instance))
        self._stats = bus.declare_publisher(
            session, keys.stats(run_id, pc.service, pc.instance), block=False
        )
        self._heartbeat = bus.declare_publisher(
            session, keys.heartbeat(run_id, pc.service, pc.instance), block=False
        )
        self._status = bus.QueryInbox(session, keys.status(run_id, pc.service))
        self._beat = 0
        self.last: dict[str, float] = {}
        now = self._started = time.monotonic()
        self._next_stats = now
        self._next_log = now + pc.log_every_s

    def _message(self) -> bytes:
        return m.encode(m.StatsMessage(self.pc.service, self.pc.instance, time.time(), self.last))

    def publish(self, values: dict[str, float]) -> None:
        """Send `values` (non-finite ones are left out) and ``uptime_s`` now, with a heartbeat."""
        self.last = {k: float(v) for k, v in values.items() if math.isfinite(float(v))}
        self.last["uptime_s"] = time.monotonic() - self._started
        self._stats.put(self._message())
        self._heartbeat.put(
            m.encode(m.Heartbeat(self.pc.service, self.pc.instance, self._beat, time.time()))
        )
        self._beat += 1

    def log(self, prefix: str = "") -> None:
        self.logger.info("%s%s", prefix, status_line(self.last, self.pc.log_fields))

    def tick(self, values: Callable[[], dict[str, float]]) -> None:
        """Answer status queries; publish stats (and log a status line) when due."""
        while (q := self._status.recv(0)) is not None:
            try:
                q.reply(q.key_expr, self._message())
            finally:
                q.drop()
        now = time.monotonic()
        if now < self._next_stats:
            return
        self._next_stats = now + self.pc.stats_every_s
        self.publish(values())
        if now >= self._next_log:
            self._next_log = now + self.pc.log_every_s
            self.log()

    def close(self) -> None:
        self._status.close()
        self._stats.undeclare()
        self._heartbeat.undeclare()
        self._token.undeclare()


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
    stop = bus.install_shutdown()
    session = open_session_or_stop(cfg, stop, logger)
    if session is None:
        logger.info("stopped before connecting")
        service.close()
        return 0
    try:
        try:
            service.connect(session, stop)
            service.run(stop)
        finally:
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
