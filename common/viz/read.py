"""Reading a saved recording back (tests, offline checks).

Uses `rr.chunk.RrdReader(path).stream()`, which also reads a file whose writer was killed
(no footer). Rows come back per entity path (no leading slash) in the order they were
logged; each row is a dict of timeline values and component columns
(``"Points2D:positions"``, ``"LineStrips2D:colors"``, ...), with ``"static"`` set for
static rows. Rerun colours are packed 0xRRGGBBAA integers: see `unpack_color`.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from sguide.common.viz.world import CONTROLLER_COLORS

_ROW_ID = "rerun.controls.RowId"


def read_rrd(paths: str | Path | Iterable[str | Path]) -> dict[str, list[dict[str, Any]]]:
    """Every logged row of one or more .rrd files, by entity path, oldest first."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    keyed: dict[str, list[tuple[bytes, dict[str, Any]]]] = {}
    for path in paths:
        for chunk in rr.chunk.RrdReader(Path(path)).stream():
            batch = chunk.to_record_batch()
            columns = {}
            for name in batch.schema.names:
                col = batch.column(name)
                if pa.types.is_timestamp(col.type):
                    col = col.cast(pa.int64())  # log_time as ns: Python datetimes lack ns
                columns[name] = col.to_pylist()
            row_ids = columns.pop(_ROW_ID)
            entity = chunk.entity_path.lstrip("/")
            for i, row_id in enumerate(row_ids):
                row = {name: values[i] for name, values in columns.items()}
                row["static"] = chunk.is_static
                keyed.setdefault(entity, []).append((row_id, row))
    # Row ids are time-ordered (TUIDs, big-endian), so byte order is logging order.
    return {
        entity: [row for _, row in sorted(rows, key=lambda r: r[0])]
        for entity, rows in keyed.items()
    }


def recording_ids(path: str | Path) -> list[str]:
    return [entry.recording_id for entry in rr.chunk.RrdReader(Path(path)).recordings()]


def unpack_color(packed: int) -> tuple[int, int, int, int]:
    return (packed >> 24) & 0xFF, (packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF


def controller_of_color(packed: int) -> int:
    """The controller index whose colour this is; ValueError for any other colour."""
    rgb = unpack_color(packed)[:3]
    if rgb not in CONTROLLER_COLORS:
        raise ValueError(f"colour {rgb} is not a controller colour")
    return CONTROLLER_COLORS.index(rgb)


def last_with(rows: list[dict[str, Any]], component: str) -> dict[str, Any] | None:
    """The most recent row that carries `component` (skipping clears and style rows)."""
    for row in reversed(rows):
        if row.get(component) is not None:
            return row
    return None


def decode_trajectory(row: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(points [n+1, 2], controllers [n]) from a trajectory row: strips share endpoints."""
    strips = row["LineStrips2D:strips"]
    colors = row["LineStrips2D:colors"]
    if len(colors) == 1 and len(strips) > 1:  # one colour for all strips
        colors = colors * len(strips)
    points: list = []
    controllers: list = []
    for strip, color in zip(strips, colors, strict=True):
        points.extend(strip if not points else strip[1:])
        controllers.extend([controller_of_color(color)] * (len(strip) - 1))
    return np.asarray(points, dtype=np.float64).reshape(-1, 2), np.asarray(
        controllers, dtype=np.int64
    )


def episode_marks(row: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """The marks of a trajectory row: {"goal": (x, y)} (the centre of its outline) and, once
    the episode ended, {"<event>": (x, y)} (the end marker)."""
    marks = {}
    if row.get("Ellipses2D:centers"):
        marks["goal"] = tuple(row["Ellipses2D:centers"][0])
    labels = row.get("Points2D:labels") or []
    marks.update(zip(labels, map(tuple, row.get("Points2D:positions") or []), strict=True))
    return marks


def episode_rows(
    rows_by_entity: dict[str, list[dict[str, Any]]], actor: int | str
) -> dict[int, dict[str, Any]]:
    """The last logged trajectory row of each episode of `actor`, by episode (from the
    rows' `episode` timeline: trajectory entities are slots that later episodes reuse)."""
    prefix = f"world/actors/{actor}/trajectory/"
    out: dict[int, dict[str, Any]] = {}
    for entity, rows in rows_by_entity.items():
        if entity.startswith(prefix) and entity[len(prefix) :].isdigit():
            for row in rows:
                if row.get("episode") is not None and (
                    row.get("LineStrips2D:strips")
                    or row.get("Points2D:positions")
                    or row.get("Ellipses2D:centers")
                ):
                    out[row["episode"]] = row  # rows are in logging order: the last one wins
    return dict(sorted(out.items()))


def trajectories(
    rows_by_entity: dict[str, list[dict[str, Any]]], actor: int | str
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Each episode's final logged trajectory of `actor`: {episode: (points, controllers)}."""
    return {
        episode: decode_trajectory(row)
        for episode, row in episode_rows(rows_by_entity, actor).items()
        if row.get("LineStrips2D:strips")
    }


def scalar_series(rows: list[dict[str, Any]], timeline: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of a Scalars entity on `timeline`, in logging order."""
    steps, values = [], []
    for row in rows:
        v = row.get("Scalars:scalars")
        if v is not None and row.get(timeline) is not None:
            steps.append(row[timeline])
            values.append(v[0])
    return np.asarray(steps, dtype=np.int64), np.asarray(values, dtype=np.float64)
