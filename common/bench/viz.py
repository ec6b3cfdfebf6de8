"""`sguide bench viz`: what Rerun logging costs an actor.

The real actor loop (services.actor.loop.ActorLoop: pybullet stage env, PID/OA/DDPG
controllers, the switch, a policy with random weights) runs alternately without a view and
with `Viz.observe` as its step observer (sink=save into a temporary directory, closed and
flushed inside the timed region). Transitions go to a sink that drops them, so the figure is
env + controllers + policy + viz. Medians over `--repeats` runs of `--steps` steps each.

Steps/s are steps per CPU second of the whole process (`time.process_time`: every thread,
so Rerun's own batching and writing threads count against the actor), which other load
on a shared machine disturbs far less than the wall clock; wall-clock rates are printed too.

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

from common.config import Config, VizConfig
from common.interfaces import Weights
from common.types import SwitchEpisode, TransitionBatch


class _DropSink:
    """A TransitionSink that keeps nothing (the bench measures the actor, not replay)."""

    def add_transitions(self, batch: TransitionBatch, version: int) -> None:
        pass

    def add_switch_episode(self, episode: SwitchEpisode, version: int) -> None:
        pass


class _FixedWeights:
    """A WeightSource with one version of random weights."""

    def __init__(self, weights: Weights) -> None:
        self._weights = weights

    def poll(self, have: int) -> tuple[int, Weights] | None:
        return (0, self._weights) if have < 0 else None


def _actor_loop(cfg: Config, seed: int, observer=None):
    from common.policy import Policy, policy_weight_shapes
    from common.sim import TurtlebotEnv
    from services.actor.loop import ActorLoop

    env = TurtlebotEnv(world=cfg.sim.world, config=cfg.sim)
    rng = np.random.default_rng(seed)
    weights = {k: rng.normal(0.0, 0.1, size=s).astype(np.float32) for k, s in policy_weight_shapes(env.layout, cfg).items()}
    loop = ActorLoop(env, env.layout, cfg, Policy(env.layout, cfg), _DropSink(), _FixedWeights(weights), seed=seed, observer=observer)
    return env, loop


def run_once(cfg: Config, steps: int, seed: int, viz_dir: Path | None, max_hz: float) -> tuple[float, float, int]:
    """CPU-time and wall-clock steps/s of `steps` actor steps (with a Viz when `viz_dir` is
    given), and the episodes that ended."""
    from common.viz import Viz

    viz = None
    if viz_dir is not None:
        viz = Viz.open(VizConfig(sink="save", max_hz=max_hz), f"bench-{seed}", "actor", seed, run_dir=viz_dir)
    env, loop = _actor_loop(cfg, seed, observer=viz.observe if viz else None)
    try:
        if viz:
            viz.log_world(env.world)
            viz.set_laser_angles(0, env.layout.beam_angles())
        episodes = 0
        cpu, wall = time.process_time(), time.perf_counter()
        for _ in range(steps):
            if loop.step() is not None:
                episodes += 1
        if viz:
            viz.close()  # counted: the flush of what is buffered is part of the cost
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    finally:
        env.close()
    return steps / cpu, steps / wall, episodes


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="sguide bench viz", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=3000, help="actor steps per timed run (default 3000)")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each variant, alternating (default 5)")
    ap.add_argument("--max-hz", type=float, default=VizConfig().max_hz, help="VizConfig.max_hz (default %(default)s)")
    ap.add_argument("--world", default="stage", help="world name or file (default stage)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the recordings under this directory (default: a temporary one)")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        ap.error("--steps and --repeats must be >= 1")
    if not args.max_hz > 0:
        ap.error("--max-hz must be > 0")
    cfg = Config()
    cfg.sim.world = args.world

    with tempfile.TemporaryDirectory(prefix="sguide-bench-viz-") as tmp:
        root = args.keep if args.keep is not None else Path(tmp)
        run_once(cfg, min(200, args.steps), 0, root / "warmup", args.max_hz)  # imports, caches
        without, with_viz, wall_without, wall_with = [], [], [], []
        for r in range(args.repeats):  # same seed for both: the same episodes, with and without
            rate, wall, eps = run_once(cfg, args.steps, r + 1, None, args.max_hz)
            without.append(rate)
            wall_without.append(wall)
            print(f"run {r + 1}: without viz {rate:8.1f} steps/cpu-s {wall:8.1f} steps/wall-s ({eps} episodes)", flush=True)
            rate, wall, eps = run_once(cfg, args.steps, r + 1, root / f"run{r}", args.max_hz)
            with_viz.append(rate)
            wall_with.append(wall)
            size = sum(f.stat().st_size for f in (root / f"run{r}").rglob("*.rrd"))
            print(f"run {r + 1}: with viz    {rate:8.1f} steps/cpu-s {wall:8.1f} steps/wall-s ({eps} episodes, .rrd {size / 1e3:.0f} kB)", flush=True)

    w, wo = statistics.median(with_viz), statistics.median(without)
    overhead = 1.0 - w / wo
    wall_w, wall_wo = statistics.median(wall_with), statistics.median(wall_without)
    print(f"median wall clock: with {wall_w:.1f} steps/s, without {wall_wo:.1f} steps/s, overhead {1 - wall_w / wall_wo:.3f}")
    print(f"median CPU time:   with {w:.1f} steps/s, without {wo:.1f} steps/s, overhead {overhead:.3f} (target <= 0.10)")
    print(json.dumps({"steps_per_s_with": round(w, 1), "steps_per_s_without": round(wo, 1), "overhead": round(overhead, 4)}))
    return 0
