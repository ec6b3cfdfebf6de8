"""Evaluating a controller (PID, OA, random, the MoveBase and Oracle planners) or a trained
DDPG policy alone (no noise, switch off): `run_episodes` over fixed episodes, `EvalResult`
(the rates, and how the successful episodes drove), `pooled` over several worlds. The
command `sguide eval` is sguide/eval_cli.py.

How the successes drove (`EvalResult.drive`, null where none succeeded): the mean time to
goal (steps × sim.control_dt), the mean path length (the way between consecutive poses
from the reset on), the smallest clearance of all of them and the mean of each one's
smallest. Clearance is the base's edge's distance to the nearest box or wall (centre
distance − ROBOT_RADIUS) over every pose from the reset on.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sguide.common.config import Config
from sguide.common.controllers import Controllers, clip_action
from sguide.common.planners import PLANNERS
from sguide.common.progress import Progress
from sguide.common.sim.world import ROBOT_RADIUS

if TYPE_CHECKING:
    from sguide.common.sim.world import World

ActFn = Callable[[np.ndarray, dict], np.ndarray]
CONTROLLER_NAMES = ("pid", "oa", "random", *PLANNERS)
# One --episodes-out line: the world (file stem or name) and the episode's index in its
# goal set or goals file, then the Episode's figures.
EPISODE_KEYS = (
    "world", "index", "goal", "start", "yaw", "event", "steps", "time_s", "path_m",
    "min_clearance_m", "return",
)  # fmt: skip


def clearance(world: World, x: float, y: float) -> float:
    """How far the base's edge is from the nearest box or wall (m; negative: overlapping)."""
    return world.obstacle_distance(x, y) - ROBOT_RADIUS


@dataclass(frozen=True)
class Episode:
    """One episode's end and the way it drove: `path_m` sums the distances between
    consecutive poses, `min_clearance_m` is the smallest `clearance` over every pose from
    the reset on, `time_s` = steps × sim.control_dt."""

    goal: tuple[float, float]
    start: tuple[float, float]
    yaw: float
    event: str  # reach, crash or timeout
    steps: int
    time_s: float
    path_m: float
    min_clearance_m: float
    total_return: float

    def line(self, world: str, index: int) -> dict:
        """Its --episodes-out line (EPISODE_KEYS)."""
        return {
            "world": world,
            "index": index,
            "goal": list(self.goal),
            "start": list(self.start),
            "yaw": self.yaw,
            "event": self.event,
            "steps": self.steps,
            "time_s": self.time_s,
            "path_m": self.path_m,
            "min_clearance_m": self.min_clearance_m,
            "return": self.total_return,
        }

    @classmethod
    def from_line(cls, line: dict) -> tuple[str, int, Episode]:
        """(world, index, episode) of an --episodes-out line; KeyError, TypeError or
        ValueError if it is not one."""
        goal, start = line["goal"], line["start"]
        episode = cls(
            goal=(float(goal[0]), float(goal[1])),
            start=(float(start[0]), float(start[1])),
            yaw=float(line["yaw"]),
            event=str(line["event"]),
            steps=int(line["steps"]),
            time_s=float(line["time_s"]),
            path_m=float(line["path_m"]),
            min_clearance_m=float(line["min_clearance_m"]),
            total_return=float(line["return"]),
        )
        return str(line["world"]), int(line["index"]), episode


@dataclass
class EvalResult:
    success_rate: float
    crash_rate: float
    timeout_rate: float
    mean_return: float
    episodes: int
    mean_steps: float = 0.0
    events: tuple[str, ...] = ()  # each episode's end: reach, crash or timeout, in goal order
    records: tuple[Episode, ...] = ()  # each episode, in goal order

    def summary(self) -> dict[str, float | int]:
        """The rates (what the evaluator's eval.csv and the training summaries keep)."""
        return {
            "success_rate": self.success_rate,
            "crash_rate": self.crash_rate,
            "timeout_rate": self.timeout_rate,
            "mean_return": self.mean_return,
            "episodes": self.episodes,
        }

    def drive(self) -> dict[str, float | None]:
        """How the successful episodes drove (None where none succeeded): mean time to goal
        (s), mean path length (m), the smallest clearance of all (m) and the mean of each
        one's smallest (m). Over the episodes themselves, so pooled results weigh each
        world by its successes."""
        reached = [e for e in self.records if e.event == "reach"]
        if not reached:
            return dict.fromkeys(DRIVE_KEYS)
        mins = [e.min_clearance_m for e in reached]
        return {
            "time_to_goal_s": float(np.mean([e.time_s for e in reached])),
            "path_length_m": float(np.mean([e.path_m for e in reached])),
            "min_clearance_m": float(min(mins)),
            "mean_min_clearance_m": float(np.mean(mins)),
        }

    def report(self) -> dict[str, float | int | None]:
        """Every figure `sguide eval` prints: the rates, then how the successes drove."""
        return self.summary() | self.drive()


DRIVE_KEYS = ("time_to_goal_s", "path_length_m", "min_clearance_m", "mean_min_clearance_m")


def run_episodes(
    env,
    act: ActFn,
    goals: list,
    progress: Progress | None = None,
    on_step: Callable[[int, dict], None] | None = None,
    starts: list | None = None,
) -> EvalResult:
    """Run one episode per (goal, yaw) in `goals` with `act(obs, info)` choosing actions,
    each from `starts[i]` (x, y) if given, else from the world's start;
    `on_step(episode, info)` (optional) sees the info of every reset and step."""
    if starts is not None and len(starts) != len(goals):
        raise ValueError(f"run_episodes: {len(starts)} starts for {len(goals)} goals")
    dt = env.unwrapped.config.control_dt
    records: list[Episode] = []
    for i, (goal, yaw) in enumerate(goals):
        options = {"goal": tuple(goal), "yaw": float(yaw)}
        if starts is not None:
            options["start"] = tuple(starts[i])
        obs, info = env.reset(seed=i, options=options)
        world = env.unwrapped.world  # a reset given a goal keeps the world all episode
        start = last = info["pose"][:2]
        path, nearest = 0.0, clearance(world, *start)
        if on_step:
            on_step(i, info)
        total, n, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs, info))
            if on_step:
                on_step(i, info)
            x, y = info["pose"][:2]
            path += math.hypot(x - last[0], y - last[1])
            nearest = min(nearest, clearance(world, x, y))
            last = (x, y)
            total += float(reward)
            n += 1
            done = terminated or truncated
        event = info.get("event") or "timeout"
        records.append(Episode(
            goal=(float(goal[0]), float(goal[1])), start=(float(start[0]), float(start[1])),
            yaw=float(yaw), event=event, steps=n, time_s=n * dt, path_m=path,
            min_clearance_m=nearest, total_return=total,
        ))  # fmt: skip
        if progress:
            reached = sum(e.event == "reach" for e in records)
            progress.update(i + 1, f"success {reached / len(records):.2f}")
    return from_episodes(records)


def from_episodes(records: list[Episode]) -> EvalResult:
    """The rates and means of these episodes."""
    n = len(records)
    events = tuple(e.event for e in records)
    return EvalResult(
        success_rate=events.count("reach") / n,
        crash_rate=events.count("crash") / n,
        timeout_rate=events.count("timeout") / n,
        mean_return=float(np.mean([e.total_return for e in records])),
        episodes=n,
        mean_steps=float(np.mean([e.steps for e in records])),
        events=events,
        records=tuple(records),
    )


def pooled(results: list[EvalResult]) -> EvalResult:
    """The rates and means over all episodes of several evaluations (the drive figures over
    all their successes: weighted by successes, the smallest clearance of all)."""
    return from_episodes([e for r in results for e in r.records])


def controller_act(
    name: str, layout, cfg: Config, seed: int, world_of: Callable[[], World] | None = None
) -> ActFn:
    """An act function for a heuristic controller or a planner baseline alone.

    OA alone has no DDPG policy to take v from: it drives at `controllers.oa_alone_v`. The
    planners (common/planners) read the world the env runs now from `world_of()`."""
    if name in PLANNERS:
        if world_of is None:
            raise ValueError(f"controller {name!r} needs the world: pass world_of")
        from sguide.common.planners.move_base import MoveBase  # networkx only when planning

        return MoveBase(name, world_of, layout, cfg.sim)
    ctl = Controllers(layout, cfg.controllers, cfg.sim)
    rng = np.random.default_rng(seed)
    cruise = cfg.controllers.oa_alone_v
    if name == "pid":
        return lambda obs, info: ctl.pid(obs, info.get("guidance_goal"))
    if name == "oa":
        return lambda obs, info: ctl.oa(obs, cruise)
    if name == "random":
        low = np.array([cfg.sim.v_min, -cfg.sim.w_max])
        high = np.array([cfg.sim.v_max, cfg.sim.w_max])
        return lambda obs, info: clip_action(rng.uniform(low, high), cfg.sim)
    raise ValueError(f"unknown controller {name!r}: choose {', '.join(CONTROLLER_NAMES)}")


def policy_act(policy) -> ActFn:
    """DDPG alone: the deterministic action, no noise, no switch."""
    return lambda obs, info: policy.act(obs)


def format_table(result: EvalResult, title: str) -> str:
    drive = result.drive()

    def figure(key: str, digits: int) -> str:
        return "-" if drive[key] is None else f"{drive[key]:.{digits}f}"

    rows = [
        ("episodes", f"{result.episodes}"),
        ("success rate", f"{result.success_rate:.3f}"),
        ("crash rate", f"{result.crash_rate:.3f}"),
        ("time-out rate", f"{result.timeout_rate:.3f}"),
        ("mean return", f"{result.mean_return:.3f}"),
        ("mean steps", f"{result.mean_steps:.1f}"),
        ("successes:", ""),
        ("  time to goal (s)", figure("time_to_goal_s", 2)),
        ("  path length (m)", figure("path_length_m", 2)),
        ("  min clearance (m)", figure("min_clearance_m", 3)),
        ("  mean min clearance (m)", figure("mean_min_clearance_m", 3)),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [title, "-" * (width + 12)]
    lines += [f"{k:<{width}}  {v:>9}".rstrip() for k, v in rows]
    return "\n".join(lines)
