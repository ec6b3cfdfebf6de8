"""`sguide eval`: a controller (PID, OA, random, the MoveBase and Oracle planners) or a trained
DDPG policy alone (common/evaluate.py runs the episodes).

Episodes use a fixed goal set drawn from `--seed`, so two evaluations with the same seed see
the same goals and headings; or the fixed episodes of `--goals FILE` (common/goals_file.py:
world, start pose and heading, goal). The last line printed is one JSON object:
{"success_rate", "crash_rate", "timeout_rate", "mean_return", "episodes",
"time_to_goal_s", "path_length_m", "min_clearance_m", "mean_min_clearance_m"} (the last
four over the successful episodes, null where none succeeded: EvalResult.drive).

`--world DIR` (a folder of world files, or a shipped set such as `heldout`) evaluates every
world in it, `--episodes` each on its own goal set of `--seed`: a table per world, and the
JSON line holds the total over all of them plus "per_world" (file stem -> that world's keys).
A goals file naming several worlds does the same. `--episodes-out FILE.jsonl` writes one
line per episode (EPISODE_KEYS), so two evaluations can be compared goal by goal.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from sguide.common.config import ConfigError, load_config
from sguide.common.config.presets import PRESETS, with_preset
from sguide.common.evaluate import (
    CONTROLLER_NAMES,
    EPISODE_KEYS,
    EvalResult,
    controller_act,
    format_table,
    policy_act,
    pooled,
    run_episodes,
)
from sguide.common.goals_file import FORMAT_EXAMPLE
from sguide.common.progress import Progress

if TYPE_CHECKING:
    from sguide.common.sim.world import World

GOALS_EPILOG = (
    "--goals FILE: fixed episodes, run in file order (TOML; common/goals_file.py):\n\n"
    + "".join(f"  {line}".rstrip() + "\n" for line in FORMAT_EXAMPLE.splitlines())
    + """
Every bad episode (a missing or unknown key, a wrong type, an unknown world, a start or goal
inside an obstacle or outside the arena) is an error naming its index and world, before any
episode runs (exit code 2). Several worlds: a table per world, then the total.

The figures after "successes:" are over the episodes that reached their goal: the mean
time to goal (steps x sim.control_dt), the mean path length, the smallest clearance (the
base's edge to the nearest box or wall) of all of them and the mean of each one's smallest.
"""
)


def build_parser() -> argparse.ArgumentParser:
    from sguide.common.sim.world import shipped_worlds

    p = argparse.ArgumentParser(
        prog="sguide eval",
        description="Evaluate a heuristic controller or a trained DDPG policy (alone, no noise, "
        "switch off) on a fixed seeded goal set, or on the fixed episodes of a goals file. Last "
        "line: JSON summary.",
        epilog=GOALS_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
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
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--world",
        default=None,
        help=f"shipped world name ({', '.join(shipped_worlds())}), a world TOML file, or a "
        "folder of them / a shipped set (heldout): every world in it",
    )
    where.add_argument(
        "--goals",
        type=Path,
        metavar="FILE",
        help="a goals file: fixed episodes (world, start, heading, goal; format below) instead "
        "of a seeded goal set",
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"episodes per world, one per goal of the seeded set (default {DEFAULT_EPISODES}; "
        "not with --goals)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=12345,
        help="seed of the goal set, of each episode's reset and of the random controller "
        "(default 12345)",
    )
    p.add_argument(
        "--episodes-out",
        type=Path,
        metavar="FILE.jsonl",
        help="also write one JSON line per episode: " + ", ".join(EPISODE_KEYS),
    )
    p.add_argument("--config", type=Path, help="run config TOML")
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="with --controller: the named configuration `sguide train --preset` uses (its "
        "world, crash rule, time-out and controller forms), applied after --config and before "
        "--set; a policy file carries its own training's configuration",
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override"
    )
    return p


DEFAULT_EPISODES = 100


@dataclass
class WorldRun:
    """One world's episodes: its key (per_world, --episodes-out), its goals and headings,
    its starts (None: the world's) and each episode's index (in its goal set or goals file)."""

    key: str
    world: World
    goals: list
    starts: list | None
    indices: list[int]


def _argument_problem(args: argparse.Namespace) -> str | None:
    if args.goals is not None and args.episodes is not None:
        return "--episodes does not apply with --goals (the file gives the episodes)"
    if args.episodes is not None and args.episodes <= 0:
        return "--episodes must be positive"
    if args.preset is not None and args.policy is not None:
        return "--preset is for --controller (a policy file carries its training's configuration)"
    out = args.episodes_out
    if out is not None and (out.is_dir() or not out.parent.is_dir()):
        return f"--episodes-out {out}: not a file in an existing folder"
    return None


def world_keys(worlds: list[World]) -> list[str]:
    """Each world's key in "per_world": its file's stem (its source where stems repeat)."""
    stems = [Path(w.source).stem for w in worlds]
    return [s if stems.count(s) == 1 else w.source for s, w in zip(stems, worlds, strict=True)]


def world_runs(
    groups: list, worlds: list[World], env_world: World, n_episodes: int, seed: int
) -> list[WorldRun]:
    """What to run: a goals file's episodes by world (`groups`, GoalsFile.by_world), else
    `n_episodes` goals of seed `seed` in each world of a folder (or in the env's world)."""
    from sguide.common.sim import sample_goal_set

    if groups:
        return [
            WorldRun(
                key,
                world,
                goals=[(e.goal, e.yaw) for _, e in entries],
                starts=[e.start for _, e in entries],
                indices=[i for i, _ in entries],
            )
            for key, (world, entries) in zip(world_keys(worlds), groups, strict=True)
        ]
    keys = world_keys(worlds) if worlds else [env_world.name]
    return [
        WorldRun(key, w, sample_goal_set(w, n_episodes, seed), None, list(range(n_episodes)))
        for key, w in zip(keys, worlds or [env_world], strict=True)
    ]


def main(argv: list[str]) -> int:
    from sguide.common.atomic import atomic_write_bytes
    from sguide.common.goals_file import read_goals_file
    from sguide.common.sim import TurtlebotEnv
    from sguide.common.sim.world import WorldError, load_world, world_files, world_folder

    args = build_parser().parse_args(argv)
    problem = _argument_problem(args)
    if problem:
        print(f"sguide eval: {problem}", file=sys.stderr)
        return 2
    n_episodes = args.episodes or DEFAULT_EPISODES
    folder = world_folder(args.world) if args.world else None
    try:
        # Every world (a folder's, a goals file's) is read and checked before any episode runs.
        goals_file = read_goals_file(args.goals) if args.goals else None
        groups = goals_file.by_world() if goals_file else []
        if goals_file:
            worlds = [w for w, _ in groups]
        else:
            worlds = [load_world(f) for f in world_files(folder)] if folder else []
        where = worlds[0].source if worlds else args.world
        later = list(args.set) + ([f"sim.world={where}"] if where else [])
        overrides = with_preset(args.preset, later, "sguide eval")
        if args.policy is not None:
            from sguide.common.policy_file import load_policy_file

            policy, cfg = load_policy_file(args.policy, overrides)
        else:
            cfg = load_config(args.config, overrides)
        env = TurtlebotEnv(config=cfg.sim)
        for w in worlds:  # every world must fit the env's (and policy's) observation layout
            env.set_world(w)
        runs = world_runs(groups, worlds, env.unwrapped.world, n_episodes, args.seed)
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
    several = folder is not None or len(runs) > 1
    per_world: dict[str, EvalResult] = {}
    try:
        for run in runs:
            if worlds:
                env.set_world(run.world)
            label = f"eval {run.world.name}" if several else "eval"
            result = run_episodes(
                env, act, run.goals, Progress(len(run.goals), label), starts=run.starts
            )
            print(format_table(result, f"{title} in world {run.world.name}"))
            per_world[run.key] = result
    finally:
        env.close()
    code = 0
    if args.episodes_out is not None:
        lines = [
            json.dumps(episode.line(run.key, index))
            for run in runs
            for episode, index in zip(per_world[run.key].records, run.indices, strict=True)
        ]
        try:
            atomic_write_bytes(args.episodes_out, "".join(f"{x}\n" for x in lines).encode())
        except OSError as e:
            print(f"sguide eval: could not write {args.episodes_out}: {e}", file=sys.stderr)
            code = 1
    if not several:
        print(json.dumps(result.report()))
        return code
    total = pooled(list(per_world.values()))
    print(format_table(total, f"{title}, all {len(runs)} worlds of {folder or args.goals}"))
    summary = total.report() | {"per_world": {k: r.report() for k, r in per_world.items()}}
    print(json.dumps(summary))
    return code
