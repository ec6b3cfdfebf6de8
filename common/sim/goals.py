"""Episode starts and goals: goals uniform in the arena (or its goal area, where the world
file gives one), outside the exclusion square and at least `clearance` from every box and
wall, by rejection sampling."""

from __future__ import annotations

import math

import numpy as np

from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.world import World, WorldError

MAX_GOAL_TRIES = 10_000


def sample_goal(world: World, rng: np.random.Generator) -> tuple[float, float]:
    """One goal (x, y) drawn uniformly from the allowed region of `world`."""
    c = world.clearance
    if c * 2 >= min(world.arena_size):
        raise WorldError(f"{world.source}: goals.clearance: {c:g} m leaves no room in the arena")
    x0, y0, x1, y1 = world.goal_bounds()
    if x0 >= x1 or y0 >= y1:
        raise WorldError(
            f"{world.source}: goals.area: no room inside the arena at clearance {c:g} m"
        )
    for _ in range(MAX_GOAL_TRIES):
        x = float(rng.uniform(x0, x1))
        y = float(rng.uniform(y0, y1))
        if world.is_goal_allowed(x, y):
            return x, y
    raise WorldError(
        f"{world.source}: goals: no allowed goal in {MAX_GOAL_TRIES} tries; lower "
        "goals.exclude_center or goals.clearance, or free some space"
    )


def start_yaw(world: World, rng: np.random.Generator) -> float:
    """The world's start heading if it fixes one, else uniform in [−π, π)."""
    if world.start_yaw is not None:
        return world.start_yaw
    return float(rng.uniform(-math.pi, math.pi))


def sample_goal_set(
    world: World | str, n: int, seed: int
) -> list[tuple[tuple[float, float], float]]:
    """`n` (goal_xy, start_yaw) pairs, the same for the same seed: fixed evaluation sets.

    Pass each as `env.reset(options={"goal": goal_xy, "yaw": yaw})`. Draws goal then yaw from
    `np.random.default_rng(seed)`, the same order as `reset`, so pair 0 equals what
    `env.reset(seed=seed)` picks.
    """
    if n < 0:
        raise ValueError(f"sample_goal_set: n must be >= 0, got {n}")
    w = resolve_world(world)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        goal = sample_goal(w, rng)
        out.append((goal, start_yaw(w, rng)))
    return out
