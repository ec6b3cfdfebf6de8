"""The paper's "destinations and navigation trajectory" figure, in simulation: a trained
policy (DDPG alone, no noise) drives to N goals in turn, each leg starting where the last one
ended, and the trajectory is drawn on the world's map.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

GOAL_SEED = 2024  # a goal set neither training (12345) nor the held-out check (777) uses


def drive_to_goals(policy_path: Path, n_goals: int, seed: int = GOAL_SEED) -> dict:
    """Drive the policy in `policy_path` (its own world) to `n_goals` goals in turn, each leg
    from where the last one ended; stops at a crash. Returns the world, and per leg the goal, how
    it ended, its steps and the poses (x, y, yaw) it went through."""
    from sguide.common.policy_file import load_policy_file
    from sguide.common.sim import TurtlebotEnv, sample_goal_set

    policy, cfg = load_policy_file(policy_path)
    env = TurtlebotEnv(config=cfg.sim)
    try:
        world = env.unwrapped.world
        goals = [goal for goal, _ in sample_goal_set(world, n_goals, seed)]
        obs, info = env.reset(seed=seed, options={"goal": goals[0]})
        legs = []
        for i, goal in enumerate(goals):
            if i:
                x, y, yaw = info["pose"]
                obs, info = env.reset(options={"start": (x, y), "yaw": yaw, "goal": goal})
            poses = [list(map(float, info["pose"]))]
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(policy.act(obs))
                poses.append(list(map(float, info["pose"])))
                done = terminated or truncated
            legs.append(
                {"goal": list(map(float, goal)), "event": info["event"], "steps": len(poses) - 1}
                | {"poses": poses}
            )
            if info["event"] == "crash":  # a time-out drives on to the next goal from there
                break
    finally:
        env.close()
    return {
        "policy": str(policy_path),
        "world": world.name,
        "world_file": str(world.source),
        "goals": n_goals,
        "reached": sum(leg["event"] == "reach" for leg in legs),
        "legs": legs,
    }


def draw_trajectory(path: Path, drive: dict, subtitle: str) -> dict[str, str]:
    """The map (arena walls, boxes), each leg's path in its colour and the numbered goals;
    the PNG's `sguide-series` chunk names the legs (see plots.check_png)."""
    from sguide.common.sim.world import load_world
    from sguide.plots import SERIES_KEY, pyplot

    plt = pyplot()
    from matplotlib.colors import to_hex

    world = load_world(drive["world_file"])
    f, ax = plt.subplots(figsize=(6.5, 6.5), dpi=100)
    w, h = world.arena_size
    ax.plot([-w / 2, w / 2, w / 2, -w / 2, -w / 2], [-h / 2, -h / 2, h / 2, h / 2, -h / 2], "k-")
    for box in world.boxes:
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        hx, hy = box.size[0] / 2, box.size[1] / 2
        corners = [(box.center[0] + c * dx - s * dy, box.center[1] + s * dx + c * dy)
                   for dx, dy in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]  # fmt: skip
        ax.add_patch(plt.Polygon(corners, closed=True, color="0.55"))
    palette = plt.get_cmap("tab10").colors
    colours = {}
    for i, leg in enumerate(drive["legs"]):
        label = f"goal {i + 1}: {leg['event']} in {leg['steps']} steps"
        colour = to_hex(palette[i % len(palette)])
        colours[label] = colour
        poses = np.array(leg["poses"])
        ax.plot(poses[:, 0], poses[:, 1], color=colour, linewidth=2.5, label=label)
        gx, gy = leg["goal"]
        ax.plot(gx, gy, marker="*", markersize=16, color=colour, markeredgecolor="k")
        ax.annotate(str(i + 1), (gx, gy), textcoords="offset points", xytext=(8, 8))
    start = drive["legs"][0]["poses"][0] if drive["legs"] else world.start
    ax.plot(start[0], start[1], "ko", markersize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)  # off the map
    ax.set_title(
        f"Successive goals in {world.name}: {drive['reached']}/{drive['goals']} reached\n"
        f"{subtitle}",
        fontsize=10,
    )
    f.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    f.savefig(tmp, metadata={"Title": "successive goals", SERIES_KEY: json.dumps(colours)})
    plt.close(f)
    tmp.replace(path)
    return colours
