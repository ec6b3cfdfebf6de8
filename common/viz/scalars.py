"""Scalar time series for `common.viz.Viz`: every value kept, buffered, sent in columns.

`ScalarBuffer.add` only appends to a list; `flush` sends each entity path's rows with one
`rr.send_columns` call, with the caller's sequence timelines and a `log_time` column (the
wall clock at `add`), so buffered values line up with directly logged data.
`ScalarLogging` holds the public scalar methods of `Viz` (scalars, log_scalars,
learner_stats, replay_stats, eval_result, usage_overall).
"""

from __future__ import annotations

import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sguide.common.types import CONTROLLERS
from sguide.common.viz.lazy import rr
from sguide.common.viz.world import CONTROLLER_COLORS, usage_shares

KEY = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")
# Legend names of the evaluation's series that share a plot with the guided ones
# (`common.viz.blueprint`): the policy alone beside the policy under guidance.
EVAL_SERIES_NAMES = {
    "success_rate": "policy success (DDPG alone)",
    "mean_return": "policy return (DDPG alone)",
}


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
        self._styled: dict[str, tuple[str, Any]] = {}  # path -> (legend name, colour), logged
        self._keys_ok: set[str] = set()
        self._due = 0.0

    def checked_key(self, key: str) -> str:
        """`key` if it is a valid entity path; ValueError naming it otherwise."""
        if key not in self._keys_ok:
            if not isinstance(key, str) or not KEY.match(key):
                raise ValueError(
                    f"viz.scalars: key {key!r} must be path parts of letters, digits, '_', '-', '.'"
                )
            self._keys_ok.add(key)
        return key

    def _log_style(self, path: str) -> None:
        name, color = self._styled[path]
        self._rec.log(
            path, rr.SeriesLines(names=[name], colors=[color] if color else None), static=True
        )

    def restyle(self) -> None:
        """Log every series' legend name and colour again (static rows: a new file needs them)."""
        for path in self._styled:
            self._log_style(path)

    def add(
        self,
        path: str,
        value: Any,
        timelines: tuple[str, ...],
        steps: tuple[int, ...],
        color: Any = None,
        name: str | None = None,
    ) -> None:
        """Buffer one value; `name` (default: the last path part) and `color` label the
        series in the plot legend, set by the path's first value."""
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
            self._styled[path] = (name or path.rsplit("/", 1)[-1], color)
            self._log_style(path)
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
        indexes = [
            rr.TimeColumn("log_time", timestamp=np.asarray(series.wall_ns, dtype="datetime64[ns]"))
        ]
        indexes += [rr.TimeColumn(t, sequence=steps[:, i]) for i, t in enumerate(series.timelines)]
        self._rec.send_columns(
            path, indexes=indexes, columns=rr.Scalars.columns(scalars=series.values)
        )
        series.steps, series.values, series.wall_ns = [], [], []


class ScalarLogging:
    """The scalar half of `common.viz.Viz`, which sets `self._rec` (None when off) and `self._scalars`."""

    _rec: rr.RecordingStream | None
    _scalars: ScalarBuffer

    def scalars(self, values: Mapping[str, float], step: int, timeline: str = "env_step") -> None:
        """Buffer one value per entity path (e.g. ``{"learner/critic_loss": 0.3}``) at `step`."""
        if self._rec is None:
            return
        for key, value in values.items():
            self._scalars.add(self._scalars.checked_key(key), value, (timeline,), (int(step),))
        now = time.monotonic()
        self._scalars.maybe_flush(now)
        self._maybe_next_file(now)

    def _maybe_next_file(self, now: float) -> None:
        """Hook of `common.viz.Viz`: go on in a new file once this one is big enough."""

    def log_scalars(
        self, prefix: str, values: Mapping[str, float], step: int, timeline: str = "env_step"
    ) -> None:
        """`scalars` with every key under `prefix` (``log_scalars("learner", {...}, n)``)."""
        if self._rec is None:
            return
        self.scalars({f"{prefix}/{k}": v for k, v in values.items()}, step, timeline)

    def learner_stats(self, stats: Mapping[str, float], update: int) -> None:
        """critic_loss, actor_loss, switch_loss, baseline_loss, q_mean, updates_per_s, ..."""
        self.log_scalars("learner", stats, update, timeline="update")

    def replay_stats(
        self, stats: Mapping[str, float], step: int, timeline: str = "replay_step"
    ) -> None:
        """size, insert_rate, sample_rate, ... on the replay service's own counter."""
        self.log_scalars("replay", stats, step, timeline=timeline)

    def eval_result(self, result: Mapping[str, Any], env_step: int) -> None:
        """A DDPG-alone evaluation (`sguide eval`'s keys); numbers only, under curves/eval.
        The one call for the policy's own success, whoever evaluates (train, the evaluator)."""
        if self._rec is None:
            return
        for key, value in result.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                path = self._scalars.checked_key(f"curves/eval/{key}")
                name = EVAL_SERIES_NAMES.get(key)
                self._scalars.add(path, value, ("env_step",), (int(env_step),), name=name)
        self._scalars.maybe_flush(time.monotonic())

    def usage_overall(self, shares: Any, step: int, timeline: str = "env_step") -> None:
        """Overall controller shares [3] across actors (whoever sees all episodes logs it)."""
        if self._rec is None:
            return
        p = usage_shares(shares, [])
        for i, ctl in enumerate(CONTROLLERS):
            self._scalars.add(
                f"curves/usage/all/{ctl}",
                float(p[i]),
                (timeline,),
                (int(step),),
                color=CONTROLLER_COLORS[i],
            )
