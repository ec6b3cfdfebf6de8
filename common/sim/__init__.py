"""pybullet Turtlebot 2 navigation: worlds, sensors, episodes and reward as Gymnasium envs.

Importing this package registers `sguide/Stage-v0` (world "stage") and `sguide/Gazebo-v0`
(world "gazebo"); both take `world=` (shipped name, path, or World) and `config=SimConfig`:

    import gymnasium as gym, common.sim
    env = gym.make("sguide/Stage-v0", world="my_room.toml", config=SimConfig(motion="wheels"))
    env = TurtlebotEnv(world="stage", config=SimConfig())  # direct, without gym wrappers

`TurtlebotEnv(world=None, config=None)`; `world=None` uses `config.world` (the registered ids
pass `world=`, so with gym.make the id's world wins unless `world=` is given). Attributes:
`world` (World), `layout` (common.obs.ObsLayout), `config` (SimConfig), `motion`
("kinematic" | "wheels"; config.motion "auto" = kinematic for laser worlds, wheels for
depth), `pose` (x, y, yaw), `goal`, `distance`, `velocity`, `steps`, `client` (pybullet id).

- action_space: Box([v_min, −w_max], [v_max, w_max]) float32; out-of-range commands are
  clipped, non-finite ones raise ValueError.
- observation_space: Box float32 of `layout.dim` (124 for the default laser): stacked
  frames oldest first, then executed (v, w), then the goal (x forward, y left) in metres.
  After reset every stacked slot holds the first frame and (v, w) = (0, 0).
- reset(seed=None, options={"goal": (x, y), "yaw": float, "start": (x, y)}): each option
  optional; by default the start is the world's, the goal is sampled (uniform, outside the
  exclusion square, ≥ clearance from boxes and walls), then the heading (world's start yaw
  or uniform). Raises ValueError if the start collides.
- step(a) -> obs, reward, terminated, truncated, info. Reward (Eq. 1): crash −5 (terminal;
  takes precedence), reach d < 0.3 m +5 (terminal), else (d_prev − d)·cos(w) − 0.01 with w
  the executed (clipped) command; after max_steps (200) truncated=True, terminated=False.
  Stepping a finished episode raises RuntimeError.
- info: distance (m), pose (x, y, yaw), goal (x, y), event (None | "reach" | "crash" |
  "timeout"), ranges (latest scan in metres as the observation reads it, float64 [beams];
  depth worlds: the centre image row as ranges [width]), scan (laser worlds: the latest scan
  as a driver reports it, REP-117: inf no return, NaN invalid), velocity (commanded v, w),
  steps (in this episode).
- world "random" (config.world): generated worlds (worldgen.py), a new one drawn from the
  reset's seed every `config.world_every` episodes; a reset given a goal keeps the world.
  `set_world(world)` moves an env to another world of the same sensor (resetSimulation:
  nothing leaks). `realism` (realism.py): laser noise and REP-117 dropouts, command
  latency, wheel tracking error and slip; config.realism "auto" = on only for "random".
- Collision: kinematic mode, any overlap of the base cylinder with a wall or box at the
  end of the step (getClosestPoints); wheels mode, any contact of any robot link with them
  during the physics substeps. The floor never counts. In an actor's env (`training=True`,
  `training_env(cfg)`) a step that ends with the base within sim.train_crash_margin m of an
  obstacle is a crash too.
- Same seed and actions give the same trajectory in both modes (wheels-mode resets drop
  pybullet's contact caches).
- close() disconnects its own p.DIRECT client; several envs coexist in one process.

Helpers: `layout_for(cfg, world) -> ObsLayout`, `resolve_world(name_or_path) -> World`,
`generate_world(seed) -> Generated` (worldgen.py), `world_problems(world, clearance)`
(occupancy.py: the reachability check),
`load_world(path) -> World`, `shipped_worlds() -> list[str]`, `WorldError(ValueError)`,
`sample_goal(world, rng) -> (x, y)`, `sample_goal_set(world, n, seed) -> [((x, y), yaw)]`
(deterministic; pass as reset options for fixed evaluation sets).
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from sguide.common.sim.env import TurtlebotEnv, layout_for, motion_for, training_env
from sguide.common.sim.goals import sample_goal, sample_goal_set, start_yaw
from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.world import (
    Box,
    World,
    WorldError,
    load_world,
    shipped_worlds,
)

ENV_IDS = {"sguide/Stage-v0": "stage", "sguide/Gazebo-v0": "gazebo"}

for _env_id, _world in ENV_IDS.items():
    if _env_id not in registry:
        register(
            id=_env_id, entry_point="sguide.common.sim.env:TurtlebotEnv", kwargs={"world": _world}
        )

__all__ = [
    "ENV_IDS",
    "Box",
    "TurtlebotEnv",
    "World",
    "WorldError",
    "layout_for",
    "load_world",
    "motion_for",
    "resolve_world",
    "sample_goal",
    "sample_goal_set",
    "shipped_worlds",
    "start_yaw",
    "training_env",
]
