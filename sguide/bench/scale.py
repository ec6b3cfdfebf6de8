"""`sguide bench scale --actors 8,16,32,64 --rate 50`: the stack as load actors are added.

For each actor count N, on a free loopback port in a temporary run directory: `sguide
router`, `sguide replay`, `sguide learner` and N load actors (`sguide actor --load RATE
--recording FILE --count K`, services/load_actor.py: a real run's transitions at RATE env
steps/s, through the actors' own outbox, transport and limiter pacing), K = `--per-process`
of them in each process. Once every actor is alive
and the learner updates (and `SETTLE_S` more), over a window of `--seconds`:

- ``ingest_per_s``: transitions/s the replay inserted (its stats' counter, sender times);
  the reference is the offered load N x RATE, ``ingest_ratio`` = ingest / offered;
- ``insert_to_sample_p50_ms`` / ``_p99_ms``: from a transition's insert to the learner's
  first sample of it (the replay's stats, services/replay/latency.py);
- ``weight_p99_ms``: the learner's weight broadcast to all actors: the largest of the
  actors' p99 delays from the learner's send to arrival (services/actor/transport.py);
- ``router_cpu``: the router process's CPU seconds per second (1.0 = one core).

Then the actors are stopped first (each delivers its outbox, for up to `DRAIN_S`), the
learner, the replay (its checkpoint) and the router, and the run's books
(services/books.py) give ``chunks_lost`` and ``transitions_lost`` (sent - stored - parked,
must be 0); ``chunks_parked`` counts the chunks still in the actors' outbox folders after
that and not stored (not lost: the next process of the id delivers them first).

The recording is `--recording FILE` (a replay checkpoint of a real run), or one made first
by ``sguide train --steps 3000`` in the temporary directory. The learner samples at
`--samples-per-insert` (default 0.1 updates per transition, so that the data, not the one
learner, is what grows with N).

Last line, JSON: a map from actor count to its figures, ``{"8": {"rate", "offered_per_s",
"ingest_per_s", "ingest_ratio", "chunks_lost", "transitions_lost",
"insert_to_sample_p50_ms", "insert_to_sample_p99_ms", "weight_p99_ms", "router_cpu",
"learner_updates_per_s", "chunks_parked", "per_process", "samples_per_insert", "seconds",
"overrides"}, "16": {...}, ...}``.
``--set actor.throttle=false`` takes the limiter's pacing away: then the data path (actors,
router, replay) is measured instead of the learner, which the paced ingest follows.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sguide.common.net import free_port

SETTLE_S = 5.0  # after the learner's first update: every actor's weights and pacing settle
STOP_S = 60.0  # longest clean stop of one process (an actor delivering its outbox)
DRAIN_S = 45.0  # an actor's wait for its outbox's acknowledgements on SIGTERM (actor.drain_s)


class Processes:
    """`sguide` service processes of one measurement, each with its log; stopped in order."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        with (self.folder / f"{name}.log").open("w") as log:
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", "sguide.cli", *args],
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
        return self.procs[name]

    def failed(self) -> str | None:
        """A process that exited while it should run, with its log's tail."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                tail = (self.folder / f"{name}.log").read_text(errors="replace")[-1500:]
                return f"{name} exited ({p.returncode}):\n{tail}"
        return None

    def stop(self, names: list[str]) -> None:
        """SIGTERM all of `names` at once, wait for each (SIGKILL after STOP_S)."""
        for name in names:
            if self.procs[name].poll() is None:
                self.procs[name].send_signal(signal.SIGTERM)
        for name in names:
            p = self.procs.pop(name)
            try:
                p.wait(STOP_S)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of process `pid` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def make_recording(folder: Path, steps: int) -> Path:
    """A replay checkpoint of a real one-process run of `steps` env steps."""
    from sguide.common.rundir import RunDir

    out = folder / "recorded"
    cmd = [sys.executable, "-m", "sguide.cli", "train", "--steps", str(steps), "--out", str(out),
           "--quiet", "--set", "viz.sink=off", "--set", "train.eval_episodes=1"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise RuntimeError(f"recording run failed ({done.returncode}):\n{done.stdout[-2000:]}")
    return RunDir(out).replay_checkpoint


def _newest(watch, service: str) -> dict[str, tuple[float, dict]]:
    """{id: (sender time, values)} of the newest stats of each instance of `service`."""
    seen = watch.seen.items()
    return {i: (s.message.time, s.message.values) for (svc, i), s in seen if svc == service}


def _wait(watch, procs: Processes, seconds: float, until=None) -> bool:
    """Update `watch` for up to `seconds` (until `until(snapshot)` if given); RuntimeError
    if a process exits. True if `until` was reached."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        watch.update()
        if (why := procs.failed()) is not None:
            raise RuntimeError(why)
        if until is not None and until(watch.snapshot()):
            return True
        time.sleep(0.2)
    watch.update()
    return until is None


def measure(
    n: int,
    rate: float,
    seconds: float,
    warmup: float,
    recording: Path,
    folder: Path,
    ratio: float,
    overrides: list[str],
    per_process: int,
) -> dict[str, float]:
    """One actor count: start, warm up, measure, stop (always), read the books."""
    from sguide.services.books import run_books
    from sguide.services.stack_watch import connect_watch

    folder.mkdir()
    endpoint, run_id, run_dir = f"tcp/127.0.0.1:{free_port()}", f"scale{n}", folder / "run"
    common = ["--connect", endpoint, "--run-id", run_id, "--run-dir", str(run_dir)]
    for item in (
        "viz.sink=off",
        "replay_service.checkpoint_every_s=0",
        f"replay_service.samples_per_insert={ratio}",
        "learner.checkpoint_every=1000000",
        *overrides,
    ):
        common += ["--set", item]
    procs = Processes(folder)
    opened = None
    try:
        router = procs.start("router", "router", "--listen", endpoint)
        procs.start("replay", "replay", *common)
        procs.start("learner", "learner", *common)
        actors = []
        load = ["--load", str(rate), "--recording", str(recording)]
        for first in range(0, n, per_process):
            count = min(per_process, n - first)
            actors.append(f"actors{first:03d}-{first + count - 1:03d}")
            procs.start(actors[-1], "actor", "--id", str(first), "--count", str(count),
                        *load, *common, "--set", f"actor.drain_s={DRAIN_S}")  # fmt: skip
        deadline = time.monotonic() + warmup
        while opened is None and time.monotonic() < deadline:
            opened = connect_watch(endpoint, run_id)
        if opened is None:
            raise RuntimeError(f"the router did not answer; logs in {folder}")
        watch = opened[1]

        def warm(s: dict) -> bool:
            return s["actors_alive"] == n and (s["learner_step"] or 0) > 0

        if not _wait(watch, procs, max(0.0, deadline - time.monotonic()), warm):
            s = watch.snapshot()
            raise RuntimeError(
                f"{n} actors: not warm within {warmup:g} s (actors {s['actors_alive']}, "
                f"learner {s['learner_step']}); logs in {folder}"
            )
        _wait(watch, procs, SETTLE_S)
        (t0, replay0), cpu0 = _newest(watch, "replay")["0"], cpu_seconds(router.pid)
        learner0 = _newest(watch, "learner")["0"]
        wall0 = time.monotonic()
        _wait(watch, procs, seconds)
        (t1, replay1), cpu1 = _newest(watch, "replay")["0"], cpu_seconds(router.pid)
        learner1 = _newest(watch, "learner")["0"]
        router_cpu = (cpu1 - cpu0) / (time.monotonic() - wall0)
        weight_p99 = [v.get("weight_delay_p99_ms") for _t, v in _newest(watch, "actor").values()]
        procs.stop(actors)  # first: each delivers its outbox before it exits
        procs.stop(["learner", "replay", "router"])
    finally:
        if opened is not None:
            opened[1].close()
            opened[0].close()
        procs.kill_all()
    books = run_books(run_dir)
    ingest = (replay1["inserted"] - replay0["inserted"]) / (t1 - t0)
    known = [w for w in weight_p99 if w is not None]
    return {
        "rate": rate,
        "offered_per_s": n * rate,
        "ingest_per_s": round(ingest, 1),
        "ingest_ratio": round(ingest / (n * rate), 3),
        "chunks_lost": books["chunks_sent"] - books["chunks_stored"] - books["chunks_pending"],
        "transitions_lost": books["transitions_lost"],
        "insert_to_sample_p50_ms": _round(replay1.get("insert_to_sample_p50_ms")),
        "insert_to_sample_p99_ms": _round(replay1.get("insert_to_sample_p99_ms")),
        "weight_p99_ms": _round(max(known)) if len(known) == n else None,
        "router_cpu": round(router_cpu, 3),
        "chunks_parked": books["chunks_pending"],
        "learner_updates_per_s": round(
            (learner1[1]["step"] - learner0[1]["step"]) / (learner1[0] - learner0[0]), 1
        ),
    }


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 1)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide bench scale",
        description="The stack (router, replay, learner) under N load actors for each N: ingest "
        "against the offered load, chunks lost, insert-to-sample and weight-delivery latency, "
        "router CPU.",
    )
    p.add_argument(
        "--actors", default="8,16,32,64", help="actor counts, comma-separated (default 8,16,32,64)"
    )
    p.add_argument(
        "--rate", type=float, default=50.0, help="env steps/s of each load actor (default 50)"
    )
    p.add_argument("--seconds", type=float, default=20.0, help="window per count (default 20)")
    p.add_argument(
        "--warmup", type=float, default=240.0, help="longest start-up per count (default 240)"
    )
    p.add_argument(
        "--samples-per-insert",
        type=float,
        default=0.1,
        help="the learner's updates per inserted transition (default 0.1)",
    )
    p.add_argument(
        "--recording", type=Path, help="a replay checkpoint to replay (default: record one first)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override for every service, e.g. actor.throttle=false (repeatable)",
    )
    p.add_argument(
        "--per-process",
        type=int,
        default=16,
        help="load actors per process (sguide actor --count; default 16)",
    )
    p.add_argument(
        "--record-steps", type=int, default=3000, help="env steps of that recording (default 3000)"
    )
    return p


def parse_counts(text: str) -> list[int]:
    """ "8,16,32" -> [8, 16, 32]; ValueError naming what is wrong."""
    try:
        counts = [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--actors must be comma-separated integers, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise ValueError(f"--actors counts must be >= 1, got {text!r}")
    return counts


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        counts = parse_counts(args.actors)
        names = ("rate", "seconds", "warmup", "samples_per_insert", "record_steps", "per_process")
        for name in names:
            if not getattr(args, name) > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be > 0")
        if args.recording is not None and not args.recording.is_file():
            raise ValueError(f"--recording {args.recording} does not exist")
    except ValueError as e:
        print(f"sguide bench scale: {e}", file=sys.stderr)
        return 2
    result: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="sguide-scale-") as tmp:
        try:
            recording = args.recording
            if recording is None:
                print(f"scale: recording {args.record_steps} env steps...", flush=True)
                recording = make_recording(Path(tmp), args.record_steps)
            for n in counts:
                print(f"scale: {n} load actors at {args.rate:g} steps/s...", flush=True)
                folder, spi = Path(tmp) / f"n{n}", args.samples_per_insert
                r = measure(
                    n, args.rate, args.seconds, args.warmup, recording, folder, spi, args.set,
                    args.per_process,
                )  # fmt: skip
                r.update(
                    per_process=args.per_process,
                    samples_per_insert=spi,
                    seconds=args.seconds,
                    overrides=args.set,
                )
                result[str(n)] = r
                print(
                    f"  {n} actors: ingest {r['ingest_per_s']:.0f}/s of {r['offered_per_s']:.0f} "
                    f"offered ({r['ingest_ratio']:.2f}), {r['chunks_lost']} chunks lost "
                    f"({r['chunks_parked']} parked), "
                    f"insert->sample p50/p99 {r['insert_to_sample_p50_ms']}/"
                    f"{r['insert_to_sample_p99_ms']} ms, weights p99 {r['weight_p99_ms']} ms, "
                    f"router {r['router_cpu']:.2f} cores, learner "
                    f"{r['learner_updates_per_s']:.0f} upd/s",
                    flush=True,
                )
        except (RuntimeError, subprocess.TimeoutExpired) as e:
            print(f"sguide bench scale: {e}", file=sys.stderr)
            return 1
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
