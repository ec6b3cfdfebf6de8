"""What a policy's failed episodes look like: one JSON line per crash or time-out.

    python scripts/failures.py runs/X/policy.safetensors office [--seed 777] [--episodes 100]

Each policy runs DDPG alone on sguide eval's goal set of the world (`--seed`, `--episodes`);
for each episode that did not reach its goal: the event, the goal, the straight-line
distance at the start and at the end, the way driven (m), how far the robot got in its last
100 steps (m; a small value with a long way driven is a loop), where it ended, its mean
forward speed command and the steps taken.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import numpy as np

from sguide.common.evaluate import run_episodes
from sguide.common.policy_file import load_policy_file
from sguide.common.sim import TurtlebotEnv, sample_goal_set


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy")
    ap.add_argument("world", help="shipped world name or world file")
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    policy, cfg = load_policy_file(args.policy, [f"sim.world={args.world}"])
    ways: defaultdict[int, list] = defaultdict(list)  # episode -> (x, y) from its reset on
    speeds: defaultdict[int, list] = defaultdict(list)  # episode -> forward speed commands

    def act(obs, info):
        action = policy.act(obs)
        # The episode's reset has already been recorded: it is the newest key of `ways`.
        speeds[len(ways) - 1].append(float(action[0]))
        return action

    env = TurtlebotEnv(config=cfg.sim)
    try:
        goals = sample_goal_set(env.world, args.episodes, args.seed)
        result = run_episodes(
            env, act, goals, on_step=lambda i, info: ways[i].append(info["pose"][:2])
        )
    finally:
        env.close()
    for i, ((goal, _yaw), episode) in enumerate(zip(goals, result.records, strict=True)):
        if episode.event == "reach":
            continue
        way = np.asarray(ways[i], dtype=np.float64)
        goal_xy = np.asarray(goal, dtype=np.float64)
        last = way[-1] - way[-101] if len(way) > 100 else None
        print(json.dumps({
            "episode": i,
            "event": episode.event,
            "goal": [round(float(g), 2) for g in goal],
            "distance_start": round(float(np.linalg.norm(way[0] - goal_xy)), 2),
            "distance_end": round(float(np.linalg.norm(way[-1] - goal_xy)), 2),
            "driven_m": round(episode.path_m, 2),
            "last_100_steps_m": None if last is None else round(float(np.hypot(*last)), 2),
            "end": [round(float(c), 2) for c in way[-1]],
            "mean_v": round(float(np.mean(speeds[i])), 3),
            "steps": episode.steps,
        }))  # fmt: skip


if __name__ == "__main__":
    main()
