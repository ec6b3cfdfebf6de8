"""Rerun component batches built straight from numpy, for the per-episode and per-slot rows.

The SDK's archetype constructors validate and convert every field in Python (tens of
microseconds each, more inside a busy actor); here the arrays are built directly in the
Arrow types Rerun declares and wrapped as `rr.DescribedComponentBatch` (the SDK's
`ComponentBatchLike` protocol). At import the types are compared with the SDK's own; if a
future SDK differs, every function falls back to the archetypes' `from_fields`.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

import numpy as np

from sguide.common.viz.lazy import pa, rr


@functools.cache
def _types() -> SimpleNamespace:
    """The Arrow types and component descriptors, built at the first call (not at import:
    Rerun and pyarrow load on first use, common/viz/lazy.py)."""
    vec2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
    strips = pa.list_(pa.field("item", vec2, nullable=False))
    c = rr.components
    return SimpleNamespace(
        vec2=vec2,
        strips=strips,
        fast=(
            getattr(c.LineStrip2DBatch, "_ARROW_DATATYPE", None) == strips
            and getattr(c.Position2DBatch, "_ARROW_DATATYPE", None) == vec2
            and getattr(c.Vector2DBatch, "_ARROW_DATATYPE", None) == vec2
            and getattr(c.ColorBatch, "_ARROW_DATATYPE", None) == pa.uint32()
        ),
        strips_d=rr.LineStrips2D.descriptor_strips(),
        strip_colors_d=rr.LineStrips2D.descriptor_colors(),
        positions_d=rr.Points2D.descriptor_positions(),
        centers_d=rr.Ellipses2D.descriptor_centers(),
        origins_d=rr.Arrows2D.descriptor_origins(),
        vectors_d=rr.Arrows2D.descriptor_vectors(),
    )


class _Arrow:
    """A ready pyarrow array as a `ComponentBatchLike`."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _vec2(xy: np.ndarray) -> pa.Array:
    flat = np.ascontiguousarray(xy, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=_types().vec2)


def line_strips(segs: np.ndarray, colors: np.ndarray | None = None) -> list:
    """LineStrips2D strips (+ packed uint32 colours) of two-point segments [n, 2, 2]."""
    t = _types()
    if not t.fast:
        return rr.LineStrips2D.from_fields(strips=segs, colors=colors).as_component_batches()
    n = len(segs)
    offsets = pa.array(np.arange(0, 2 * n + 1, 2, dtype=np.int32))
    out = [
        rr.DescribedComponentBatch(
            _Arrow(pa.ListArray.from_arrays(offsets, _vec2(segs), type=t.strips)), t.strips_d
        )
    ]
    if colors is not None:
        out.append(
            rr.DescribedComponentBatch(_Arrow(pa.array(colors, type=pa.uint32())), t.strip_colors_d)
        )
    return out


def points(xy: np.ndarray) -> list:
    """Points2D positions [n, 2]."""
    t = _types()
    if not t.fast:
        return rr.Points2D.from_fields(positions=xy).as_component_batches()
    return [rr.DescribedComponentBatch(_Arrow(_vec2(xy)), t.positions_d)]


def ellipse_centers(xy: np.ndarray) -> list:
    """Ellipses2D centres [n, 2] (the rest of the style is static)."""
    t = _types()
    if not t.fast:
        return rr.Ellipses2D.from_fields(centers=xy).as_component_batches()
    return [rr.DescribedComponentBatch(_Arrow(_vec2(xy)), t.centers_d)]


def arrows(origins: np.ndarray, vectors: np.ndarray) -> list:
    """Arrows2D origins and vectors [n, 2]."""
    t = _types()
    if not t.fast:
        return rr.Arrows2D.from_fields(origins=origins, vectors=vectors).as_component_batches()
    return [
        rr.DescribedComponentBatch(_Arrow(_vec2(origins)), t.origins_d),
        rr.DescribedComponentBatch(_Arrow(_vec2(vectors)), t.vectors_d),
    ]
