"""`sguide eval`: a controller (PID, OA, random, the MoveBase and Oracle planners) or a trained
DDPG policy alone.

The DDPG policy is evaluated alone: no noise, switch off. Episodes use a fixed goal set
drawn from `--seed`, so two evaluations with the same seed see the same goals and
headings. The last line printed is one JSON object:
{"success_rate", "crash_rate", "timeout_rate", "mean_return", "episodes"}.

`--world DIR` (a folder of world files, or a shipped set such as `heldout`) evaluates every
world in it, `--episodes` each on its own goal set of `--seed`: a table per world, and the
JSON line holds the total over all of them plus "per_world" (file stem -> that world's keys).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sguide.common.config import Config, ConfigError, load_config
from sguide.common.controllers import Controllers, clip_action
from sguide.common.planners import PLANNERS
from sguide.common.progress import Progress

if TYPE_CHECKING:
    from sguide.common.sim.world import World

ActFn = Callable[[np.ndarray, dict], np.ndarray]
CONTROLLER_NAMES = ("pid", "oa", "random", *PLANNERS)


@dataclass
class EvalResult:
    success_rate: float
    crash_rate: float
    timeout_rate: float
    mean_return: float
    episodes: int
    mean_steps: float = 0.0
    events: tuple[str, ...] = ()  # each episode's end: reach, crash or timeout, in goal order

    def summary(self) -> dict[str, float | int]:
        return {
            "success_rate": self.success_rate,
            "crash_rate": self.crash_rate,
            "timeout_rate": self.timeout_rate,
            "mean_return": self.mean_return,
            "episodes": self.episodes,
        }


def run_episodes(
    env,
    act: ActFn,
    goals: list,
    progress: Progress | None = None,
    on_step: Callable[[int, dict], None] | None = None,
) -> EvalResult:
    """Run one episode per (goal, yaw) in `goals` with `act(obs, info)` choosing actions;
    `on_step(episode, info)` (optional) sees the info of every reset and step."""
    events: list[str] = []
    returns: list[float] = []
    steps: list[int] = []
    for i, (goal, yaw) in enumerate(goals):
        obs, info = env.reset(seed=i, options={"goal": tuple(goal), "yaw": float(yaw)})
        if on_step:
            on_step(i, info)
        total, n, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs, info))
            if on_step:
                on_step(i, info)
            total += float(reward)
            n += 1
            done = terminated or truncated
        events.append(info.get("event") or "timeout")
        returns.append(total)
        steps.append(n)
        if progress:
            progress.update(i + 1, f"success {events.count('reach') / len(events):.2f}")
    n_ep = len(goals)
    return EvalResult(
        success_rate=events.count("reach") / n_ep,
        crash_rate=events.count("crash") / n_ep,
        timeout_rate=events.count("timeout") / n_ep,
        mean_return=float(np.mean(returns)),
        episodes=n_ep,
        mean_steps=float(np.mean(steps)),
        events=tuple(events),
    )


def pooled(results: list[EvalResult]) -> EvalResult:
    """The rates and means over all episodes of several evaluations."""
    n = sum(r.episodes for r in results)

    def mean(attr: str) -> float:
        return sum(getattr(r, attr) * r.episodes for r in results) / n

    return EvalResult(
        success_rate=mean("success_rate"),
        crash_rate=mean("crash_rate"),
        timeout_rate=mean("timeout_rate"),
        mean_return=mean("mean_return"),
        episodes=n,
        mean_steps=mean("mean_steps"),
        events=tuple(e for r in results for e in r.events),
    )


def controller_act(
    name: str, layout, cfg: Config, seed: int, world_of: Callable[[], World] | None = None
) -> ActFn:
    """An act function for a heuristic controller or a planner baseline alone.

    OA alone has no DDPG policy to take v from: it drives at `controllers.oa_alone_v`. The
    planners (common/planners) read the world the env runs now from `world_of()`."""
    if name in PLANNERS:
        if world_of is None:
            raise ValueError(f"controller {name!r} needs the world: pass world_of")
        from sguide.common.planners.move_base import MoveBase  # networkx only when planning

        return MoveBase(name, world_of, layout, cfg.sim)
    ctl = Controllers(layout, cfg.controllers, cfg.sim)
    rng = np.random.default_rng(seed)
    cruise = cfg.controllers.oa_alone_v
    if name == "pid":
        return lambda obs, info: ctl.pid(obs, info.get("guidance_goal"))
    if name == "oa":
        return lambda obs, info: ctl.oa(obs, cruise)
    if name == "random":
        low = np.array([cfg.sim.v_min, -cfg.sim.w_max])
        high = np.array([cfg.sim.v_max, cfg.sim.w_max])
        return lambda obs, info: clip_action(rng.uniform(low, high), cfg.sim)
    raise ValueError(f"unknown controller {name!r}: choose {', '.join(CONTROLLER_NAMES)}")


def policy_act(policy) -> ActFn:
    """DDPG alone: the deterministic action, no noise, no switch."""
    return lambda obs, info: policy.act(obs)


def format_table(result: EvalResult, title: str) -> str:
    rows = [
        ("episodes", f"{result.episodes}"),
        ("success rate", f"{result.success_rate:.3f}"),
        ("crash rate", f"{result.crash_rate:.3f}"),
        ("time-out rate", f"{result.timeout_rate:.3f}"),
        ("mean return", f"{result.mean_return:.3f}"),
        ("mean steps", f"{result.mean_steps:.1f}"),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [title, "-" * (width + 12)]
    lines += [f"{k:<{width}}  {v:>9}" for k, v in rows]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from sguide.common.sim.world import shipped_worlds

    p = argparse.ArgumentParser(
        prog="sguide eval",
        description="Evaluate a heuristic controller or a trained DDPG policy (alone, no noise, "
        "switch off) on a fixed seeded goal set. Last line: JSON summary.",
    )
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument(
        "--controller",
        choices=CONTROLLER_NAMES,
        help="a heuristic controller or a planner baseline alone (movebase: no map; oracle: "
        "the world's true map)",
    )
    who.add_argument(
        "--policy", type=Path, help="a DDPG policy file (policy.safetensors from sguide train)"
    )
    p.add_argument(
        "--world",
        default=None,
        help=f"shipped world name ({', '.join(shipped_worlds())}), a world TOML file, or a "
        "folder of them / a shipped set (heldout): every world in it",
    )
    p.add_argument(
        "--episodes", type=int, default=100, help="episodes, one per goal of the set (default 100)"
    )
    p.add_argument("--seed", type=int, default=12345, help="seed of the goal set (default 12345)")
    p.add_argument("--config", type=Path, help="run config TOML")
    p.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override"
    )
    return p


def main(argv: list[str]) -> int:
    from sguide.common.sim import TurtlebotEnv, sample_goal_set
    from sguide.common.sim.world import WorldError, load_world, world_files, world_folder

    args = build_parser().parse_args(argv)
    if args.episodes <= 0:
        print("sguide eval: --episodes must be positive", file=sys.stderr)
        return 2
    folder = world_folder(args.world) if args.world else None
    try:
        # A folder's worlds are all read (and checked) before any episode runs.
        worlds = [load_world(f) for f in world_files(folder)] if folder else []
        world_override = [f"sim.world={worlds[0].source if worlds else args.world}"]
        overrides = list(args.set) + (world_override if args.world else [])
        if args.policy is not None:
            from sguide.common.policy_file import load_policy_file

            policy, cfg = load_policy_file(args.policy, overrides)
        else:
            cfg = load_config(args.config, overrides)
        env = TurtlebotEnv(config=cfg.sim)
        for w in worlds:  # every world must fit the env's (and policy's) observation layout
            env.set_world(w)
    except (ConfigError, WorldError, ValueError, FileNotFoundError) as e:
        print(f"sguide eval: {e}", file=sys.stderr)
        return 2
    layout = env.unwrapped.layout
    if args.policy is not None:
        act, title = policy_act(policy), f"DDPG policy {args.policy} alone"
    else:
        act, title = (
            controller_act(args.controller, layout, cfg, args.seed, lambda: env.unwrapped.world),
            f"{args.controller.upper()} alone",
        )
    per_world: dict[str, EvalResult] = {}
    try:
        for w in worlds or [env.unwrapped.world]:
            if worlds:
                env.set_world(w)
            goals = sample_goal_set(w, args.episodes, args.seed)
            label = f"eval {w.name}" if worlds else "eval"
            result = run_episodes(env, act, goals, Progress(args.episodes, label))
            print(format_table(result, f"{title} in world {w.name}"))
            per_world[Path(w.source).stem if worlds else w.name] = result
    finally:
        env.close()
    if not worlds:
        print(json.dumps(result.summary()))
        return 0
    total = pooled(list(per_world.values()))
    print(format_table(total, f"{title}, all {len(worlds)} worlds of {folder}"))
    summary = total.summary() | {"per_world": {k: r.summary() for k, r in per_world.items()}}
    print(json.dumps(summary))
    return 0
