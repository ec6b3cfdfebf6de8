"""`sguide bench viz`: what Rerun logging costs an actor.

Two copies of the real actor loop (services.actor.loop.ActorLoop: pybullet stage env,
PID/OA/DDPG controllers, the switch, a policy with random weights, the same seed, so the
same episodes) run in one process, alternating every `--chunk` steps: one without a view,
one with `Viz.observe` as its step observer (sink=save into a temporary directory).
Transitions go to a sink that drops them: the figure is env + controllers + policy + viz.

Each chunk is timed in CPU seconds of the main thread (`time.thread_time`), which other load
on a shared machine disturbs far less than the wall clock, and which fine-grained
alternation makes comparable. Everything else the process spends — Rerun's own batching and
file-writing threads, and the final flush and close — is charged to the run with the view,
spread over its chunks. steps/s are medians over chunks (the first chunk of each is warm-up);
the wall-clock figures are printed for reference.

Last line: {"steps_per_s_with", "steps_per_s_without", "overhead"}, overhead = 1 - with/without
(target <= 0.10).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from sguide.common.config import Config, VizConfig
from sguide.common.interfaces import DroppedExperience, Weights


class _FixedWeights:
    """A WeightSource with one version of random weights."""

    def __init__(self, weights: Weights) -> None:
        self._weights = weights

    def poll(self, have: int) -> tuple[int, Weights] | None:
        return (0, self._weights) if have < 0 else None


def _actor_loop(cfg: Config, seed: int, observer=None):
    from sguide.common.policy import Policy, policy_weight_shapes
    from sguide.common.sim import TurtlebotEnv
    from sguide.services.actor.loop import ActorLoop

    env = TurtlebotEnv(world=cfg.sim.world, config=cfg.sim)
    rng = np.random.default_rng(seed)
    weights = {
        k: rng.normal(0.0, 0.1, size=s).astype(np.float32)
        for k, s in policy_weight_shapes(env.layout, cfg).items()
    }
    loop = ActorLoop(
        env,
        env.layout,
        cfg,
        Policy(env.layout, cfg),
        DroppedExperience(),
        _FixedWeights(weights),
        seed=seed,
        observer=observer,
    )
    return env, loop


class _Timed:
    """One actor loop and the per-chunk time it took."""

    def __init__(self, loop) -> None:
        self.loop = loop
        self.cpu: list[float] = []
        self.wall: list[float] = []
        self.episodes = 0

    def run(self, steps: int) -> None:
        cpu, wall = time.thread_time(), time.perf_counter()
        for _ in range(steps):
            if self.loop.step() is not None:
                self.episodes += 1
        self.cpu.append(time.thread_time() - cpu)
        self.wall.append(time.perf_counter() - wall)


def measure(cfg: Config, steps: int, chunk: int, seed: int, viz_dir: Path, max_hz: float) -> dict:
    """Alternate the two loops; return the per-variant figures (see the module docstring)."""
    from sguide.common.viz import Viz

    viz = Viz.open(
        VizConfig(sink="save", max_hz=max_hz), f"bench-{seed}", "actor", 0, run_dir=viz_dir
    )
    env_without, loop_without = _actor_loop(cfg, seed)
    env_with, loop_with = _actor_loop(cfg, seed, observer=viz.observe)
    without, with_viz = _Timed(loop_without), _Timed(loop_with)
    try:
        viz.log_world(env_with.world)
        viz.set_laser_angles(0, env_with.layout.beam_angles())
        process0, main0 = time.process_time(), time.thread_time()
        for _ in range(max(2, steps // chunk)):
            without.run(chunk)
            with_viz.run(chunk)
        viz.close()
        process_cpu, main_cpu = time.process_time() - process0, time.thread_time() - main0
    finally:
        env_without.close()
        env_with.close()
    # Main-thread time outside the chunks (the close) and all other threads' time: the view's.
    extra = (process_cpu - main_cpu) + (main_cpu - sum(without.cpu) - sum(with_viz.cpu))
    n = len(with_viz.cpu) - 1
    per_chunk_extra = extra / len(with_viz.cpu)
    return {
        "without": statistics.median(chunk / t for t in without.cpu[1:]),
        "with": statistics.median(chunk / (t + per_chunk_extra) for t in with_viz.cpu[1:]),
        "with_main_only": statistics.median(chunk / t for t in with_viz.cpu[1:]),
        "wall_without": chunk * n / sum(without.wall[1:]),
        "wall_with": chunk * n / sum(with_viz.wall[1:]),
        "extra_ms": extra * 1e3,
        "episodes": with_viz.episodes,
        "rrd_kb": sum(f.stat().st_size for f in viz_dir.rglob("*.rrd")) / 1e3,
    }


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="sguide bench viz",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--steps",
        type=int,
        default=12000,
        help="actor steps of each variant (default 12000: more chunks, a steadier median)",
    )
    ap.add_argument("--chunk", type=int, default=250, help="steps per alternation (default 250)")
    ap.add_argument("--seed", type=int, default=1, help="seed of both loops (default 1)")
    ap.add_argument(
        "--max-hz",
        type=float,
        default=VizConfig().max_hz,
        help="VizConfig.max_hz (default %(default)s)",
    )
    ap.add_argument("--world", default="stage", help="world name or file (default stage)")
    ap.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="keep the recording under this directory (default: a temporary one)",
    )
    args = ap.parse_args(argv)
    if args.chunk < 1 or args.steps < 2 * args.chunk:
        ap.error("--chunk must be >= 1 and --steps at least twice --chunk")
    if not args.max_hz > 0:
        ap.error("--max-hz must be > 0")
    cfg = Config()
    cfg.sim.world = args.world

    with tempfile.TemporaryDirectory(prefix="sguide-bench-viz-") as tmp:
        root = args.keep if args.keep is not None else Path(tmp)
        r = measure(cfg, args.steps, args.chunk, args.seed, root, args.max_hz)
    print(
        f"{args.steps} steps per variant in chunks of {args.chunk}, {r['episodes']} episodes, .rrd {r['rrd_kb']:.0f} kB"
    )
    print(f"Rerun threads + close: {r['extra_ms']:.0f} ms CPU, charged to the run with the view")
    print(
        f"main thread only: with {r['with_main_only']:.1f} steps/s, overhead {1 - r['with_main_only'] / r['without']:.3f}"
    )
    print(
        f"wall clock (reference): with {r['wall_with']:.1f} steps/s, without {r['wall_without']:.1f} steps/s"
    )
    overhead = 1.0 - r["with"] / r["without"]
    print(
        f"median CPU time: with {r['with']:.1f} steps/s, without {r['without']:.1f} steps/s, overhead {overhead:.3f} (target <= 0.10)"
    )
    print(
        json.dumps(
            {
                "steps_per_s_with": round(r["with"], 1),
                "steps_per_s_without": round(r["without"], 1),
                "overhead": round(overhead, 4),
            }
        )
    )
    return 0
