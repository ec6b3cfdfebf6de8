"""The robot path against the sim's evaluation on the same starts and goals, world by world.

For each world: `sguide eval`'s episodes (DDPG alone, in this process: common/evaluate.py
`run_episodes` on `sample_goal_set(world, N, seed)`), then the same N goals and headings
through the robot path in real time: `sguide robot-sim --eval-goals` (each goal from the
world's start, as the evaluation resets) driven by `sguide actor --robot ros2 --policy P`
over a Zenoh router on 127.0.0.1, the robot's bumper on ``events/bumper``. A robot goal
counts as reached when robot-sim saw the base within the reach distance before its time
(sim.max_steps control periods, + 2 s for the start). Contact is robot-sim's: the base
touching an obstacle (its ``bumps``); a standstill: the base not moving for 3 s with a goal
open (robot-sim's STANDSTILL_S). One JSON line per world, then the total (docs/robot.md, "Without a
robot"; the results log docs/lab/results.md, "The robot path in clutter"):

    python scripts/robot_vs_eval.py --policy results/worlds-random/h256/policy.safetensors \\
        [--worlds heldout,cluttered,office,warehouse,corridor] [--episodes 5] [--seed 12345] \\
        [--out FILE.jsonl] [--set actor.KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from sguide.common.evaluate import policy_act, run_episodes
from sguide.common.policy_file import load_policy_file
from sguide.common.sim import TurtlebotEnv, sample_goal_set
from sguide.common.sim.world import (
    WORLDS_DIR,
    load_world,
    shipped_worlds,
    world_files,
    world_folder,
)
from sguide.common.transport import bus

SGUIDE = str(Path(sys.executable).with_name("sguide"))
START_SLACK_S = 2.0  # the actor's first command after a goal appears


def world_paths(names: str) -> list[Path]:
    """World files of a comma list of shipped names, files or folders (heldout: its 20)."""
    out: list[Path] = []
    for name in names.split(","):
        folder = world_folder(name)
        if folder:
            out += world_files(folder)
        else:
            out.append(WORLDS_DIR / f"{name}.toml" if name in shipped_worlds() else Path(name))
    return out


def free_endpoint() -> str:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return f"tcp/127.0.0.1:{port}"


def sim_eval(policy_file: Path, world: Path, episodes: int, seed: int) -> list[str]:
    """Each episode's end (reach, crash, timeout) in the sim's evaluation."""
    policy, cfg = load_policy_file(policy_file, [f"sim.world={world}"])
    env = TurtlebotEnv(config=cfg.sim)
    try:
        goals = sample_goal_set(env.unwrapped.world, episodes, seed)
        return list(run_episodes(env, policy_act(policy), goals).events)
    finally:
        env.close()


def robot_path(
    policy_file: Path, world: Path, episodes: int, seed: int, sets: list[str], logs: Path
) -> tuple[list[dict], dict, dict]:
    """(robot-sim's per-goal records, its summary, the actor's closing line)."""
    _policy, cfg = load_policy_file(policy_file, [f"sim.world={world}"])
    timeout = cfg.sim.max_steps * cfg.sim.control_dt + START_SLACK_S
    endpoint = free_endpoint()
    router = zenoh.open(bus.zenoh_config("router", listen=[endpoint]))
    record = logs / f"{world.stem}.goals.jsonl"
    record.unlink(missing_ok=True)
    sim_log, actor_log = logs / f"{world.stem}.sim.log", logs / f"{world.stem}.actor.log"
    try:
        sim = subprocess.Popen(
            [SGUIDE, "robot-sim", "--connect", endpoint, "--world", str(world),
             "--goals", str(episodes), "--seed", str(seed), "--eval-goals",
             "--goal-timeout", f"{timeout:g}", "--record", str(record), "--exit-when-done"],
            stdout=sim_log.open("w"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        actor = subprocess.Popen(
            [SGUIDE, "actor", "--robot", "ros2", "--connect", endpoint, "--policy",
             str(policy_file), "--set", f"sim.world={world}", "--set", "actor.ros_watchdog_s=1.5",
             "--set", "actor.ros_bumper_topic=events/bumper", *sum((["--set", s] for s in sets), [])],
            stdout=actor_log.open("w"), stderr=subprocess.STDOUT,
        )  # fmt: skip
        try:
            sim.wait(episodes * (timeout + 5) + 60)
        except subprocess.TimeoutExpired:
            sim.kill()
        actor.terminate()
        try:
            actor.wait(30)
        except subprocess.TimeoutExpired:
            actor.kill()
    finally:
        router.close()
    goals = [json.loads(ln) for ln in record.read_text().splitlines()] if record.exists() else []
    return goals, last_json(sim_log), last_json(actor_log)


def last_json(path: Path) -> dict:
    lines = [ln for ln in path.read_text().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", type=Path, required=True)
    ap.add_argument("--worlds", default="heldout,cluttered,office,warehouse,corridor")
    ap.add_argument("--episodes", type=int, default=5, help="goals per world")
    ap.add_argument("--seed", type=int, default=12345, help="the goal set's seed")
    ap.add_argument("--out", type=Path, help="also append the JSON lines to this file")
    ap.add_argument("--logs", type=Path, default=None, help="keep the logs here")
    ap.add_argument("--set", action="append", default=[], metavar="actor.KEY=VALUE")
    args = ap.parse_args()
    logs = args.logs or Path(tempfile.mkdtemp(prefix="robot-vs-eval-"))
    logs.mkdir(parents=True, exist_ok=True)
    total = {"goals": 0, "sim_reached": 0, "robot_reached": 0, "contacts": 0, "standstills": 0}
    started = time.monotonic()
    lines = []
    for world in world_paths(args.worlds):
        load_world(world)  # a bad file is an error here, before anything runs
        events = sim_eval(args.policy, world, args.episodes, args.seed)
        goals, sim, actor = robot_path(args.policy, world, args.episodes, args.seed, args.set, logs)
        robot = ["reach" if g["outcome"] == "reach" else "no" for g in goals]
        robot += ["missing"] * (len(events) - len(robot))
        row = {
            "world": world.stem,
            "goals": len(events),
            "sim_reached": events.count("reach"),
            "robot_reached": robot.count("reach"),
            "sim_events": events,
            "robot_outcomes": robot,
            "contacts": sim.get("bumps", -1),
            "standstills": sim.get("standstills", -1),
            "min_clearance_m": sim.get("min_clearance_m"),
            "actor": {
                k: actor.get(k)
                for k in (
                    "episodes",
                    "reached",
                    "contacts",
                    "estops",
                    "speed_capped",
                    "stalled_steps",
                )
            },  # fmt: skip
        }
        lines.append(row)
        for k in ("goals", "sim_reached", "robot_reached", "contacts", "standstills"):
            total[k] += row[k]
        print(json.dumps(row), flush=True)
    total["sim_success"] = round(total["sim_reached"] / max(1, total["goals"]), 3)
    total["robot_success"] = round(total["robot_reached"] / max(1, total["goals"]), 3)
    total["worlds"] = len(lines)
    total["seconds"] = round(time.monotonic() - started, 1)
    total["policy"] = str(args.policy)
    total["logs"] = str(logs)
    print(json.dumps(total), flush=True)
    if args.out:
        with args.out.open("a") as out:
            for row in [*lines, total]:
                out.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
