"""Running an experiment's jobs: `sguide train` runs (then their held-out evaluation) and
`sguide eval --controller` baselines, `--jobs` at a time, resumable.

A finished run has a done.json (the train command's JSON line); a run with a checkpoint
continues with `sguide train --resume`; a baseline is finished when its eval.json exists. So
a stopped or killed experiment is continued by running the same command. The folder holds a
manifest.json (which experiment, how many env steps) so that another experiment's runs are
never mixed in, and a lock that the runner and the runs it started hold while they live.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from sguide.common.config import TrainConfig
from sguide.common.rundir import RunDir
from sguide.figures import check_finished_run

DONE, HELDOUT, BASELINE, MANIFEST, LOCK = (
    "done.json",
    "heldout.json",
    "eval.json",
    "manifest.json",
    ".lock",
)
CLI = [sys.executable, "-m", "sguide.cli"]
PROGRESS_EVERY_S = 30.0


class ExperimentError(Exception):
    """Bad input or a folder the experiment cannot use; the message names it."""


@dataclass
class Job:
    """One variant × seed: a `sguide train` run in `d`, then its held-out evaluation."""

    variant: str
    seed: int
    d: Path
    flags: list[str]

    def next_command(self, args: argparse.Namespace) -> list[str] | None:
        """The command this run needs next (train, resume, held-out eval), None when done."""
        if not (self.d / DONE).is_file():
            resume = ["--resume"] if RunDir(self.d).trainer_checkpoint.is_file() else []
            return [
                *CLI, "train", "--quiet", "--seed", str(self.seed), "--steps", str(args.steps),
                "--out", str(self.d), *resume, *self.flags,
            ]  # fmt: skip
        if args.heldout_episodes and not (self.d / HELDOUT).is_file():
            return [
                *CLI, "eval", "--policy", str(RunDir(self.d).policy), "--episodes",
                str(args.heldout_episodes), "--seed", str(args.heldout_seed),
                *self.world_flags(),
            ]  # fmt: skip
        return None

    def world_flags(self) -> list[str]:
        """The run's own --world (held-out goals are drawn in the world it trained in)."""
        if "--world" in self.flags:
            i = self.flags.index("--world")
            return self.flags[i : i + 2]
        return []

    def log_name(self, cmd: list[str]) -> str:
        return "train.log" if cmd[3] == "train" else "heldout.log"

    def finished(self, cmd: list[str], log_path: Path) -> None:
        """Record what a successful command produced: done.json, or heldout.json."""
        last = _last_json_line(log_path)
        name = DONE if cmd[3] == "train" else HELDOUT
        _write_json(self.d / name, last if last is not None else {})
        if name == DONE:
            # A finished run is never resumed (its folder holds one --steps), so its replay
            # checkpoint (~100 MB, most of the run's disk) has no use left.
            RunDir(self.d).replay_checkpoint.unlink(missing_ok=True)

    def problem(self, steps: int) -> str | None:
        """Why a finished run cannot be used (None: it can, or it is not finished)."""
        return check_finished_run(self.d, steps) if (self.d / DONE).is_file() else None

    def env_steps_done(self, steps: int) -> int:
        """Env steps this run has behind it (for the ETA): the last episode in metrics.csv."""
        if (self.d / DONE).is_file():
            return steps
        return _last_env_step(self.d / "metrics.csv")


@dataclass
class BaselineJob:
    """A heuristic or planner baseline, evaluated (not trained) on the training's evaluation
    goals (`train.eval_seed`) in `world`, into `d`/eval.json, under the trained runs' preset
    (their crash rule, time-out and controller forms; None: the defaults)."""

    variant: str
    controller: str
    world: str
    episodes: int
    d: Path
    seed: int = 0
    preset: str | None = None

    def next_command(self, args: argparse.Namespace) -> list[str] | None:
        if (self.d / BASELINE).is_file():
            return None
        return [
            *CLI, "eval", "--controller", self.controller, "--world", self.world,
            "--episodes", str(self.episodes), "--seed", str(TrainConfig().eval_seed),
            *(["--preset", self.preset] if self.preset else []),
        ]  # fmt: skip

    def log_name(self, cmd: list[str]) -> str:
        return "eval.log"

    def finished(self, cmd: list[str], log_path: Path) -> None:
        _write_json(self.d / BASELINE, _last_json_line(log_path) or {})

    def problem(self, steps: int) -> str | None:
        path = self.d / BASELINE
        if not path.is_file():
            return None
        try:
            result = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            return f"{BASELINE} is unreadable ({e})"
        if not isinstance(result, dict) or result.get("episodes") != self.episodes:
            return f"{BASELINE} is not an evaluation of {self.episodes} episodes"
        if not all(isinstance(result.get(k), int | float) for k in ("success_rate", "mean_return")):
            return f"{BASELINE} has no success_rate and mean_return"
        return None

    def env_steps_done(self, steps: int) -> int:
        return 0


AnyJob = Job | BaselineJob


def _last_json_line(path: Path) -> dict | None:
    for line in reversed(path.read_text(errors="replace").splitlines()):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                return None
    return None


def _last_env_step(metrics: Path) -> int:
    try:
        tail = metrics.read_bytes()[-400:].decode(errors="replace").strip().splitlines()
        return int(tail[-1].split(",", 1)[0])
    except (OSError, IndexError, ValueError):
        return 0


def _write_json(path: Path, value: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(value, indent=1))
    tmp.replace(path)


def read_json(path: Path) -> dict | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return value if isinstance(value, dict) else None


# ----------------------------------------------------------------------- the folder


def claim_folder(out: Path, experiment: str, steps: int, variants: list[str]) -> None:
    """Make `out` this experiment's folder, or ExperimentError naming why it is not: its
    manifest names another experiment or another step count, or (no manifest) it holds runs
    of variants this experiment does not have."""
    path = out / MANIFEST
    if path.exists():
        manifest = read_json(path)
        if manifest is None:
            raise ExperimentError(f"{path} is unreadable: not this tool's manifest")
        if manifest.get("experiment") != experiment:
            raise ExperimentError(
                f"{out} holds the runs of experiment {manifest.get('experiment')!r} "
                f"({MANIFEST}), not {experiment!r}: choose another --out"
            )
        if manifest.get("steps") != steps:
            raise ExperimentError(
                f"{out} holds runs of {manifest.get('steps')} env steps ({MANIFEST}); this is "
                f"--steps {steps}: choose another --out, or the same --steps"
            )
        return
    if out.is_dir():
        foreign = sorted(
            p.name
            for p in out.iterdir()
            if p.is_dir() and p.name not in variants and any(p.glob("seed*/train.log"))
        )
        if foreign:
            raise ExperimentError(
                f"{out} holds runs of variants {foreign} that experiment {experiment!r} does "
                f"not have (and no {MANIFEST}): choose another --out"
            )
    out.mkdir(parents=True, exist_ok=True)
    _write_json(path, {"experiment": experiment, "steps": steps})


def lock_folder(out: Path) -> int:
    """An exclusive lock on `out` (its fd, inherited by the runs started, so a run orphaned
    by a killed runner still holds it); ExperimentError if another holds it."""
    out.mkdir(parents=True, exist_ok=True)
    fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
        os.close(fd)
        raise ExperimentError(
            f"another sguide experiment (pid {holder or '?'}, or runs it started) is using "
            f"{out}: wait for it or stop it"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode(), 0)
    return fd


def quarantine(d: Path, why: str) -> Path:
    """Move a corrupt run aside (kept for a look, never averaged) so it runs again."""
    k = 1
    while (target := d.with_name(f"{d.name}.corrupt{k}")).exists():
        k += 1
    d.rename(target)
    print(
        f"sguide experiment: {d} is corrupt ({why}); moved to {target.name}, running it again",
        file=sys.stderr,
        flush=True,
    )
    return target


def set_aside_corrupt(jobs: list[AnyJob], steps: int) -> None:
    for job in jobs:
        why = job.problem(steps)
        if why is not None:
            quarantine(job.d, why)


# --------------------------------------------------------------------------- running


def _stop_on_sigterm() -> None:
    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def progress_line(jobs: list[AnyJob], running: int, args, history: deque) -> str:
    """Runs done, running, waiting, and the ETA from the env-step rate over the last few
    minutes (`history` of (time, env steps), appended here): runs differ in speed (the
    depth world's are many times slower), so the rate since the start would mislead."""
    left = [j for j in jobs if j.next_command(args) is not None]
    done = len(jobs) - len(left)
    steps_now = sum(j.env_steps_done(args.steps) for j in jobs)
    total = sum(args.steps for j in jobs if isinstance(j, Job))
    history.append((time.monotonic(), steps_now))
    (t0, s0), (t1, s1) = history[0], history[-1]
    rate = (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0
    eta = f"{(total - steps_now) / rate / 60:.0f} min" if rate > 0 else "?"
    return (
        f"sguide experiment: {done}/{len(jobs)} runs done, {running} running, "
        f"{len(left) - running} waiting; env steps {steps_now}/{total}; ETA {eta}"
    )


def run_jobs(jobs: list[AnyJob], args: argparse.Namespace, lock_fd: int | None = None) -> list:
    """Run every job's commands, `args.jobs` at a time; returns the runs that failed. A run
    that fails to resume (a corrupt checkpoint or files) is moved aside and run again from
    the start, once."""
    pending = [j for j in jobs if j.next_command(args) is not None]
    if len(jobs) > len(pending):
        print(f"sguide experiment: {len(jobs) - len(pending)} runs already done", file=sys.stderr)
    running: list[tuple[AnyJob, list[str], subprocess.Popen, Path]] = []
    failed: list[Path] = []
    restarted: set[Path] = set()
    start, ended, total = time.monotonic(), 0, len(pending)
    history: deque = deque([(start, sum(j.env_steps_done(args.steps) for j in jobs))], maxlen=10)
    last_progress = start
    _stop_on_sigterm()
    try:
        while pending or running:
            while pending and len(running) < args.jobs:
                job = pending.pop(0)
                cmd = job.next_command(args)
                job.d.mkdir(parents=True, exist_ok=True)
                log_path = job.d / job.log_name(cmd)
                with log_path.open("a") as log:
                    fds = (lock_fd,) if lock_fd is not None else ()
                    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, pass_fds=fds)
                running.append((job, cmd, proc, log_path))
            time.sleep(1.0)
            for item in list(running):
                job, cmd, proc, log_path = item
                if proc.poll() is None:
                    continue
                running.remove(item)
                if proc.returncode == 0:
                    job.finished(cmd, log_path)
                    if job.next_command(args) is not None:
                        pending.insert(0, job)  # its held-out evaluation, next
                        continue
                    status = "ok"
                elif "--resume" in cmd and job.d not in restarted:
                    restarted.add(job.d)
                    quarantine(job.d, f"--resume failed, exit {proc.returncode}: {_tail(log_path)}")
                    pending.insert(0, job)
                    continue
                else:
                    failed.append(job.d)
                    status = f"{cmd[3]} FAILED (exit {proc.returncode}, see {log_path})"
                ended += 1
                last_progress = 0.0  # a run ended: say where the experiment stands now
                print(
                    f"[{ended}/{total}] {job.variant} seed {job.seed}: {status} "
                    f"({time.monotonic() - start:.0f}s elapsed)",
                    file=sys.stderr,
                    flush=True,
                )
            now = time.monotonic()
            if now - last_progress >= PROGRESS_EVERY_S and (pending or running):
                last_progress = now
                print(progress_line(jobs, len(running), args, history), file=sys.stderr)
    finally:
        for _, _, proc, _ in running:  # stopped: the runs end too (each resumes later)
            proc.terminate()
        for _, _, proc, _ in running:
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
    return failed


def _tail(log_path: Path) -> str:
    lines = log_path.read_text(errors="replace").strip().splitlines()
    return lines[-1] if lines else "no output"
