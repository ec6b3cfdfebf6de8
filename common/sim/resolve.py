"""`resolve_world`: a World from a shipped name, a path, "random", or a World.

Above both world.py (the format) and worldgen.py (the generator, which builds on it).
"""

from __future__ import annotations

from pathlib import Path

from sguide.common.sim.world import (
    RANDOM_WORLD,
    WORLDS_DIR,
    World,
    WorldError,
    load_world,
    shipped_worlds,
)
from sguide.common.sim.worldgen import generate_world


def resolve_world(world: str | Path | World) -> World:
    """A World from a shipped name ("stage", "gazebo"), a path to a TOML file, or a World.

    "random" gives the first world of the training seed space (common/sim/worldgen.py): the
    world an env with `--world random` shows before its first reset draws its own."""
    if isinstance(world, World):
        return world
    text = str(world)
    if text == RANDOM_WORLD:
        return generate_world(0).world
    if text in shipped_worlds():
        return load_world(WORLDS_DIR / f"{text}.toml")
    p = Path(text).expanduser()
    if p.suffix == ".toml" or p.exists() or "/" in text:
        return load_world(p)
    raise WorldError(
        f"unknown world {text!r}: give a shipped name ({', '.join(shipped_worlds())}) "
        "or the path to a world .toml file"
    )
