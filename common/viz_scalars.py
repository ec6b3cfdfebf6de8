"""Buffered scalar time series for `common.viz.Viz`: every value kept, sent in columns.

`add` only appends to a list; `flush` sends each entity path's rows with one
`rr.send_columns` call, with the caller's sequence timelines and a `log_time` column (the
wall clock at `add`), so buffered values line up with directly logged data.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rerun as rr

KEY = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")


@dataclass
class _Series:
    """Buffered rows of one entity path on one set of timelines."""

    timelines: tuple[str, ...]
    steps: list = field(default_factory=list)  # one tuple of sequence values per row
    values: list = field(default_factory=list)
    wall_ns: list = field(default_factory=list)


class ScalarBuffer:
    """Scalars of one RecordingStream, flushed at most once per `period` seconds by `maybe_flush`."""

    def __init__(self, rec: rr.RecordingStream, period: float) -> None:
        self._rec = rec
        self._period = period
        self._series: dict[str, _Series] = {}
        self._styled: set[str] = set()
        self._keys_ok: set[str] = set()
        self._due = 0.0

    def checked_key(self, key: str) -> str:
        """`key` if it is a valid entity path; ValueError naming it otherwise."""
        if key not in self._keys_ok:
            if not isinstance(key, str) or not KEY.match(key):
                raise ValueError(f"viz.scalars: key {key!r} must be path parts of letters, digits, '_', '-', '.'")
            self._keys_ok.add(key)
        return key

    def add(self, path: str, value: Any, timelines: tuple[str, ...], steps: tuple[int, ...], color: Any = None) -> None:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"viz: value for {path!r} must be a number, got {value!r}") from None
        series = self._series.get(path)
        if series is None or series.timelines != timelines:
            if series is not None and series.values:
                self._send(path, series)
            series = self._series[path] = _Series(timelines)
        if path not in self._styled:  # a name (and colour) for the plot legend, once
            self._styled.add(path)
            name = path.rsplit("/", 1)[-1]
            self._rec.log(path, rr.SeriesLines(names=[name], colors=[color] if color else None), static=True)
        series.steps.append(steps)
        series.values.append(v)
        series.wall_ns.append(time.time_ns())

    def maybe_flush(self, now: float) -> None:
        if now >= self._due:
            self.flush()

    def flush(self) -> None:
        self._due = time.monotonic() + self._period
        for path, series in self._series.items():
            if series.values:
                self._send(path, series)

    def _send(self, path: str, series: _Series) -> None:
        steps = np.asarray(series.steps, dtype=np.int64).reshape(len(series.values), -1)
        indexes = [rr.TimeColumn("log_time", timestamp=np.asarray(series.wall_ns, dtype="datetime64[ns]"))]
        indexes += [rr.TimeColumn(t, sequence=steps[:, i]) for i, t in enumerate(series.timelines)]
        self._rec.send_columns(path, indexes=indexes, columns=rr.Scalars.columns(scalars=series.values))
        series.steps, series.values, series.wall_ns = [], [], []
