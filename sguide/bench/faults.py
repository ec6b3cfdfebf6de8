"""`sguide bench faults --rounds N [--seed S]`: the real stack under SIGKILLs and SIGSTOPs,
then its books.

Starts `sguide up` (real supervisord, real Zenoh on 127.0.0.1, a free port, two actors) and,
for N rounds, either SIGKILLs one of router, replay, learner or an actor, or SIGSTOPs the
replay, the learner or an actor (a hang: the process lives, its loop does not move) and
waits for `sguide up` to find it stuck (``up.stuck_s``, `--stuck-s`) and restart it through
supervisord — which fault, and when (1–4 s after the previous victim is running again),
drawn from a seeded generator. Then it lets the run finish its step budget and reads its
books (`services/books.py`: what the actors sent against what the replay stored; duplicate
rows in the table; the restarts `sguide up` saw and made) and the learner's logs (updates
each restart lost). A stopped service not restarted within `--stuck-s` + STOP_GRACE_S is
sent SIGCONT and the run counts as failed. The reference is the same budget without faults
in the same run (`--reference`, on by default): its wall time, and the ratio of the two.

Last line, JSON: {"rounds", "kills": {"router", "replay", "learner", "actor"}, "stops":
{"replay", "learner", "actor"}, "stuck_s", "stop_restart_s" (each SIGSTOP to its new
process running, s; null: not restarted), "stop_restart_s_max", "chunks_sent",
"chunks_stored", "transitions_lost", "duplicates_stored", "restarts", "stuck_restarts",
"learner_updates_lost", "rounds_done", "completed", "wall_s", "reference_wall_s",
"wall_ratio"}. "completed" needs every round done before the run reached its budget.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
import xmlrpc.client
from pathlib import Path

import numpy as np

from sguide.common.config import UpConfig
from sguide.common.net import free_port
from sguide.services.stack import rpc
from sguide.services.stack_watch import connect_watch, program_name
from sguide.services.supervisor_conf import socket_path

PROGRAMS = ("router", "replay", "learner", "actor")
HANGING = ("replay", "learner", "actor")  # what a round may SIGSTOP (the router has no loop)
STUCK_S = 10.0  # up.stuck_s of the faulted stack (`--stuck-s`)
# Env steps of budget per round: a SIGKILL round takes seconds, a SIGSTOP round waits
# up.stuck_s and the restart (~17 s at stuck_s 10), at this stack's few hundred steps/s.
STEPS_PER_KILL_ROUND = 1500
STEPS_PER_STOP_ROUND = 12000
STOP_GRACE_S = 30.0  # beyond stuck_s: a stopped service not restarted by then is a failure
SMALL = [
    "--set", "replay.min_size=300",
    "--set", "viz.sink=off",
    "--set", "learner.checkpoint_every=1000",
    # Periodic replay checkpoints rarely: the chunk log has to carry the data across kills.
    "--set", "replay_service.checkpoint_every_s=30",
]  # fmt: skip
# "outage:<program>" in a kill list: the program is stopped for this long, then started (a
# SIGKILLed router is back within ~1 s, sooner than actors stop being paced by the limiter
# they last heard, so they send little into that outage; a longer one they send into).
OUTAGE_S = 4.0
LOST = re.compile(r"(\d+) update\(s\) made after that checkpoint are lost")


class UpRun:
    """One `sguide up` in `folder`, its output in up.log; every wait bounded."""

    def __init__(
        self,
        folder: Path,
        steps: int,
        actors: int,
        run_id: str = "faults",
        stuck_s: float | None = None,
        sets: tuple[str, ...] = (),
    ) -> None:
        """`stuck_s`: the stack's up.stuck_s (None: the config's default); `sets`: more
        `section.key=value` overrides of the stack, after SMALL's."""
        self.folder, self.run_id = folder, run_id
        self.stuck_s = stuck_s if stuck_s is not None else UpConfig().stuck_s
        stuck = ["--set", f"up.stuck_s={stuck_s:g}"] if stuck_s is not None else []
        self.log = folder / "up.log"
        self.conf = folder / "runs" / run_id / "supervisord.conf"
        self.rounds_done = 0  # faults made before the run ended
        self.stop_restart_s: list[float | None] = []  # per SIGSTOP: until its new process
        self.port = free_port()
        self._watch: tuple | None = None  # (session, StackWatch) for the services' heartbeats
        cmd = [
            sys.executable, "-m", "sguide.cli", "up", "--run-id", run_id,
            "--actors", str(actors), "--port", str(self.port), "--steps", str(steps),
            "--every", "1", *SMALL, *stuck, *(a for kv in sets for a in ("--set", kv)),
        ]  # fmt: skip
        self.out = self.log.open("w")
        self.started = time.monotonic()
        self.proc = subprocess.Popen(
            cmd, cwd=folder, stdout=self.out, stderr=subprocess.STDOUT, start_new_session=True
        )

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def wait_for_replay(self, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while not re.search(r"\| replay [1-9]", self.text()):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the stack did not start:\n{self.text()[-3000:]}")
            time.sleep(0.2)

    def running(self) -> bool:
        return self.proc.poll() is None

    def programs(self) -> dict[str, tuple[str, int]]:
        """{name: (state, pid)} from supervisord, named as supervisorctl names them
        (actor:actor_NN); {} while it does not answer."""
        try:
            infos = rpc(socket_path(self.conf.parent)).supervisor.getAllProcessInfo()
        except (OSError, xmlrpc.client.Error):
            return {}
        return {program_name(p): (p["statename"], int(p["pid"])) for p in infos}

    def kill(self, name: str, sig: int = signal.SIGKILL) -> int:
        """Send `sig` to program `name` if it is running; its pid if it was, else 0."""
        state, pid = self.programs().get(name, ("", 0))
        if state != "RUNNING" or pid <= 0:
            return 0
        os.kill(pid, sig)
        return pid

    def loop_runs(self, name: str, timeout: float = 120) -> bool:
        """Wait until program `name`'s heartbeats say its main loop runs (a service still
        starting, e.g. restarted by the round before, is not yet mid-run); False if it does
        not within `timeout` s."""
        deadline = time.monotonic() + timeout
        while self.running() and time.monotonic() < deadline:
            if self._watch is None:
                self._watch = connect_watch(f"tcp/127.0.0.1:{self.port}", self.run_id)
            else:
                self._watch[1].update()
                state, pid = self.programs().get(name, ("", 0))
                beats = [b for b in self._watch[1].beats.values() if b.message.pid == pid]
                now = time.monotonic()
                if state == "RUNNING" and any(b.message.running and b.age(now) < 2 for b in beats):
                    return True
            time.sleep(0.2)
        return False

    def hang(self, name: str) -> float | None:
        """SIGSTOP program `name` mid-run (once its loop runs) and wait until supervisord
        runs it again in a new process (`sguide up` found it stuck); the seconds from the
        SIGSTOP, or None: it was not running, or not restarted within stuck_s + STOP_GRACE_S
        (then it is sent SIGCONT)."""
        if not self.loop_runs(name):
            return None
        stopped_at = time.monotonic()
        pid = self.kill(name, signal.SIGSTOP)
        if not pid:
            return None
        # Right after sguide up's SIGKILL supervisord shows the program EXITED for a moment
        # before it starts it again: only a new process ends this wait.
        if self.wait_running(name, pid, self.stuck_s + STOP_GRACE_S, exited_ends=False):
            took = time.monotonic() - stopped_at
            self.stop_restart_s.append(round(took, 1))
            return took
        self.stop_restart_s.append(None)
        try:
            os.kill(pid, signal.SIGCONT)
        except OSError:
            pass
        return None

    def outage(self, name: str, seconds: float) -> bool:
        """Stop program `name` (SIGTERM), wait `seconds`, start it again (returns once it
        runs); True if it was running."""
        if self.programs().get(name, ("", 0))[0] != "RUNNING":
            return False
        supervisor = rpc(socket_path(self.conf.parent)).supervisor
        supervisor.stopProcess(name)
        time.sleep(seconds)
        supervisor.startProcess(name)
        return True

    def wait_running(
        self, name: str, killed_pid: int, timeout: float = 60, exited_ends: bool = True
    ) -> bool:
        """Until supervisord runs `name` again in a new process (or, with `exited_ends`, it
        exited for good): right after the kill it still reports the dead one as RUNNING.
        True once a new process runs."""
        deadline = time.monotonic() + timeout
        while self.running() and time.monotonic() < deadline:
            state, pid = self.programs().get(name, ("", 0))
            if state == "RUNNING" and pid not in (0, killed_pid):
                return True
            if exited_ends and state == "EXITED":
                return False
            time.sleep(0.1)
        return False

    def finish(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGTERM)
            return self.proc.wait(120)
        finally:
            self.out.close()
            self.close_watch()

    def close_watch(self) -> None:
        if self._watch is not None:
            self._watch[1].close()
            self._watch[0].close()
            self._watch = None

    def books(self) -> dict:
        for line in reversed(self.text().strip().splitlines()):
            if line.startswith("{"):
                return json.loads(line)
        return {}


def run_with_kills(
    folder: Path,
    steps: int,
    kills: list[tuple[float, str]],
    actors: int = 2,
    stuck_s: float | None = None,
    sets: tuple[str, ...] = (),
) -> tuple[UpRun, int]:
    """Run `sguide up` and SIGKILL each (delay, program) in turn, each delay counted from
    when the previous victim was running again ("outage:<program>": stopped for OUTAGE_S
    instead, then started; "stop:<program>": SIGSTOPped until `sguide up` restarts it);
    returns the run and its exit code. `stuck_s`: the stack's up.stuck_s (None: the
    config's default); `sets`: more overrides of the stack (UpRun)."""
    run = UpRun(folder, steps, actors, stuck_s=stuck_s, sets=sets)
    try:
        run.wait_for_replay()
        for delay, name in kills:
            time.sleep(delay)
            if not run.running():
                break
            run.rounds_done += 1
            if name.startswith("stop:"):
                took = run.hang(name.removeprefix("stop:"))
                at = time.monotonic() - run.started
                print(
                    f"{name}: restarted by sguide up after {took:.1f}s (at {at:.1f}s)"
                    if took is not None
                    else f"{name}: NOT restarted within {run.stuck_s + STOP_GRACE_S:g}s (at {at:.1f}s)",
                    flush=True,
                )
                continue
            if name.startswith("outage:"):
                if run.outage(name.removeprefix("outage:"), OUTAGE_S):
                    over = time.monotonic() - run.started
                    print(f"{name} for {OUTAGE_S:g}s, over at {over:.1f}s", flush=True)
                continue
            pid = run.kill(name)
            if pid:
                print(f"killed {name} at {time.monotonic() - run.started:.1f}s", flush=True)
                run.wait_running(name, pid)
                print(f"{name} running again at {time.monotonic() - run.started:.1f}s", flush=True)
        rc = run.finish(timeout=600)
    except BaseException:
        run.close_watch()
        if run.running():
            run.proc.send_signal(signal.SIGTERM)
            run.proc.wait(120)
        raise
    return run, rc


def updates_lost(run_dir: Path) -> int:
    log = run_dir / "logs" / "learner.log"
    return sum(int(n) for n in LOST.findall(log.read_text())) if log.exists() else 0


def plan(rounds: int, seed: int, actors: int, hangs: bool = True) -> list[tuple[float, str]]:
    """`rounds` seeded (delay, fault): a SIGKILL of one of PROGRAMS, or with `hangs` also a
    SIGSTOP ("stop:<program>") of one of HANGING, each fault equally likely."""
    faults = [*PROGRAMS, *(f"stop:{p}" for p in HANGING if hangs)]
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(rounds):
        fault = faults[int(rng.integers(len(faults)))]
        if fault.endswith("actor"):
            fault = fault.replace("actor", f"actor:actor_{int(rng.integers(actors)):02d}")
        out.append((float(rng.uniform(1.0, 4.0)), fault))
    return out


def fault_counts(kills: list[tuple[float, str]]) -> tuple[dict[str, int], dict[str, int]]:
    """(SIGKILLs per program, SIGSTOPs per program) of a plan."""
    stops = [n.removeprefix("stop:") for _, n in kills if n.startswith("stop:")]
    killed = [n for _, n in kills if not n.startswith("stop:")]
    kill_counts = {k: sum(1 for n in killed if n.split(":")[0] == k) for k in PROGRAMS}
    stop_counts = {k: sum(1 for n in stops if n.split(":")[0] == k) for k in HANGING}
    return kill_counts, stop_counts


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="sguide bench faults",
        description="SIGKILL router, replay, learner and actors of a real stack at seeded random "
        "times, and SIGSTOP replay, learner and actors (for sguide up to find them stuck and "
        "restart them), then check the run's books (zero lost, zero duplicated, completed).",
    )
    p.add_argument("--rounds", type=int, default=20, help="kills (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of which and when (default 0)")
    p.add_argument("--actors", type=int, default=2, help="actors (default 2)")
    p.add_argument(
        "--steps",
        type=int,
        help=f"env-step budget (default {STEPS_PER_KILL_ROUND} per SIGKILL round and "
        f"{STEPS_PER_STOP_ROUND} per SIGSTOP round, at least 6000)",
    )
    p.add_argument(
        "--hangs",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also SIGSTOP services (default yes; --no-hangs: SIGKILLs only)",
    )
    p.add_argument(
        "--stuck-s",
        type=float,
        default=STUCK_S,
        help=f"up.stuck_s of the stack: how long a stopped service waits to be restarted "
        f"(default {STUCK_S:g})",
    )
    p.add_argument(
        "--reference",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also run the same budget without faults, for the wall-time ratio (default yes)",
    )
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="a config override of both stacks (repeatable), e.g. "
        "replay_service.samples_per_insert=0.25: the learner updates less per env step",
    )
    args = p.parse_args(argv)
    if args.rounds < 0 or args.actors < 1 or not args.stuck_s > 0:
        print(
            "sguide bench faults: --rounds must be >= 0, --actors >= 1 and --stuck-s > 0",
            file=sys.stderr,
        )
        return 2
    kills = plan(args.rounds, args.seed, args.actors, args.hangs)
    counts, stops = fault_counts(kills)
    n_stops = sum(stops.values())
    budget = STEPS_PER_KILL_ROUND * (args.rounds - n_stops) + STEPS_PER_STOP_ROUND * n_stops
    steps = args.steps or max(6000, budget)
    print(
        f"faults: {args.rounds} rounds over {steps} env steps: SIGKILL {counts}, SIGSTOP "
        f"{stops} (up.stuck_s {args.stuck_s:g})",
        flush=True,
    )
    reference_s = None
    with tempfile.TemporaryDirectory(prefix="sguide-faults-") as tmp:
        for name in ("ref", "faults"):
            Path(tmp, name).mkdir()
        if args.reference:
            ref, rc = run_with_kills(
                Path(tmp) / "ref", steps, [], args.actors, args.stuck_s, tuple(args.sets)
            )
            reference_s = time.monotonic() - ref.started
            print(f"reference (no faults): {reference_s:.1f}s, exit {rc}", flush=True)
        run, rc = run_with_kills(
            Path(tmp) / "faults", steps, kills, args.actors, args.stuck_s, tuple(args.sets)
        )
        wall = time.monotonic() - run.started
        books = run.books()
        hangs_caught = None not in run.stop_restart_s
        all_rounds = run.rounds_done == len(kills)
        completed = (
            rc == 0
            and "every actor finished its share" in run.text()
            and hangs_caught
            and all_rounds
        )
        if not all_rounds:
            print(
                f"the run reached its {steps} env steps after {run.rounds_done} of {len(kills)} "
                "rounds: give it more --steps",
                flush=True,
            )
        lost_updates = updates_lost(Path(tmp) / "faults" / "runs" / run.run_id)
    result = {
        "rounds": args.rounds,
        "kills": counts,
        "stops": stops,
        "stuck_s": args.stuck_s,
        "stop_restart_s": run.stop_restart_s,
        "stop_restart_s_max": max(run.stop_restart_s)
        if run.stop_restart_s and hangs_caught
        else None,
        "chunks_sent": books.get("chunks_sent"),
        "chunks_stored": books.get("chunks_stored"),
        "transitions_lost": books.get("transitions_lost"),
        "duplicates_stored": books.get("duplicates_stored"),
        "restarts": books.get("restarts"),
        "stuck_restarts": books.get("stuck_restarts"),
        "learner_updates_lost": lost_updates,
        "rounds_done": run.rounds_done,
        "completed": completed,
        "wall_s": round(wall, 1),
        "reference_wall_s": None if reference_s is None else round(reference_s, 1),
        "wall_ratio": None if reference_s is None else round(wall / reference_s, 2),
    }
    print(
        f"books: sent {result['chunks_sent']} chunks, stored {result['chunks_stored']}, "
        f"lost {result['transitions_lost']} transitions, duplicates {result['duplicates_stored']}, "
        f"restarts {result['restarts']} ({result['stuck_restarts']} of stuck services), "
        f"learner updates lost to restarts {lost_updates}; completed {completed}",
        flush=True,
    )
    print(json.dumps(result), flush=True)
    return 0 if completed else 1
