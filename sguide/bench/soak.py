"""`sguide bench soak --minutes M --actors A`: the stack trains M minutes; does anything grow?

Runs the real stack (router, replay, learner, evaluator and `--actors` actors under
supervisord, as `sguide up` does, on a free loopback port, the default config unless
`--set`), waits until the learner updates, then for M minutes samples every service's
resident memory (VmRSS in /proc/<pid>/status) and open file descriptors (/proc/<pid>/fd)
every `--every` seconds. Then it stops the stack and reads the run's books (what the
actors sent against what the replay stored, services/books.py).

Growth is measured after a warm-up (`--warmup-minutes`, default min(5, M/3), and until the
replay's table is full, at most M/2): the replay's table fills (its pages are touched as
rows arrive), torch and numba allocate their caches and the Rerun batchers reach their
working size in the first minutes. `warmup_minutes` in the result is when counting began.
Per service, growth is the median of its last 3 samples against the median of its first 3
after the warm-up: RSS as a fraction (0.05 = 5 %), fds as a count. A service that
supervisord restarted is counted in `restarts` and compared from its new process on.

Last line, JSON: {"minutes", "rss_growth_max", "fds_growth_max", "transitions_lost",
"warmup_minutes", "actors", "restarts", "env_steps", "learner_step", "chunks_sent",
"chunks_stored", "duplicates_stored", "per_service": {name: {"rss_mb_start", "rss_mb_end",
"rss_growth", "fds_start", "fds_end", "samples"}}}.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from sguide.bench.stack import warm_stack

EDGE_SAMPLES = 3  # samples whose median is the start (after the warm-up) and the end


def rss_mb(pid: int) -> float:
    """Resident memory of process `pid` in MiB (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def open_fds(pid: int) -> int:
    """Open file descriptors of process `pid` (-1 if it is gone)."""
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return -1


def service_pids(stack: Any) -> dict[str, int]:
    """{process name: pid} of the stack's running services (the viewer proxy left out)."""
    return {
        p["name"]: int(p["pid"])
        for p in stack.processes()
        if p["group"] != "viewer-proxy" and p["statename"] == "RUNNING"
    }


@dataclass
class Series:
    """One service's samples after the warm-up (of its current process)."""

    pid: int
    rss: list[float] = field(default_factory=list)
    fds: list[int] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        start, end = _edges(self.rss)
        fds_start, fds_end = _edges(self.fds)
        return {
            "rss_mb_start": round(start, 1),
            "rss_mb_end": round(end, 1),
            "rss_growth": round(end / start - 1, 4) if start > 0 else None,
            "fds_start": fds_start,
            "fds_end": fds_end,
            "samples": len(self.rss),
        }


def _edges(values: list) -> tuple[Any, Any]:
    """Medians of the first and the last EDGE_SAMPLES values."""
    if not values:
        return 0, 0
    return (
        statistics.median(values[:EDGE_SAMPLES]),
        statistics.median(values[-EDGE_SAMPLES:]),
    )


def run_soak(
    minutes: float,
    actors: int,
    warmup_minutes: float,
    every_s: float,
    overrides: list[str],
    start_wait: float = 180.0,
) -> dict[str, Any]:
    """Start the stack, sample it for `minutes` after it learns, stop it, read its books."""
    from sguide.services.books import run_books

    def learning(watch: Any, snap: dict) -> bool:
        return snap["actors_alive"] == actors and (snap["learner_step"] or 0) > 0

    from sguide.common.config import load_config

    capacity = load_config(None, overrides).replay.capacity
    series: dict[str, Series] = {}
    restarts = 0
    with warm_stack("soak", actors, overrides, start_wait, learning) as (stack, _run, _s, watch):
        started = time.monotonic()
        warm_until = started + 60 * warmup_minutes
        # The replay's table touches new pages until it is full: the warm-up lasts until
        # then too (on a loaded machine that takes longer than `warmup_minutes`), but at
        # most half the run, so that growth is always measured over something.
        latest_warm = started + 30 * minutes
        warm_at: float | None = None
        end = started + 60 * minutes
        next_line = started
        print(
            f"  sampling every {every_s:g} s; growth counted after {warmup_minutes:.3g} min "
            f"and once the replay holds its {capacity} rows (at most after {minutes / 2:.3g} min)"
        )
        while True:
            now = time.monotonic()
            if warm_at is None and now >= warm_until:
                watch.update()
                full = (watch.snapshot()["replay_size"] or 0) >= capacity
                if full or now >= latest_warm:
                    warm_at = now
                    state = "full" if full else "not full yet"
                    print(
                        f"  [{(now - started) / 60:5.1f} min] warm (replay {state}): "
                        "growth counted from here",
                        flush=True,
                    )
            if not stack.running():
                raise RuntimeError(f"supervisord exited during the soak; logs: {stack.log_dir}")
            pids = service_pids(stack)
            for name, pid in pids.items():
                s = series.get(name)
                if s is not None and s.pid != pid:  # restarted by supervisord: start over
                    restarts += 1
                    s = None
                if s is None:
                    s = series[name] = Series(pid)
                if warm_at is not None:
                    s.rss.append(rss_mb(pid))
                    s.fds.append(open_fds(pid))
            if now >= next_line:
                watch.update()
                snap = watch.snapshot()
                mem = ", ".join(
                    f"{n} {rss_mb(p):.0f}MB/{open_fds(p)}fd" for n, p in sorted(pids.items())
                )
                print(
                    f"  [{(now - started) / 60:5.1f} min] env {snap['env_steps']} learner "
                    f"{snap['learner_step']} | {mem}",
                    flush=True,
                )
                next_line = now + 60
            if now >= end:
                break
            time.sleep(min(every_s, max(0.0, end - now)))
        stack.stop()  # the replay's last checkpoint holds the books
        books = run_books(stack.run_dir)
    per_service = {name: s.summary() for name, s in sorted(series.items()) if s.rss}
    growths = [v["rss_growth"] for v in per_service.values() if v["rss_growth"] is not None]
    return {
        "minutes": minutes,
        "rss_growth_max": max(growths, default=None),
        "fds_growth_max": max(
            (v["fds_end"] - v["fds_start"] for v in per_service.values()), default=None
        ),
        "transitions_lost": books["transitions_lost"],
        "warmup_minutes": round((warm_at - started) / 60, 3) if warm_at else None,
        "actors": actors,
        "restarts": restarts,
        "env_steps": books["env_steps"],
        "learner_step": books["learner_step"],
        "chunks_sent": books["chunks_sent"],
        "chunks_stored": books["chunks_stored"],
        "duplicates_stored": books["duplicates_stored"],
        "per_service": per_service,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide bench soak",
        description="Train the real stack for M minutes, sampling every service's resident "
        "memory and open file descriptors; report their growth after a warm-up and the "
        "run's lost transitions.",
    )
    p.add_argument("--minutes", type=float, default=30.0, help="training time (default 30)")
    p.add_argument("--actors", type=int, default=4, help="actors in the stack (default 4)")
    p.add_argument(
        "--warmup-minutes",
        type=float,
        help="minutes before growth is counted (default min(5, M/3))",
    )
    p.add_argument("--every", type=float, default=10.0, help="seconds between samples (10)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override for the stack (repeatable)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    warmup = min(5.0, args.minutes / 3) if args.warmup_minutes is None else args.warmup_minutes
    if not args.minutes > 0 or args.actors < 1 or not args.every > 0:
        print(
            "sguide bench soak: --minutes and --every must be > 0, --actors >= 1", file=sys.stderr
        )
        return 2
    if not 0 <= warmup < args.minutes:
        print(
            "sguide bench soak: --warmup-minutes must be >= 0 and below --minutes", file=sys.stderr
        )
        return 2
    print(f"bench soak: {args.minutes:g} min, {args.actors} actor(s)", flush=True)
    try:
        result = run_soak(args.minutes, args.actors, warmup, args.every, args.set)
    except RuntimeError as e:
        print(f"sguide bench soak: {e}", file=sys.stderr)
        return 1
    for name, v in result["per_service"].items():
        print(
            f"  {name:12s} RSS {v['rss_mb_start']:.0f} -> {v['rss_mb_end']:.0f} MB "
            f"({v['rss_growth']:+.1%}), fds {v['fds_start']} -> {v['fds_end']}",
            flush=True,
        )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
