"""`Stack`: one supervisord running a stack (services/supervisor_conf.py), as a library:
`start()` writes the config and waits until supervisord answers on its socket, `processes()`
is its view of the programs, `stop()` stops them (actors first) and kills whatever of the
stack is left (every process it started carries SG_STACK in its environment: `stack_pids`).
`sguide up` (services/up.py), ``sguide bench system`` and the tests use it.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path
from typing import Any

from sguide.common.rundir import RunDir
from sguide.common.transport import keys
from sguide.services.replay.checkpoint import ReplayCheckpointError, env_steps_done
from sguide.services.secure import write_secrets
from sguide.services.supervisor_conf import (
    TEMPLATE,
    StackError,
    StackOptions,
    render_config,
    socket_path,
    template_values,
)

STACK_MARK = "SG_STACK"  # environment variable every process of a stack inherits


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
