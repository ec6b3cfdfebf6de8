"""What several test modules use, in one place (conftest.py makes fixtures of some).

- `free_port()`: a TCP port on 127.0.0.1, free a moment ago (the product's own, re-exported).
- `wait_until(what, condition, timeout)`: poll until `condition()` is true; fail naming
  `what` after `timeout` s. Every wait in the tests is bounded by a deadline on a
  condition, never a sleep that assumes a speed.
- `make_batch`, `make_chunk`: transitions of the stage world's shapes, random values.
- `Stack`: real service processes (`python -m sguide.cli SERVICE`, explicit endpoints on a
  free port, multicast scouting off), their logs, and a client session watching their
  stats; `small_stack_sets` gives the options of a small, quick stack.
- `cpu_burner(seconds)`: one busy process per core, each ending by itself after
  `seconds` (killed earlier when the block ends): behaviour under load.
- `end_process(proc, sig, timeout)`: a test's clean-up of a child process it started:
  whatever still runs gets `sig`, then SIGKILL after `timeout` s, and is reaped.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from sguide.common.config import BusConfig
from sguide.common.net import free_port  # noqa: F401  (re-exported: the tests' one copy)
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import TransitionBatch

REPO = Path(__file__).resolve().parents[1]
OBS_DIM = 124  # the stage world's laser observation
# Generous: a loaded 2-core CI machine may take many seconds to import torch per process.
START_TIMEOUT = 120.0


def wait_until(
    what: str,
    condition: Callable[[], object],
    timeout: float,
    refresh: Callable[[], object] = lambda: None,
    details: Callable[[], str] = lambda: "",
    poll_s: float = 0.05,
) -> None:
    """Call `refresh()` then `condition()` until the condition is true; AssertionError
    naming `what` (with `details()`) after `timeout` s."""
    deadline = time.monotonic() + timeout
    while True:
        refresh()
        if condition():
            return
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}\n{details()}")
        time.sleep(poll_s)


# ----------------------------------------------------------------------------- data


def make_batch(
    n: int = 5, obs_dim: int = OBS_DIM, rng: np.random.Generator | int = 0
) -> TransitionBatch:
    """`n` transitions with random values (`rng`: a generator or a seed)."""
    rng = np.random.default_rng(rng)
    obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    action = rng.standard_normal((n, 2), dtype=np.float32)
    reward = rng.standard_normal(n, dtype=np.float32)
    next_obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    done = (rng.random(n) < 0.3).astype(np.float32)
    return TransitionBatch(
        obs=obs,
        action=action,
        reward=reward,
        next_obs=next_obs,
        done=done,
        discount=(rng.uniform(0.9, 1.0, n) * (1 - done)).astype(np.float32),
        controller=rng.integers(0, 3, n).astype(np.int8),
    )


def make_chunk(
    actor: int, seq: int, n: int, rng: np.random.Generator | int = 0, version: int = 0
) -> m.TransitionChunk:
    """Chunk `seq` of `actor`, `n` random transitions (its first is seq * n)."""
    return m.TransitionChunk(
        actor=actor, seq=seq, first=seq * n, version=version, batch=make_batch(n, rng=rng)
    )


# ----------------------------------------------------------------------------- processes


def end_process(
    proc: subprocess.Popen, sig: int = signal.SIGKILL, timeout: float = 10.0
) -> int | None:
    """Clean-up: if `proc` still runs, send it `sig` (SIGTERM: let it stop in order), wait
    at most `timeout` s, then SIGKILL it and reap it. Returns its exit code (None only if
    even SIGKILL did not end it within 10 s, which then is the test's failure to report)."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                return None
    return proc.returncode


# ----------------------------------------------------------------------------- load


@contextmanager
def cpu_burner(seconds: float, processes: int | None = None) -> Iterator[None]:
    """One busy-looping process per core (or `processes`) for the block, each ending by
    itself after `seconds`; the block starts once all of them run."""
    loop = (
        "import sys, time\n"
        f"end = time.monotonic() + {float(seconds)}\n"
        "print('burning', flush=True)\n"
        "while time.monotonic() < end:\n"
        "    pass\n"
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", loop], stdout=subprocess.PIPE, text=True)
        for _ in range(processes or os.cpu_count() or 1)
    ]
    try:
        for p in procs:
            assert p.stdout is not None and p.stdout.readline().strip() == "burning"
        yield
    finally:
        for p in procs:
            end_process(p)
            if p.stdout is not None:
                p.stdout.close()


class Stack:
    """Service processes of one run, their logs, and a client session watching stats."""

    def __init__(self, tmp_path: Path, port: int) -> None:
        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.run_id = f"t{uuid.uuid4().hex[:8]}"
        self.run_dir = tmp_path / "run"
        self.logs = tmp_path / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.running: set[str] = set()  # started and expected to be running
        self.session = None
        self.stats_inbox: bus.Inbox | None = None
        self.latest: dict[tuple[str, str], dict[str, float]] = {}
        self.history: list[m.StatsMessage] = []

    # -- processes ------------------------------------------------------------------
    def common(self) -> list[str]:
        return ["--connect", self.endpoint, "--run-id", self.run_id, "--run-dir", str(self.run_dir)]

    def start(self, name: str, *args: str) -> subprocess.Popen:
        log = (self.logs / f"{name}.log").open("a")
        proc = subprocess.Popen(
            [sys.executable, "-m", "sguide.cli", *args],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()
        self.procs[name] = proc
        self.running.add(name)
        return proc

    def start_router(self) -> None:
        self.start("router", "router", "--listen", self.endpoint)
        cfg = BusConfig(
            run_id=self.run_id,
            connect=[self.endpoint],
            connect_timeout_ms=int(START_TIMEOUT * 1000),
        )
        self.session_cm = bus.open_session(cfg)
        self.session = self.session_cm.__enter__()
        self.stats_inbox = bus.Inbox.subscribe(self.session, keys.stats(self.run_id), capacity=4096)

    def start_service(self, name: str, service: str, *args: str) -> subprocess.Popen:
        return self.start(name, service, *self.common(), *args)

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 60.0) -> int:
        """Send `sig` and wait at most `timeout` s for the exit code (else kill and fail)."""
        proc = self.procs[name]
        self.running.discard(name)
        if proc.poll() is None:
            proc.send_signal(sig)
        try:
            return proc.wait(timeout)
        except subprocess.TimeoutExpired:
            end_process(proc)
            raise AssertionError(
                f"{name} did not stop within {timeout}s after signal {sig}\n{self.log(name)}"
            ) from None

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text() if path.exists() else ""

    def all_logs(self) -> str:
        return "\n".join(f"===== {n}\n{self.log(n)[-4000:]}" for n in self.procs)

    def close(self) -> None:
        """Kill whatever is left (services first, the router last), close the session."""
        for _name, proc in sorted(self.procs.items(), key=lambda kv: kv[0] == "router"):
            end_process(proc)
        if self.stats_inbox is not None:
            self.stats_inbox.close()
        if self.session is not None:
            self.session_cm.__exit__(None, None, None)

    # -- stats ----------------------------------------------------------------------
    def update(self) -> None:
        if self.stats_inbox is None:  # no router (and so no stats) yet
            return
        for _key, msg in self.stats_inbox.drain_decoded(m.decode_stats, m.Rejects("test")):
            self.latest[(msg.service, msg.id)] = msg.values
            self.history.append(msg)

    def values(self, service: str, id: str = "0") -> dict[str, float]:
        return self.latest.get((service, id), {})

    def restart(self, name: str, service: str, *args: str) -> subprocess.Popen:
        """Start another instance of a service; forget the stats of the one before (the
        new one's come with a smaller uptime than the time since this call)."""
        started = time.monotonic()
        proc = self.start_service(name, service, *args)
        stats_id = ("actor", args[args.index("--id") + 1]) if "--id" in args else (service, "0")
        self.wait_for(
            f"{name}'s first stats",
            lambda: self.values(*stats_id).get("uptime_s", 1e9) < time.monotonic() - started,
        )
        return proc

    def wait_for(
        self, what: str, condition: Callable[[], bool], timeout: float = START_TIMEOUT
    ) -> None:
        """Poll stats until `condition()`; fail with the logs after `timeout` seconds, or
        at once when a service expected to run has exited."""

        def reached() -> bool:
            if condition():
                return True
            for name in self.running:
                if self.procs[name].poll() is not None:
                    raise AssertionError(
                        f"{name} exited ({self.procs[name].returncode}) while waiting "
                        f"for {what}\n{self.all_logs()}"
                    )
            return False

        wait_until(
            what,
            reached,
            timeout,
            refresh=self.update,
            details=lambda: f"latest stats {self.latest}\n{self.all_logs()}",
        )


def small_stack_sets(min_size: int, ratio: float, buffer: float, *extra: str) -> list[str]:
    """--set options of a small, quick stack: no periodic checkpoints, no view, stats at 4 Hz."""
    items = [
        f"replay.min_size={min_size}",
        "replay.capacity=50000",
        f"replay_service.samples_per_insert={ratio}",
        f"replay_service.error_buffer={buffer}",
        "replay_service.checkpoint_every_s=0",
        "learner.checkpoint_every=100000",
        "viz.sink=off",
        *extra,
    ]
    items += [f"{section}.stats_every_s=0.25" for section in ("replay_service", "learner", "actor")]
    return [arg for item in items for arg in ("--set", item)]


def kill_stack(mark: str) -> None:
    """SIGKILL whatever a `sguide up` stack (marked SG_STACK=`mark`) left running, with
    each process's group (children such as a viewer's binary)."""
    from sguide.services.stack import stack_pids

    for pid in stack_pids(mark):
        try:
            os.killpg(os.getpgid(pid), signal.SIGKILL)
        except OSError:
            pass
