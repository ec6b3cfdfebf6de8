"""Scale every world file of a folder about the origin: a harder copy of a world set.

    python scripts/scale_worlds.py common/sim/worlds/heldout-field 0.8 runs/worlds/field-x0.8

Every length (arena, walls' thickness aside, boxes' centres and sizes, the start, the goal
area) is multiplied by FACTOR, so every passage narrows by the same factor while the robot
keeps its size; goals keep at least the robot's radius + 5 cm of clearance. Worlds whose
start no longer fits are left out (and named).
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import tomllib

from sguide.common.sim.world import (
    ROBOT_RADIUS,
    Box,
    WorldError,
    load_world,
    parse_world,
    world_files,
    world_to_toml,
)


def main() -> None:
    src, factor, out = Path(sys.argv[1]), float(sys.argv[2]), Path(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)
    for path in world_files(src):
        w = load_world(path)
        area = None if w.goal_area is None else tuple(v * factor for v in w.goal_area)
        scaled = replace(
            w,
            arena_size=(w.arena_size[0] * factor, w.arena_size[1] * factor),
            boxes=tuple(
                Box(
                    center=(b.center[0] * factor, b.center[1] * factor),
                    size=(b.size[0] * factor, b.size[1] * factor),
                    yaw=b.yaw,
                    height=b.height,
                )
                for b in w.boxes
            ),
            start=(w.start[0] * factor, w.start[1] * factor),
            clearance=max(w.clearance * factor, ROBOT_RADIUS + 0.05),
            goal_area=area,
        )
        text = world_to_toml(scaled, f"{path.name} scaled by {factor:g} (scripts/scale_worlds.py)")
        try:
            parse_world(tomllib.loads(text), str(out / path.name))
        except WorldError as e:
            print(f"left out: {e}")
            continue
        (out / path.name).write_text(text)
    print(f"{len(list(out.glob('*.toml')))} worlds in {out}")


if __name__ == "__main__":
    main()
