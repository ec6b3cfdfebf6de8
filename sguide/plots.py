"""Drawing a figure's curves the way the paper does (matplotlib, the `plots` extra), and
checking a drawn PNG (size, not blank, every legend series' colour present).

Each series gets one colour; the PNG's text chunk `sguide-series` holds label -> colour, so a
reader (and `check_png`) can tell which colours must appear in the pixels.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sguide.figures import PANELS, Curve, Figure

SERIES_KEY = "sguide-series"
MIN_SIZE = (600, 300)


def pyplot():
    try:
        import matplotlib
    except ImportError:
        raise SystemExit(
            "sguide experiment: drawing figures needs matplotlib: pip install 'sguide[plots]'"
        ) from None
    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    return plt


def draw_figure(
    path: Path, fig: Figure, panels: dict[str, dict[str, Curve]], subtitle: str
) -> dict[str, str]:
    """Draw `panels` side by side into the PNG `path`; returns label -> colour (hex)."""
    plt = pyplot()
    from matplotlib.colors import to_hex

    labels = [s.label for s in fig.series if any(s.label in c for c in panels.values())]
    palette = plt.get_cmap("tab10").colors
    colours = {label: to_hex(palette[i % len(palette)]) for i, label in enumerate(labels)}
    evaluated = {s.label for s in fig.series if s.controller is not None}
    f, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), dpi=100)
    for ax, (panel, curves) in zip(np.atleast_1d(axes), panels.items(), strict=True):
        for label in labels:
            if label not in curves:
                continue
            c, colour = curves[label], colours[label]
            x, m, sd = np.array(c.env_step), np.array(c.mean), np.array(c.std)
            if label in evaluated:  # not trained: one flat line, as in the paper
                ax.plot(x, m, color=colour, linestyle="--", linewidth=2.5, label=label)
                continue
            ax.plot(x, m, color=colour, linewidth=2.5, label=label)
            ax.fill_between(x, m - sd, m + sd, color=colour, alpha=0.2, linewidth=0)
        ax.set_xlabel("env steps")
        ax.set_ylabel(PANELS[panel])
        ax.grid(alpha=0.3)
        if panel == "success":
            ax.set_ylim(-0.02, 1.02)
    if labels:
        np.atleast_1d(axes)[0].legend(fontsize=8, loc="best")
    f.suptitle(f"{fig.title}\n{subtitle}", fontsize=10)
    f.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    f.savefig(tmp, metadata={"Title": fig.title, SERIES_KEY: json.dumps(colours)})
    plt.close(f)
    tmp.replace(path)
    return colours


def check_png(path: Path, min_pixels: int = 10) -> list[str]:
    """What is wrong with a figure PNG (empty: nothing): smaller than MIN_SIZE, blank (almost
    all one colour), no `sguide-series` chunk, or a series whose colour is not drawn."""
    from PIL import Image

    try:
        image = Image.open(path)
        image.load()
    except OSError as e:
        return [f"{path}: not a readable PNG ({e})"]
    problems = []
    if image.width < MIN_SIZE[0] or image.height < MIN_SIZE[1]:
        problems.append(f"{path}: {image.width}x{image.height} is smaller than {MIN_SIZE}")
    pixels = np.asarray(image.convert("RGB")).reshape(-1, 3).astype(int)
    background = np.all(pixels == pixels[0], axis=1).mean()
    if background > 0.99:
        problems.append(f"{path}: blank ({background:.1%} of the pixels are one colour)")
    try:
        colours = json.loads(image.text[SERIES_KEY])
    except (AttributeError, KeyError, json.JSONDecodeError):
        return problems + [f"{path}: no {SERIES_KEY} text chunk naming the series"]
    if not colours:
        problems.append(f"{path}: no series drawn (no finished runs or baselines to draw)")
    for label, colour in colours.items():
        rgb = np.array([int(colour[i : i + 2], 16) for i in (1, 3, 5)])
        found = int(np.all(np.abs(pixels - rgb) <= 8, axis=1).sum())
        if found < min_pixels:
            problems.append(f"{path}: series {label!r} ({colour}) is not drawn ({found} pixels)")
    return problems
