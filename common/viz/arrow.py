"""Rerun component batches built straight from numpy, for the per-episode and per-slot rows.

The SDK's archetype constructors validate and convert every field in Python (tens of
microseconds each, more inside a busy actor); here the arrays are built directly in the
Arrow types Rerun declares and wrapped as `rr.DescribedComponentBatch` (the SDK's
`ComponentBatchLike` protocol). At import the types are compared with the SDK's own; if a
future SDK differs, every function falls back to the archetypes' `from_fields`.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr

_VEC2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
_STRIPS = pa.list_(pa.field("item", _VEC2, nullable=False))
_C = rr.components
FAST = (
    getattr(_C.LineStrip2DBatch, "_ARROW_DATATYPE", None) == _STRIPS
    and getattr(_C.Position2DBatch, "_ARROW_DATATYPE", None) == _VEC2
    and getattr(_C.Vector2DBatch, "_ARROW_DATATYPE", None) == _VEC2
    and getattr(_C.ColorBatch, "_ARROW_DATATYPE", None) == pa.uint32()
)
_D_STRIPS = rr.LineStrips2D.descriptor_strips()
_D_STRIP_COLORS = rr.LineStrips2D.descriptor_colors()
_D_POSITIONS = rr.Points2D.descriptor_positions()
_D_CENTERS = rr.Ellipses2D.descriptor_centers()
_D_ORIGINS = rr.Arrows2D.descriptor_origins()
_D_VECTORS = rr.Arrows2D.descriptor_vectors()


class _Arrow:
    """A ready pyarrow array as a `ComponentBatchLike`."""

    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _vec2(xy: np.ndarray) -> pa.Array:
    flat = np.ascontiguousarray(xy, dtype=np.float32).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), type=_VEC2)


def line_strips(segs: np.ndarray, colors: np.ndarray | None = None) -> list:
    """LineStrips2D strips (+ packed uint32 colours) of two-point segments [n, 2, 2]."""
    if not FAST:
        return rr.LineStrips2D.from_fields(strips=segs, colors=colors).as_component_batches()
    n = len(segs)
    offsets = pa.array(np.arange(0, 2 * n + 1, 2, dtype=np.int32))
    out = [
        rr.DescribedComponentBatch(
            _Arrow(pa.ListArray.from_arrays(offsets, _vec2(segs), type=_STRIPS)), _D_STRIPS
        )
    ]
    if colors is not None:
        out.append(
            rr.DescribedComponentBatch(_Arrow(pa.array(colors, type=pa.uint32())), _D_STRIP_COLORS)
        )
    return out


def points(xy: np.ndarray) -> list:
    """Points2D positions [n, 2]."""
    if not FAST:
        return rr.Points2D.from_fields(positions=xy).as_component_batches()
    return [rr.DescribedComponentBatch(_Arrow(_vec2(xy)), _D_POSITIONS)]


def ellipse_centers(xy: np.ndarray) -> list:
    """Ellipses2D centres [n, 2] (the rest of the style is static)."""
    if not FAST:
        return rr.Ellipses2D.from_fields(centers=xy).as_component_batches()
    return [rr.DescribedComponentBatch(_Arrow(_vec2(xy)), _D_CENTERS)]


def arrows(origins: np.ndarray, vectors: np.ndarray) -> list:
    """Arrows2D origins and vectors [n, 2]."""
    if not FAST:
        return rr.Arrows2D.from_fields(origins=origins, vectors=vectors).as_component_batches()
    return [
        rr.DescribedComponentBatch(_Arrow(_vec2(origins)), _D_ORIGINS),
        rr.DescribedComponentBatch(_Arrow(_vec2(vectors)), _D_VECTORS),
    ]
