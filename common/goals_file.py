"""Goals files: fixed episodes (world, start pose and heading, goal) for `sguide eval --goals`.

A goals file is TOML, one `[[episodes]]` table per episode, run in file order; each names
its world (a shipped name, or a world file's path relative to the goals file), the start
(x, y), the heading `yaw` and the goal (x, y). `FORMAT_EXAMPLE` below shows it (docs/training.md and
`sguide eval --help` show the same).

Every key of an episode is required (`world` may come from the top of the file instead);
no other key is allowed. A start must leave the robot's footprint free (at least
`ROBOT_RADIUS` from every box and wall); a goal must lie inside the arena and outside every
box (the world's `goals.clearance` is the sampler's rule, not required here: a benchmark
chooses its own goals). `read_goals_file` checks every entry before anything runs and
raises `GoalsFileError` listing each bad one by index and world; `write_goals_file` writes
the format (what `read_goals_file` reads back equal).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sguide.common.atomic import atomic_write_bytes
from sguide.common.config import read_toml
from sguide.common.sim.world import (
    RANDOM_WORLD,
    WORLDS_DIR,
    World,
    WorldError,
    load_world,
    shipped_worlds,
)

FORMAT_EXAMPLE = """\
world = "stage"           # optional: the world of the episodes that name none

[[episodes]]
world = "office"          # a shipped name, or a world file path relative to this file
start = [0.0, 0.0]        # x, y (m): the robot radius (0.176 m) clear of every box and wall
yaw = 1.5708              # heading at the start (rad; 0: along +x)
goal = [3.0, -2.0]        # x, y (m): inside the arena, not inside a box

[[episodes]]              # in world "stage"
start = [0.0, 0.0]
yaw = 0.0
goal = [3.0, 3.0]
"""
_TOP_KEYS = {"world", "episodes"}
_EPISODE_KEYS = {"world", "start", "yaw", "goal"}
MAX_LISTED = 20  # problems listed in one error; the rest are counted


class GoalsFileError(ValueError):
    """A bad goals file: the message names the file and each bad entry (index, world)."""


@dataclass(frozen=True)
class FixedEpisode:
    """One episode of a goals file. `world` is as the file gives it: a shipped name or a
    world file's path (relative to the goals file, or absolute); to `write_goals_file`, a
    Path is written relative to the goals file."""

    world: str | Path
    start: tuple[float, float]
    yaw: float
    goal: tuple[float, float]


@dataclass(frozen=True)
class GoalsFile:
    """A read and checked goals file: its episodes in file order and, for each world text
    they name, the World."""

    path: Path
    episodes: tuple[FixedEpisode, ...]
    worlds: dict[str, World]

    def by_world(self) -> list[tuple[World, list[tuple[int, FixedEpisode]]]]:
        """The episodes grouped by world (one group per world file, in order of first
        appearance), each as (index in the file, episode)."""
        groups: dict[str, tuple[World, list[tuple[int, FixedEpisode]]]] = {}
        for i, episode in enumerate(self.episodes):
            world = self.worlds[str(episode.world)]
            groups.setdefault(str(Path(world.source).resolve()), (world, []))[1].append(
                (i, episode)
            )
        return list(groups.values())


class _Bad(Exception):
    """What is wrong with one episode (caught per entry, listed in the GoalsFileError)."""


def _pair(value: Any, key: str) -> tuple[float, float]:
    """The (x, y) of a TOML value."""
    if not isinstance(value, list) or len(value) != 2:
        raise _Bad(f"{key}: expected a list of 2 numbers [x, y], got {value!r}")
    return _number(value[0], f"{key}[0]"), _number(value[1], f"{key}[1]")


def _number(value: Any, key: str) -> float:
    """A finite float of a TOML value."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _Bad(f"{key}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise _Bad(f"{key}: expected a finite number, got {value!r}")
    return float(value)


def _fmt(xy: tuple[float, float]) -> str:
    return f"({xy[0]:g}, {xy[1]:g})"


def goal_problem(world: World, goal: tuple[float, float]) -> str | None:
    """Why `goal` cannot be a goal in `world` (None: it can): outside the arena or inside a box."""
    hx, hy = world.half_extents
    if world.wall_distance(*goal) <= 0:
        return f"goal {_fmt(goal)} is outside the arena (|x| < {hx:g}, |y| < {hy:g})"
    for k, box in enumerate(world.boxes):
        if box.distance(*goal) <= 0:
            return f"goal {_fmt(goal)} is inside obstacle boxes[{k}]"
    return None


class _Worlds:
    """The worlds a goals file names, each read once (a bad one's problem kept too)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.loaded: dict[str, World | _Bad] = {}

    def get(self, text: str) -> World:
        if text not in self.loaded:
            try:
                self.loaded[text] = self._load(text)
            except _Bad as e:
                self.loaded[text] = e
        found = self.loaded[text]
        if isinstance(found, _Bad):
            raise found
        return found

    def _load(self, text: str) -> World:
        if text == RANDOM_WORLD:
            raise _Bad("world 'random' is not one world: give a shipped name or a world file")
        if text in shipped_worlds():
            path = WORLDS_DIR / f"{text}.toml"
        else:
            path = Path(text).expanduser()
            if not path.is_absolute():
                path = self.folder / path
            if not path.is_file():
                raise _Bad(
                    f"unknown world {text!r}: neither a shipped name "
                    f"({', '.join(shipped_worlds())}) nor a world file ({path} not found)"
                )
        try:
            return load_world(path)
        except WorldError as e:
            raise _Bad(str(e)) from None


def read_goals_file(path: str | Path) -> GoalsFile:
    """Read and check a goals file (the format above). GoalsFileError names the file and,
    for each bad episode, its index, its world and the problem; nothing is returned unless
    every episode is good."""
    path = Path(path)
    data = read_toml(path, GoalsFileError, "goals file")
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise GoalsFileError(
            f"{path}: {unknown[0]}: unknown key (allowed at the top: world, [[episodes]])"
        )
    default_world = data.get("world")
    if default_world is not None and (not isinstance(default_world, str) or not default_world):
        raise GoalsFileError(f"{path}: world: expected a world name or path, got {default_world!r}")
    raw = data.get("episodes")
    if not isinstance(raw, list) or not raw:
        got = "none" if raw is None else repr(raw)
        raise GoalsFileError(
            f"{path}: episodes: expected one or more [[episodes]] tables, got {got}"
        )
    worlds = _Worlds(path.parent)
    problems: list[str] = []
    episodes: list[FixedEpisode] = []
    for i, entry in enumerate(raw):
        try:
            episodes.append(_read_episode(entry, default_world, worlds))
        except _Bad as e:
            world = entry.get("world", default_world) if isinstance(entry, dict) else None
            problems.append(f"episodes[{i}] (world {world!r}): {e}")
    if problems:
        listed = problems[:MAX_LISTED]
        if len(problems) > MAX_LISTED:
            listed.append(f"... and {len(problems) - MAX_LISTED} more bad episodes")
        raise GoalsFileError(
            f"{path}: {len(problems)} of {len(raw)} episodes are bad:\n  " + "\n  ".join(listed)
        )
    return GoalsFile(
        path, tuple(episodes), {str(e.world): worlds.get(str(e.world)) for e in episodes}
    )


def _read_episode(entry: Any, default_world: str | None, worlds: _Worlds) -> FixedEpisode:
    """One [[episodes]] table as a FixedEpisode; _Bad says its first problem."""
    if not isinstance(entry, dict):
        raise _Bad(f"expected a table, got {entry!r}")
    unknown = sorted(set(entry) - _EPISODE_KEYS)
    if unknown:
        raise _Bad(f"{unknown[0]}: unknown key (allowed: {', '.join(sorted(_EPISODE_KEYS))})")
    missing = [k for k in ("start", "yaw", "goal") if k not in entry]
    if "world" not in entry and default_world is None:
        missing.insert(0, "world")
    if missing:
        raise _Bad(f"missing key(s): {', '.join(missing)}")
    text = entry.get("world", default_world)
    if not isinstance(text, str) or not text:
        raise _Bad(f"world: expected a world name or path, got {text!r}")
    start, yaw = _pair(entry["start"], "start"), _number(entry["yaw"], "yaw")
    goal = _pair(entry["goal"], "goal")
    world = worlds.get(text)
    problem = world.start_problem(*start) or goal_problem(world, goal)
    if problem:
        raise _Bad(problem)
    return FixedEpisode(text, start, yaw, goal)


def world_text(world: str | Path, goals_path: str | Path) -> str:
    """How a goals file at `goals_path` names `world`: a string as it is (a shipped name, or a
    path already relative to the goals file); a Path relative to the goals file's folder."""
    if isinstance(world, str):
        return world
    folder = Path(goals_path).resolve().parent
    return Path(os.path.relpath(Path(world).resolve(), folder)).as_posix()


def _toml_value(value: str | float | tuple[float, float], what: str) -> str:
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(value, tuple | list):
        return f"[{', '.join(_toml_value(v, what) for v in value)}]"
    if not math.isfinite(value):
        raise GoalsFileError(f"{what}: expected a finite number, got {value!r}")
    return repr(float(value))


def write_goals_file(path: str | Path, episodes: Iterable[FixedEpisode], header: str = "") -> Path:
    """Write `episodes` as a goals file at `path` (atomically); `header` becomes leading `#`
    comment lines. A world given as a Path is written relative to the goals file
    (`world_text`). The file is not checked against its worlds: `read_goals_file` does that."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    count = 0
    for i, e in enumerate(episodes):
        where = f"{path}: episodes[{i}]"
        lines += ["", "[[episodes]]", f"world = {_toml_value(world_text(e.world, path), where)}"]
        lines += [f"start = {_toml_value(tuple(e.start), f'{where}.start')}"]
        lines += [f"yaw = {_toml_value(e.yaw, f'{where}.yaw')}"]
        lines += [f"goal = {_toml_value(tuple(e.goal), f'{where}.goal')}"]
        count += 1
    if not count:
        raise GoalsFileError(f"{path}: no episodes to write")
    return atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
