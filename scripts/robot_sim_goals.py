"""Drive `sguide robot-sim` with the robot-side actor for N goals, in real time, and print
one JSON line: the actor's and the sim's summaries (RESULTS.md, "The path policy on the
robot side"). A router on 127.0.0.1 (a free port) in this process; logs in --logs.

    python scripts/robot_sim_goals.py --policy P [--plan] [--world office] [--goals 20] [--seed 3]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from sguide.common.transport import bus

SGUIDE = str(Path(sys.executable).with_name("sguide"))


def last_json(path: Path) -> dict | None:
    lines = [ln for ln in path.read_text().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="a policy.safetensors file")
    ap.add_argument("--plan", action="store_true", help="robot-sim publishes plans (path policies)")
    ap.add_argument("--world", default="office")
    ap.add_argument("--goals", type=int, default=20)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--goal-timeout", type=float, default=25.0)
    ap.add_argument("--logs", type=Path, default=Path("/tmp/robot-sim-goals"))
    args = ap.parse_args()
    args.logs.mkdir(parents=True, exist_ok=True)
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    s.close()
    router = zenoh.open(bus.zenoh_config("router", listen=[endpoint]))
    sim_log, actor_log = args.logs / "sim.log", args.logs / "actor.log"
    sim = subprocess.Popen(
        [SGUIDE, "robot-sim", "--connect", endpoint, "--world", args.world,
         "--goals", str(args.goals), "--seed", str(args.seed),
         "--goal-timeout", str(args.goal_timeout), *(["--plan"] if args.plan else [])],
        stdout=sim_log.open("w"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    actor = subprocess.Popen(
        [SGUIDE, "actor", "--robot", "ros2", "--connect", endpoint, "--policy", args.policy,
         "--episodes", str(args.goals), "--set", "actor.ros_watchdog_s=1.5"],
        stdout=actor_log.open("w"), stderr=subprocess.STDOUT,
    )  # fmt: skip
    started = time.monotonic()
    try:
        actor.wait(args.goals * (args.goal_timeout + 15) + 60)
    except subprocess.TimeoutExpired:
        actor.kill()
    sim.terminate()
    sim.wait(30)
    router.close()
    result = {
        "policy": args.policy, "world": args.world, "plan": args.plan, "goals": args.goals,
        "seed": args.seed, "seconds": round(time.monotonic() - started, 1),
        "actor": last_json(actor_log), "sim": last_json(sim_log),
    }  # fmt: skip
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
