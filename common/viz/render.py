"""Draw a saved recording as a PNG: the map with trajectories, and the switch-usage curve.

    python -m sguide.common.viz.render runs/<id>/viz/*.rrd -o docs/viz.png [--episodes 12] [--actor 0]

For docs and headless checks (the Rerun viewer needs a GPU or a Vulkan rasteriser). It reads
the .rrd back with `common.viz_read` and draws with Pillow (a dependency of rerun-sdk), using
the colours the live view uses: trajectories per step by controller, goals, end markers by
event, the robot and its latest laser scan.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from sguide.common.types import CONTROLLERS
from sguide.common.viz.read import (
    decode_trajectory,
    episode_marks,
    episode_rows,
    last_with,
    read_rrd,
    scalar_series,
    unpack_color,
)
from sguide.common.viz.world import CONTROLLER_COLORS, EVENT_COLORS, GOAL_COLOR, ROBOT_RADIUS

BACKGROUND = (250, 250, 250)
INK = (40, 40, 40)


class _Map:
    """World metres → pixels, y up."""

    def __init__(self, half_w: float, half_h: float, left: int, top: int, size: int) -> None:
        self.scale = size / (2 * max(half_w, half_h))
        self.cx, self.cy = left + size / 2, top + size / 2

    def px(self, xy: Any) -> tuple[float, float]:
        return self.cx + xy[0] * self.scale, self.cy - xy[1] * self.scale

    def circle(self, draw: ImageDraw.ImageDraw, xy: Any, radius_m: float, **kw: Any) -> None:
        x, y = self.px(xy)
        r = max(2.0, radius_m * self.scale)
        draw.ellipse([x - r, y - r, x + r, y + r], **kw)


def _actors(rows: dict[str, list]) -> list[str]:
    found = {e.split("/")[2] for e in rows if e.startswith("world/actors/") and e.count("/") >= 3}
    return sorted(found, key=lambda a: (not a.isdigit(), int(a) if a.isdigit() else 0, a))


def _draw_map(
    draw: ImageDraw.ImageDraw, rows: dict[str, list], m: _Map, actors: list[str], episodes: int
) -> None:
    for entity, width in (("world/static/obstacles", 3), ("world/static/arena", 4)):
        row = last_with(rows.get(entity, []), "LineStrips2D:strips")
        for strip in (row or {}).get("LineStrips2D:strips", []):
            draw.line([m.px(p) for p in strip], fill=INK, width=width)
    for actor in actors:
        for final in list(episode_rows(rows, actor).values())[-episodes:]:
            if final.get("LineStrips2D:strips"):
                points, controllers = decode_trajectory(final)
                for i, c in enumerate(controllers):
                    draw.line(
                        [m.px(points[i]), m.px(points[i + 1])], fill=CONTROLLER_COLORS[c], width=3
                    )
            if final.get("Points2D:positions"):
                for label, xy in episode_marks(final).items():
                    if label == "goal":
                        m.circle(draw, xy, 0.3, outline=GOAL_COLOR, width=2)
                    else:
                        m.circle(draw, xy, 0.1, fill=EVENT_COLORS[label])
        laser = last_with(rows.get(f"world/actors/{actor}/laser", []), "LineStrips2D:strips")
        for a, b in (laser or {}).get("LineStrips2D:strips", []):
            draw.line([m.px(a), m.px(b)], fill=(255, 150, 150), width=1)
        robot = last_with(rows.get(f"world/actors/{actor}/robot", []), "Points2D:positions")
        if robot:
            xy = robot["Points2D:positions"][0]
            color = unpack_color(robot["Points2D:colors"][0])[:3]
            m.circle(draw, xy, ROBOT_RADIUS, fill=color, outline=INK)
            if robot.get("Arrows2D:vectors"):
                v = robot["Arrows2D:vectors"][0]
                draw.line([m.px(xy), m.px((xy[0] + v[0], xy[1] + v[1]))], fill=INK, width=3)


def _draw_usage(
    draw: ImageDraw.ImageDraw, rows: dict[str, list], actor: str, box: tuple[int, int, int, int]
) -> None:
    """Per-episode controller shares of `actor` (a moving average over 10 episodes)."""
    left, top, right, bottom = box
    draw.rectangle(box, outline=INK)
    draw.text((left + 6, top + 4), f"switch usage, actor {actor} (10-episode mean)", fill=INK)
    for i, name in enumerate(CONTROLLERS):
        steps, values = scalar_series(rows.get(f"curves/usage/{actor}/{name}", []), "episode")
        if len(values) < 2:
            continue
        k = min(10, len(values))
        smooth = np.convolve(values, np.ones(k) / k, mode="valid")
        xs = np.linspace(left + 4, right - 4, len(smooth))
        ys = bottom - 4 - smooth * (bottom - top - 24)
        draw.line(list(zip(xs, ys, strict=True)), fill=CONTROLLER_COLORS[i], width=2)


def _legend(draw: ImageDraw.ImageDraw, x: int, y: int) -> None:
    items = [(n.upper(), c) for n, c in zip(CONTROLLERS, CONTROLLER_COLORS, strict=True)]
    items += [(e, c) for e, c in EVENT_COLORS.items()] + [("goal", GOAL_COLOR)]
    for label, color in items:
        draw.rectangle([x, y + 3, x + 14, y + 13], fill=color)
        draw.text((x + 20, y + 2), label, fill=INK)
        y += 18


def render(
    paths: list[Path], out: Path, episodes: int = 12, actor: str | None = None, size: int = 640
) -> Path:
    rows = read_rrd(paths)
    arena = last_with(rows.get("world/static/arena", []), "LineStrips2D:strips")
    if arena is None:
        raise ValueError(
            f"{', '.join(map(str, paths))}: no world/static/arena logged (call Viz.log_world)"
        )
    corners = np.asarray(arena["LineStrips2D:strips"][0])
    half_w, half_h = np.abs(corners).max(axis=0) * 1.04
    actors = _actors(rows) if actor is None else [actor]
    img = Image.new("RGB", (size + 300, size + 20), BACKGROUND)
    draw = ImageDraw.Draw(img)
    _draw_map(draw, rows, _Map(half_w, half_h, 10, 10, size), actors, episodes)
    draw.text(
        (size + 24, 14), f"last {episodes} episodes of actor(s) {', '.join(actors)}", fill=INK
    )
    _legend(draw, size + 24, 40)
    if actors:
        _draw_usage(draw, rows, actors[0], (size + 20, 220, size + 290, 420))
    out.parent.mkdir(parents=True, exist_ok=True)
    img.save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m sguide.common.viz.render",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("rrd", nargs="+", type=Path, help=".rrd files of one run")
    ap.add_argument("-o", "--out", type=Path, required=True, help="PNG to write")
    ap.add_argument("--episodes", type=int, default=12, help="most recent episodes drawn per actor")
    ap.add_argument("--actor", default=None, help="only this actor (default all)")
    args = ap.parse_args(argv)
    missing = [str(p) for p in args.rrd if not p.is_file()]
    if missing:
        ap.error(f"no such file: {', '.join(missing)}")
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    print(render(args.rrd, args.out, args.episodes, args.actor))
    return 0


if __name__ == "__main__":
    sys.exit(main())
