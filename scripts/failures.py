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

import numpy as np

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
    env = TurtlebotEnv(config=cfg.sim)
    try:
        goals = sample_goal_set(env.world, args.episodes, args.seed)
        for i, (goal, yaw) in enumerate(goals):
            obs, info = env.reset(seed=i, options={"goal": tuple(goal), "yaw": float(yaw)})
            xy, speeds, done = [info["pose"][:2]], [], False
            while not done:
                action = policy.act(obs)
                obs, _, terminated, truncated, info = env.step(action)
                xy.append(info["pose"][:2])
                speeds.append(float(action[0]))
                done = terminated or truncated
            event = info.get("event") or "timeout"
            if event == "reach":
                continue
            way = np.asarray(xy, dtype=np.float64)
            goal_xy = np.asarray(goal, dtype=np.float64)
            last = way[-1] - way[-101] if len(way) > 100 else None
            print(json.dumps({
                "episode": i,
                "event": event,
                "goal": [round(float(g), 2) for g in goal],
                "distance_start": round(float(np.linalg.norm(way[0] - goal_xy)), 2),
                "distance_end": round(float(np.linalg.norm(way[-1] - goal_xy)), 2),
                "driven_m": round(float(np.linalg.norm(np.diff(way, axis=0), axis=1).sum()), 2),
                "last_100_steps_m": None if last is None else round(float(np.hypot(*last)), 2),
                "end": [round(float(c), 2) for c in way[-1]],
                "mean_v": round(float(np.mean(speeds)), 3),
                "steps": len(speeds),
            }))  # fmt: skip
    finally:
        env.close()


if __name__ == "__main__":
    main()
