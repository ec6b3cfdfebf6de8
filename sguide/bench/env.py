"""`sguide bench env`: simulator env steps per second beside its pybullet floor.

Three cases, one core each (pybullet DIRECT and the compiled raycaster are single-threaded):
- stage: laser world, kinematic motion, the sector laser of random worlds (their default
  sim.laser_rays per beam: RANDOM_WORLD_DEFAULTS);
- stage_one_ray: the same with one ray per beam (the paper's laser), the sector laser's cost;
- gazebo: depth world, wheels motion.
The env runs random (uniform, pre-drawn) actions, resets included as they happen. The floor
replays the very same pybullet calls, in a separate client of the same world, with no env
logic around them: per step the base reset + closest-points query + the scan's rays (stage), or the
substeps of motor command + physics step + contact query, the pose read and the camera render
(gazebo); the reset calls wherever the env reset. Poses and wheel targets are precomputed from
an untimed identical run, so only the calls are timed. ratio_to_floor = floor ÷ env steps/s,
the median over the repeats of each back-to-back pair's ratio (a shared machine's load
changes between repeats more than within one).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np
import pybullet as p

from sguide.common.config import RANDOM_WORLD_DEFAULTS, SimConfig
from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.motion import WHEEL_MAX_TORQUE
from sguide.common.sim.scene import (
    BASE_Z,
    LEFT_WHEEL,
    RIGHT_WHEEL,
    WHEEL_RADIUS,
    WHEEL_SEPARATION,
    build_scene,
)
from sguide.common.sim.sensors import DepthCamera, Laser

WHEELS = [LEFT_WHEEL, RIGHT_WHEEL]


def _actions(env: TurtlebotEnv, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    return rng.uniform(low, high, size=(n, 2)).astype(np.float32)


def _run_env(env: TurtlebotEnv, actions: np.ndarray, seed: int, trace: list | None = None) -> float:
    """Seconds for len(actions) env steps (resets included); optionally record the poses."""
    env.reset(seed=seed)
    if trace is not None:
        trace.append(("reset", env.pose, None))
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, info = env.step(a)
        if trace is not None:
            trace.append(("step", info["pose"], info["velocity"]))
        if terminated or truncated:
            env.reset()
            if trace is not None:
                trace.append(("reset", env.pose, None))
    return time.perf_counter() - start


def _quat(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def _floor_stage(env: TurtlebotEnv, trace: list) -> float:
    """The kinematic laser step's calls alone, replayed over the recorded poses: the base
    reset and collision query (pybullet) and the scan (common/sim/raycast.py)."""
    client = p.connect(p.DIRECT)
    try:
        scene = build_scene(client, env.world)
        cfg = env.config
        laser = Laser(env.world, env.layout, cfg.laser_height, cfg.laser_rays)
        robot, obstacles = scene.robot, scene.obstacles
        poses = [(x, y, yaw) for _, (x, y, yaw), _ in trace[1:]]
        start = time.perf_counter()
        for x, y, yaw in poses:
            p.resetBasePositionAndOrientation(
                robot, [x, y, BASE_Z], _quat(yaw), physicsClientId=client
            )
            for body in obstacles:
                p.getClosestPoints(robot, body, 0.0, linkIndexA=-1, physicsClientId=client)
            laser.fractions((x, y, yaw))
        return time.perf_counter() - start
    finally:
        p.disconnect(physicsClientId=client)


def _floor_gazebo(env: TurtlebotEnv, trace: list) -> float:
    """The wheels/depth step's pybullet calls alone: substeps, contact queries, render."""
    cfg = env.config
    client = p.connect(p.DIRECT)
    try:
        scene = build_scene(client, env.world)
        camera = DepthCamera(client, env.layout, cfg.camera_height, cfg.camera_near)
        robot, obstacles = scene.robot, scene.obstacles
        p.setGravity(0, 0, -9.81, physicsClientId=client)
        p.setPhysicsEngineParameter(
            fixedTimeStep=1 / cfg.physics_hz,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            physicsClientId=client,
        )
        substeps = range(int(round(cfg.control_dt * cfg.physics_hz)))
        forces = [WHEEL_MAX_TORQUE, WHEEL_MAX_TORQUE]
        h = cfg.camera_height
        plan = []
        for kind, (x, y, yaw), vel in trace[1:]:
            eye, target = [x, y, h], [x + math.cos(yaw), y + math.sin(yaw), h]
            if kind == "step":
                turn = vel[1] * WHEEL_SEPARATION / 2
                targets = [(vel[0] - turn) / WHEEL_RADIUS, (vel[0] + turn) / WHEEL_RADIUS]
            else:
                targets = [[x, y, BASE_Z], _quat(yaw)]
            plan.append((kind == "step", targets, eye, target))
        w, hp, proj = camera.width, camera.height_px, camera.projection
        start = time.perf_counter()
        for is_step, targets, eye, target in plan:
            if is_step:
                for _ in substeps:
                    p.setJointMotorControlArray(
                        robot,
                        WHEELS,
                        p.VELOCITY_CONTROL,
                        targetVelocities=targets,
                        forces=forces,
                        physicsClientId=client,
                    )
                    p.stepSimulation(physicsClientId=client)
                    for body in obstacles:
                        p.getContactPoints(robot, body, physicsClientId=client)
                p.getBasePositionAndOrientation(robot, physicsClientId=client)
            else:
                p.resetBasePositionAndOrientation(
                    robot, [0, 0, 1e3], [0, 0, 0, 1], physicsClientId=client
                )
                p.performCollisionDetection(physicsClientId=client)
                p.resetBasePositionAndOrientation(
                    robot, targets[0], targets[1], physicsClientId=client
                )
                p.resetBaseVelocity(robot, [0, 0, 0], [0, 0, 0], physicsClientId=client)
                for wheel in WHEELS:
                    p.resetJointState(robot, wheel, 0.0, 0.0, physicsClientId=client)
                p.setJointMotorControlArray(
                    robot,
                    WHEELS,
                    p.VELOCITY_CONTROL,
                    targetVelocities=[0, 0],
                    forces=forces,
                    physicsClientId=client,
                )
                for body in obstacles:
                    p.getClosestPoints(robot, body, 0.0, physicsClientId=client)
            view = p.computeViewMatrix(eye, target, [0, 0, 1], physicsClientId=client)
            p.getCameraImage(
                w,
                hp,
                view,
                proj,
                shadow=0,
                renderer=p.ER_TINY_RENDERER,
                flags=p.ER_NO_SEGMENTATION_MASK,
                physicsClientId=client,
            )
        return time.perf_counter() - start
    finally:
        p.disconnect(physicsClientId=client)


def bench_case(
    name: str, world: str, floor, steps: int, repeats: int, seed: int, config: SimConfig
) -> dict:
    env = TurtlebotEnv(world=world, config=config)
    try:
        actions = _actions(env, steps, seed)
        trace: list = []
        _run_env(env, actions, seed, trace)  # untimed: warms up and records the floor's inputs
        resets = sum(kind == "reset" for kind, _, _ in trace) - 1
        env_rates, floor_rates = [], []
        for _ in range(repeats):
            env_rates.append(steps / _run_env(env, actions, seed))
            floor_rates.append(steps / floor(env, trace))
    finally:
        env.close()
    env_sps, floor_sps = statistics.median(env_rates), statistics.median(floor_rates)
    # The ratio of each repeat's pair (run back to back, so under the same load), median.
    ratio = statistics.median(f / e for f, e in zip(floor_rates, env_rates, strict=True))
    print(
        f"{name}: {env.motion} motion, {env.layout.kind} sensor, obs dim {env.layout.dim}, "
        f"{steps} steps with {resets} resets, {repeats} repeats"
    )
    print(f"  env   {env_sps:9.0f} steps/s  (runs: {', '.join(f'{r:.0f}' for r in env_rates)})")
    print(f"  floor {floor_sps:9.0f} steps/s  (runs: {', '.join(f'{r:.0f}' for r in floor_rates)})")
    print(f"  env costs {ratio:.2f}x its pybullet floor (median of the repeats' ratios)")
    return {
        "steps_per_s": round(env_sps, 1),
        "floor_steps_per_s": round(floor_sps, 1),
        "ratio_to_floor": round(ratio, 3),
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="sguide bench env",
        description=__doc__.split("\n\n")[0],
        epilog='Last line: {"stage": {steps_per_s, floor_steps_per_s, ratio_to_floor}, '
        '"stage_one_ray": {...}, "sector_laser": {rays_per_beam, cost_vs_one_ray, '
        'ratio_to_one_ray_floor}, "gazebo": {...}}',
    )
    parser.add_argument(
        "--steps", type=int, default=5000, help="env steps per repeat, stage world (default 5000)"
    )
    parser.add_argument(
        "--gazebo-steps",
        type=int,
        default=None,
        help="env steps per repeat, gazebo world (default steps/5)",
    )
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed repeats; medians reported (default 3)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the actions and episodes")
    args = parser.parse_args(argv)
    gazebo_steps = args.gazebo_steps if args.gazebo_steps is not None else max(1, args.steps // 5)
    if args.steps < 1 or gazebo_steps < 1 or args.repeats < 1:
        parser.error("--steps, --gazebo-steps and --repeats must be >= 1")
    default = SimConfig(laser_rays=RANDOM_WORLD_DEFAULTS["sim.laser_rays"])
    one_ray = SimConfig(laser_rays=1)
    stage = bench_case("stage", "stage", _floor_stage, args.steps, args.repeats, args.seed, default)
    # The same world with one ray per beam (the paper's laser): what the sector laser costs.
    single = bench_case(
        "stage, one ray per beam",
        "stage",
        _floor_stage,
        args.steps,
        args.repeats,
        args.seed,
        one_ray,
    )
    sector = {
        "rays_per_beam": default.laser_rays,
        "cost_vs_one_ray": round(single["steps_per_s"] / stage["steps_per_s"], 3),
        "ratio_to_one_ray_floor": round(single["floor_steps_per_s"] / stage["steps_per_s"], 3),
    }
    print(
        f"sector laser ({default.laser_rays} rays per beam): {sector['cost_vs_one_ray']:.2f}x the "
        f"one-ray env's step time, {sector['ratio_to_one_ray_floor']:.2f}x the one-ray floor"
    )
    result = {
        "stage": stage,
        "stage_one_ray": single,
        "sector_laser": sector,
        "gazebo": bench_case(
            "gazebo", "gazebo", _floor_gazebo, gazebo_steps, args.repeats, args.seed, default
        ),
    }
    print(json.dumps(result))
    return 0
