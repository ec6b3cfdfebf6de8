"""`sguide bench system`: env steps/s and learner updates/s of the whole stack.

Runs the distributed stack (router, replay, learner and 1, then 2 actors under supervisord,
as `sguide up` does, on a free loopback port, in a temporary run directory), waits until
the learner is updating (past the replay's warm-up) and a few seconds more, then measures
over a steady window of `--seconds`: env steps/s summed over the actors and learner
updates/s, each from the counters in the services' own stats messages and the senders'
timestamps. The reference, in the same run: `sguide train`'s in-process loop
(services.train.Trainer: one actor, the table and the learner in one process) in a
subprocess, measured the same way over the same window after the same warm-up.

The last line is one JSON object:
``{"actors": {"1": {"env_steps_per_s", "updates_per_s"}, "2": {...}},
"single_process": {"env_steps_per_s", "updates_per_s"}}``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time

from sguide.bench.stack import warm_stack

SETTLE_S = 3.0  # after the first learner update: numba/torch warm-up, replay past min_size


def _counter(watch, service: str, name: str) -> dict[str, tuple[float, float]]:
    """{id: (sender time, value)} of counter `name` in the newest stats of each `service`."""
    return {
        i: (s.message.time, s.message.values[name])
        for (svc, i), s in watch.seen.items()
        if svc == service and name in s.message.values
    }


def _rate(start: dict[str, tuple[float, float]], end: dict[str, tuple[float, float]]) -> float:
    """Summed per-instance rate of a counter between two readings (instances in both)."""
    total = 0.0
    for i, (t1, v1) in end.items():
        if i not in start:
            continue
        t0, v0 = start[i]
        if v1 < v0:
            raise RuntimeError(f"counter went back on instance {i} (restarted during the window?)")
        if t1 > t0:
            total += (v1 - v0) / (t1 - t0)
    return total


def measure_stack(
    actors: int, seconds: float, warmup: float, overrides: list[str]
) -> dict[str, float]:
    """Start the stack with `actors` actors, measure it, stop it (always)."""

    def ready(_watch, snap: dict) -> bool:
        return snap["actors_alive"] == actors and (snap["learner_step"] or 0) > 0

    with warm_stack("bench", actors, overrides, warmup, ready) as (_stack, _run, _session, watch):
        _sleep_updating(watch, SETTLE_S)
        env0, upd0 = _counter(watch, "actor", "env_step"), _counter(watch, "learner", "step")
        _sleep_updating(watch, seconds)
        env1, upd1 = _counter(watch, "actor", "env_step"), _counter(watch, "learner", "step")
    return {
        "env_steps_per_s": round(_rate(env0, env1), 2),
        "updates_per_s": round(_rate(upd0, upd1), 2),
    }


def _sleep_updating(watch, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        watch.update()
        time.sleep(0.1)
    watch.update()


def single_process_worker(seconds: float, warmup: float, overrides: list[str]) -> dict[str, float]:
    """sguide train's loop (Trainer: actor step, then the learner's share of updates),
    measured after the same warm-up as the stack. Runs in its own process."""
    from sguide.common.config import load_config
    from sguide.services.train import Trainer

    with tempfile.TemporaryDirectory(prefix="sguide-bench-train-") as tmp:
        cfg = load_config(
            None,
            [
                "train.eval_every=0",
                "train.checkpoint_every=0",
                f"train.out={tmp}",
                "train.eval_episodes=1",
                *overrides,
            ],
        )
        trainer = Trainer(cfg, quiet=True)
        try:

            def run_for(limit: float, until_learning: bool = False) -> None:
                end = time.monotonic() + limit
                while time.monotonic() < end and not (until_learning and trainer.learner.step > 0):
                    trainer.actor.step()
                    trainer._learn()  # the same per-step learning Trainer.run() does

            run_for(warmup, until_learning=True)
            if trainer.learner.step == 0:
                raise RuntimeError(f"the learner did not start within {warmup:g} s")
            run_for(SETTLE_S)
            s0, u0, t0 = trainer.actor.env_step, trainer.learner.step, time.monotonic()
            run_for(seconds)
            s1, u1, t1 = trainer.actor.env_step, trainer.learner.step, time.monotonic()
        finally:
            trainer.close()
    return {
        "env_steps_per_s": round((s1 - s0) / (t1 - t0), 2),
        "updates_per_s": round((u1 - u0) / (t1 - t0), 2),
    }


def measure_single_process(seconds: float, warmup: float, overrides: list[str]) -> dict[str, float]:
    cmd = [
        sys.executable,
        "-m",
        "sguide.bench.system",
        "--single-process-worker",
        "--seconds",
        str(seconds),
        "--warmup",
        str(warmup),
    ]
    for item in overrides:
        cmd += ["--set", item]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=warmup + seconds + 300)
    if done.returncode != 0:
        raise RuntimeError(f"single-process run failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide bench system",
        description="Env steps/s and learner updates/s of the distributed stack with 1 and 2 actors, "
        "beside `sguide train` in one process, each over a steady window after warm-up.",
    )
    p.add_argument(
        "--seconds", type=float, default=20.0, help="steady-state window per setup (default 20)"
    )
    p.add_argument(
        "--warmup",
        type=float,
        default=180.0,
        help="longest wait for a setup to start learning (default 180)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override for every run (repeatable)",
    )
    p.add_argument("--single-process-worker", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.seconds > 0 or not args.warmup > 0:
        print("sguide bench system: --seconds and --warmup must be > 0", file=sys.stderr)
        return 2
    if args.single_process_worker:
        print(json.dumps(single_process_worker(args.seconds, args.warmup, args.set)))
        return 0
    print(
        f"bench system: {args.seconds:g} s windows; warm-up until the learner updates, then {SETTLE_S:g} s",
        flush=True,
    )
    try:
        single = measure_single_process(args.seconds, args.warmup, args.set)
        print(
            f"  single process (sguide train): {single['env_steps_per_s']:.1f} env steps/s, "
            f"{single['updates_per_s']:.1f} updates/s",
            flush=True,
        )
        stacks = {}
        for n in (1, 2):
            stacks[str(n)] = r = measure_stack(n, args.seconds, args.warmup, args.set)
            ratio = (
                r["env_steps_per_s"] / single["env_steps_per_s"]
                if single["env_steps_per_s"]
                else float("nan")
            )
            print(
                f"  stack, {n} actor(s): {r['env_steps_per_s']:.1f} env steps/s ({ratio:.2f}x single), "
                f"{r['updates_per_s']:.1f} updates/s",
                flush=True,
            )
    except (RuntimeError, subprocess.TimeoutExpired) as e:
        print(f"sguide bench system: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"actors": stacks, "single_process": single}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
