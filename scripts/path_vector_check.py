"""How close the robot's path goal vector (services/robot/plan.py: the plan and a 360-beam
scan) comes to the sim's (GeodesicField.waypoint: the map), along a path policy's own sim
trajectories: the angle between them and the ratio of their lengths, per step.

    python scripts/path_vector_check.py WORLD [POLICY]    (30 goals of seed 777; RESULTS.md)
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np

from sguide.common.obs import goal_in_robot_frame, to_robot_frame
from sguide.common.policy_file import load_policy_file
from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.goals import sample_goal_set
from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.sensors import Laser, rep117_scan
from sguide.common.transport import ros2 as r
from sguide.services.robot.inputs import scan_points
from sguide.services.robot.plan import plan_goal_vector
from sguide.services.robot.sim import RANGE_MIN, scanner_layout

POLICY = "results/worlds-random/path-s1/policy.safetensors"


def main() -> int:
    world = sys.argv[1]
    policy, cfg = load_policy_file(sys.argv[2] if len(sys.argv) > 2 else POLICY)[:2]
    cfg.sim.world = world
    env = TurtlebotEnv(resolve_world(world), cfg.sim)
    lay = scanner_layout(360, 360.0, cfg.sim.laser_range)  # robot-sim's scanner
    laser = Laser(env.world, lay, cfg.sim.laser_height)
    half = math.radians(lay.fov_deg) / 2
    increment = 2 * half / (lay.beams - 1)
    angles, ratios = [], []
    for goal, yaw in sample_goal_set(world, 30, 777):
        obs, _ = env.reset(options={"goal": goal, "yaw": yaw})
        for _ in range(cfg.sim.max_steps):
            x, y, heading = env.pose
            ranges = rep117_scan(laser.fractions(env.pose), lay.max_range)
            ranges = np.where(ranges < RANGE_MIN, -np.inf, ranges)
            scan = r.Scan(0.0, -half, increment, RANGE_MIN, lay.max_range, ranges)
            plan = env._field.path(x, y)
            if plan is not None:
                straight = goal_in_robot_frame(x, y, heading, *env.goal)[:2]
                local = to_robot_frame((x, y, heading), plan)
                (rx, ry), _ = plan_goal_vector(local, straight, scan_points(scan), lay.max_range)
                sx, sy = env.layout.goal_local(obs)
                turn = math.remainder(math.atan2(ry, rx) - math.atan2(sy, sx), 2 * math.pi)
                angles.append(math.degrees(abs(turn)))
                ratios.append(math.hypot(rx, ry) / max(1e-6, math.hypot(sx, sy)))
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            if terminated or truncated:
                break
    env.close()
    a = np.asarray(angles)
    summary = {
        "world": world,
        "steps": len(a),
        "angle_p50_p90_p99_deg": np.percentile(a, [50, 90, 99]).round(1).tolist(),
        "over_30_deg": round(float((a > 30).mean()), 4),
        "length_ratio_p1_p50_p99": np.percentile(ratios, [1, 50, 99]).round(3).tolist(),
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
