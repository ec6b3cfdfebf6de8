"""The paper's figures 3a-5b and the depth world: which runs each one draws, and their curves.

Every trained run is `sguide train --preset paper` (`sguide experiment --preset authors`:
`--preset authors`) plus its own flags (TRAINED); runs are
shared between figures (SGuidance appears in six of them), so `sguide experiment all` trains
each one once. The heuristic and planner baselines are not trained: `sguide eval --controller`
measures them once per world and they are drawn as flat lines, as in the paper.

Curves, per figure (`figure_curves`): the episode total reward during training (each run's
metrics.csv, episodes binned by env step, then mean and std over seeds), DDPG-alone success
(eval.csv, the fixed evaluation goals) and, for 4b and 5b, the heuristic usage (PID + OA share
of the switch's decisions per episode). One CSV row per (panel, series, env step).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

# The trained runs the figures draw: every one is `--preset paper` (or the preset
# `sguide experiment --preset` names) + these flags.
TRAINED: dict[str, list[str]] = {
    "sguidance": [],
    "ddpg": ["--controllers", "ddpg"],
    "ddpg+pid": ["--controllers", "ddpg,pid"],
    "ddpg+oa": ["--controllers", "ddpg,oa"],
    "argmax": ["--switch", "argmax"],
    "uniform": ["--switch", "uniform"],
    "stick-breaking2": ["--order", "ddpg,oa,pid"],
    "softmax": ["--switch", "softmax"],
    "no-cv": ["--no-control-variates"],
    "never": ["--turn-off", "never"],
    "depth-sguidance": ["--world", "gazebo"],
    "depth-ddpg": ["--world", "gazebo", "--controllers", "ddpg"],
}
# What every figure run adds (evaluation every 5k steps as in RESULTS.md; no .rrd files).
FIGURE_TRAIN_FLAGS = ["--set", "train.eval_every=5000", "--set", "viz.sink=off"]


@dataclass(frozen=True)
class Series:
    """One line of a figure: a trained run (`run`, a key of TRAINED) or an evaluated
    controller (`controller`, a name `sguide eval --controller` takes)."""

    label: str
    run: str | None = None
    controller: str | None = None


@dataclass(frozen=True)
class Figure:
    name: str
    title: str
    series: tuple[Series, ...]
    world: str = "stage"
    usage: bool = False  # a third panel: the heuristics' share of the switch's decisions
    seeds: int = 5


def _trained(*pairs: tuple[str, str]) -> tuple[Series, ...]:
    return tuple(Series(label, run=run) for label, run in pairs)


def _evaluated(*pairs: tuple[str, str]) -> tuple[Series, ...]:
    return tuple(Series(label, controller=c) for label, c in pairs)


FIGURES: dict[str, Figure] = {
    f.name: f
    for f in (
        Figure(
            "fig3a",
            "Fig. 3a: comparison with baselines and oracle",
            _trained(("SGuidance", "sguidance"), ("DDPG (vanilla)", "ddpg"))
            + _evaluated(("PID", "pid"), ("OA", "oa"), ("MoveBase", "movebase"))
            + _evaluated(("Oracle", "oracle")),
        ),
        Figure(
            "fig3b",
            "Fig. 3b: different independent controllers",
            _trained(("SGuidance (PID+OA)", "sguidance"), ("DDPG+PID", "ddpg+pid"))
            + _trained(("DDPG+OA", "ddpg+oa"), ("DDPG (none)", "ddpg")),
        ),
        Figure(
            "fig4a",
            "Fig. 4a: switching mechanism",
            _trained(("SGuidance (stochastic)", "sguidance"), ("Argmax", "argmax"))
            + _trained(("Uniform", "uniform")),
        ),
        Figure(
            "fig4b",
            "Fig. 4b: switch function",
            _trained(("StickBreaking1", "sguidance"), ("StickBreaking2", "stick-breaking2"))
            + _trained(("Softmax", "softmax")),
            usage=True,
        ),
        Figure(
            "fig5a",
            "Fig. 5a: variance reduction",
            _trained(("DDPG+Switch (CV)", "sguidance"), ("DDPG+Switch (no CV)", "no-cv"))
            + _trained(("DDPG (vanilla)", "ddpg")),
        ),
        Figure(
            "fig5b",
            "Fig. 5b: turning off the heuristics",
            _trained(("turn-off at 15 % usage", "sguidance"), ("never turned off", "never")),
            usage=True,
        ),
        Figure(
            "depth",
            "Depth world (gazebo): SGuidance vs vanilla DDPG",
            _trained(("SGuidance", "depth-sguidance"), ("DDPG (vanilla)", "depth-ddpg")),
            world="gazebo",
            seeds=3,
        ),
    )
}
FIGURE_NAMES = (*FIGURES, "all")

# The series the authors' published code has no switch for (EXPERIMENTS.md, "The paper, its
# code and this project"): under --preset authors they follow the paper's text, and their
# legend label says so.
BEYOND_AUTHORS_CODE = frozenset(
    {"argmax", "softmax", "stick-breaking2", "ddpg+pid", "ddpg+oa", "movebase", "oracle"}
)
BEYOND_MARK = " (beyond their code)"
# Series whose label names the paper's rule where the authors' code runs another one.
AUTHORS_LABELS = {
    # Their code has no usage rule: a fixed ramp (common/config/presets.py, switch.turn_off).
    ("fig5b", "sguidance"): "turned off by a ramp, 70k-80k steps",
}


def marked_for(fig: Figure, preset: str) -> Figure:
    """`fig` with BEYOND_MARK on the labels of its series that `preset`'s code lacks and
    AUTHORS_LABELS' names where their code runs another rule (only the authors preset is a
    code base; the paper preset follows the text throughout)."""
    if preset != "authors":
        return fig

    def label(s: Series) -> str:
        name = AUTHORS_LABELS.get((fig.name, s.run or s.controller), s.label)
        return name + BEYOND_MARK if (s.run or s.controller) in BEYOND_AUTHORS_CODE else name

    return replace(fig, series=tuple(replace(s, label=label(s)) for s in fig.series))


def figures_named(name: str) -> list[Figure]:
    return list(FIGURES.values()) if name == "all" else [FIGURES[name]]


# ------------------------------------------------------------------------- reading runs


class RunDataError(ValueError):
    """A run directory's files are not what `sguide train` writes (named in the message)."""


def read_rows(path: Path, columns: tuple[str, ...]) -> list[dict[str, float]]:
    """The numeric `columns` of a CSV that `sguide train` wrote; RunDataError naming the file,
    the row and the column of anything else (a missing file, column, or a non-number)."""
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in columns if c not in (reader.fieldnames or [])]
            if missing:
                raise RunDataError(f"{path}: no column {', '.join(missing)}")
            rows = []
            for line, row in enumerate(reader, start=2):
                try:
                    values = {c: float(row[c]) for c in columns}
                except (TypeError, ValueError):
                    raise RunDataError(
                        f"{path} line {line}: not a number in {columns}: {row}"
                    ) from None
                if not all(math.isfinite(v) for v in values.values()):
                    raise RunDataError(f"{path} line {line}: a value is not finite: {values}")
                rows.append(values)
    except OSError as e:
        raise RunDataError(f"{path}: {e.strerror}") from None
    return rows


METRICS_COLUMNS = ("env_step", "episode_return", "usage_pid", "usage_oa")
EVAL_COLUMNS = ("env_step", "success_rate", "mean_return")


def check_finished_run(d: Path, steps: int) -> str | None:
    """Why the finished run in `d` (it has a done.json) cannot be drawn, or None: its
    done.json, metrics.csv and eval.csv must be whole and reach `steps` env steps."""
    try:
        done = json.loads((d / "done.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        return f"done.json is unreadable ({e})"
    if not isinstance(done, dict) or done.get("env_steps") != steps:
        got = done.get("env_steps") if isinstance(done, dict) else done
        return f"done.json says env_steps {got!r}, the experiment runs {steps}"
    try:
        metrics = read_rows(d / "metrics.csv", METRICS_COLUMNS)
        evals = read_rows(d / "eval.csv", EVAL_COLUMNS)
    except RunDataError as e:
        return str(e)
    if not metrics:
        return "metrics.csv has no episodes"
    if not evals or evals[-1]["env_step"] != steps:
        return f"eval.csv does not end with the final evaluation at env step {steps}"
    return None


# ------------------------------------------------------------------------------- curves


@dataclass
class Curve:
    """Mean and std over seeds at each env step; n = runs that have a value there."""

    env_step: list[float]
    mean: list[float]
    std: list[float]
    n: list[int]


def binned(rows: list[dict[str, float]], value, bin_steps: int) -> dict[float, float]:
    """One run's mean of `value(row)` over the episodes that ended in each env-step bin,
    keyed by the bin's centre."""
    sums: dict[int, list[float]] = {}
    for r in rows:
        b = int((r["env_step"] - 1) // bin_steps)  # an episode ending at 4000 is in [1, 4000]
        sums.setdefault(b, []).append(value(r))
    return {(b + 0.5) * bin_steps: float(np.mean(v)) for b, v in sorted(sums.items())}


def at_evaluations(rows: list[dict[str, float]], eval_every: int, steps: int) -> dict[float, float]:
    """One run's DDPG-alone success at each evaluation. An evaluation waits for the episode
    to end, so its env step is put back on its multiple of `eval_every`; the final one is at
    `steps`."""
    return {
        r["env_step"] if r["env_step"] >= steps else r["env_step"] // eval_every * eval_every: r[
            "success_rate"
        ]
        for r in rows
    }


def eval_every_of(flags: list[str], default: int) -> int:
    """The `train.eval_every` that `sguide train` gets from these flags (the last one wins)."""
    values = [f.split("=", 1)[1] for f in flags if f.startswith("train.eval_every=")]
    return int(values[-1]) if values else default


def eval_period(runs_rows: list[list[dict[str, float]]]) -> float:
    """The evaluation period: the median gap between consecutive evaluations of a run."""
    gaps = [
        b["env_step"] - a["env_step"]
        for rows in runs_rows
        for a, b in zip(rows, rows[1:], strict=False)
    ]
    return max(1.0, float(np.median(gaps))) if gaps else 1.0


def over_seeds(per_run: list[dict[float, float]]) -> Curve:
    steps = sorted({s for run in per_run for s in run})
    curve = Curve([], [], [], [])
    for s in steps:
        xs = [run[s] for run in per_run if s in run]
        curve.env_step.append(s)
        curve.mean.append(float(np.mean(xs)))
        curve.std.append(float(np.std(xs)))
        curve.n.append(len(xs))
    return curve


def flat(value: float, steps: int) -> Curve:
    return Curve([0.0, float(steps)], [value, value], [0.0, 0.0], [1, 1])


PANELS = {
    "reward": "episode total reward (training)",
    "success": "DDPG-alone success rate",
    "usage": "heuristic usage (PID+OA share)",
}


def figure_curves(
    fig: Figure,
    runs: dict[str, list[Path]],
    baselines: dict[str, dict],
    steps: int,
    eval_every: int,
) -> dict[str, dict[str, Curve]]:
    """panel -> series label -> curve. `runs`: series label -> its finished, checked run
    directories; `baselines`: controller -> its `sguide eval` JSON summary; `eval_every`:
    the runs' evaluation period."""
    bin_steps = max(1, steps // 25)
    panels: dict[str, dict[str, Curve]] = {p: {} for p in PANELS if p != "usage" or fig.usage}
    for s in fig.series:
        if s.controller is not None:
            result = baselines.get(s.controller)
            if result is None:
                continue
            panels["reward"][s.label] = flat(result["mean_return"], steps)
            panels["success"][s.label] = flat(result["success_rate"], steps)
            continue
        dirs = runs.get(s.label, [])
        if not dirs:
            continue
        metrics = [read_rows(d / "metrics.csv", METRICS_COLUMNS) for d in dirs]
        evals = [read_rows(d / "eval.csv", EVAL_COLUMNS) for d in dirs]
        reward = [binned(m, lambda r: r["episode_return"], bin_steps) for m in metrics]
        panels["reward"][s.label] = over_seeds(reward)
        success = [at_evaluations(e, eval_every, steps) for e in evals]
        panels["success"][s.label] = over_seeds(success)
        if fig.usage:
            usage = [
                binned(m, lambda r: r["usage_pid"] + r["usage_oa"], bin_steps) for m in metrics
            ]
            panels["usage"][s.label] = over_seeds(usage)
    return panels


CSV_FIELDS = ["figure", "panel", "series", "source", "env_step", "mean", "std", "n"]


def write_curves_csv(path: Path, fig: Figure, panels: dict[str, dict[str, Curve]]) -> None:
    source = {s.label: s.run or f"eval:{s.controller}" for s in fig.series}
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_FIELDS)
        for panel, curves in panels.items():
            for label, c in curves.items():
                for x, m, sd, n in zip(c.env_step, c.mean, c.std, c.n, strict=True):
                    w.writerow(
                        [fig.name, panel, label, source[label], x, f"{m:.6g}", f"{sd:.6g}", n]
                    )
    tmp.replace(path)


def final_values(panels: dict[str, dict[str, Curve]]) -> dict[str, dict[str, float]]:
    """Per series: the last point of each panel (the mean over seeds at the end of training)
    and the mean of the last fifth of the reward curve (the paper reads its curves there)."""
    out: dict[str, dict[str, float]] = {}
    for panel, curves in panels.items():
        for label, c in curves.items():
            entry = out.setdefault(label, {})
            entry[f"final_{panel}"] = c.mean[-1]
            entry[f"final_{panel}_std"] = c.std[-1]
            if panel == "reward":
                tail = c.mean[-max(1, len(c.mean) // 5) :]
                entry["late_reward"] = float(np.mean(tail))
                entry["seeds"] = c.n[-1]
    return out
