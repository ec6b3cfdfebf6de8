"""Where a policy fails in the office world: its episodes tallied by the room the goal is in.

    python scripts/office_rooms.py runs/X/policy.safetensors [more policies] [--seed 777]

The office (common/sim/worlds/office.toml) has four rooms: interior walls at x = 1.5 and
y = 1.0, the start in the south-west room. Each policy runs DDPG alone on the `--episodes`
goals of `--seed` (sguide eval's goal set); one JSON line per policy: room -> events.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict

from sguide.common.evaluate import policy_act, run_episodes
from sguide.common.policy_file import load_policy_file
from sguide.common.sim import TurtlebotEnv, sample_goal_set

WALL_X, WALL_Y = 1.5, 1.0


def room(x: float, y: float) -> str:
    return ("N" if y > WALL_Y else "S") + ("E" if x > WALL_X else "W")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policies", nargs="+")
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    for path in args.policies:
        policy, cfg = load_policy_file(path, ["sim.world=office"])
        env = TurtlebotEnv(config=cfg.sim)
        try:
            goals = sample_goal_set(env.world, args.episodes, args.seed)
            result = run_episodes(env, policy_act(policy), goals)
        finally:
            env.close()
        tally: dict[str, Counter] = defaultdict(Counter)
        for (goal, _yaw), event in zip(goals, result.events, strict=True):
            tally[room(*goal)][event] += 1
        print(json.dumps({"policy": path, **{k: dict(v) for k, v in sorted(tally.items())}}))


if __name__ == "__main__":
    main()
