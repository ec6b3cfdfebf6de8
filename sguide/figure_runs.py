"""The figure experiments' runs: `sguide experiment fig3a|...|depth|all [--quick]`.

Every figure's trained runs live in one shared folder (runs/experiments/paper, or
paper-quick; with --preset authors runs/experiments/authors, authors-quick), one directory per TRAINED run and seed, so a run two figures draw is trained
once; the baselines are evaluated once per world under baselines/<world>/<controller>/.
Each figure's CSV, PNG and a summary.json go under figures/. A run that is not finished, or
whose files are corrupt, is left out of the curves and named.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sguide.common.config import TrainConfig
from sguide.common.rundir import RunDir
from sguide.figures import (
    EVAL_COLUMNS,
    FIGURE_TRAIN_FLAGS,
    TRAINED,
    Figure,
    eval_every_of,
    figure_curves,
    figures_named,
    final_values,
    marked_for,
    read_rows,
    write_curves_csv,
)
from sguide.runner import (
    BASELINE,
    DONE,
    BaselineJob,
    Job,
    claim_folder,
    lock_folder,
    read_json,
    run_jobs,
    set_aside_corrupt,
)

QUICK_STEPS, QUICK_SEEDS, QUICK_EPISODES = 2000, 2, 10
# --quick: evaluations and checkpoints often enough that a 2,000-step run has curves to draw
# and a checkpoint to resume from.
QUICK_FLAGS = [
    "--set", "train.eval_every=500", "--set", f"train.eval_episodes={QUICK_EPISODES}",
    "--set", "train.checkpoint_every=500",
]  # fmt: skip


FIGURES_EXPERIMENT = "paper-figures"  # the manifest's name of the figures' shared folder
# What the figures' PNGs say they show, per preset (sguide experiment --preset).
CONFIGURATION = {"paper": "paper configuration", "authors": "authors' code (--preset authors)"}


def figures_experiment(preset: str) -> str:
    """The manifest's experiment name of `preset`'s shared folder: one preset per folder."""
    return FIGURES_EXPERIMENT if preset == "paper" else f"{preset}-figures"


def run_figures(args: argparse.Namespace, extra: list[str]) -> int:
    """Train (or resume) the runs the named figures draw, evaluate their baselines, then
    write each figure's CSV and PNG under OUT/figures/."""
    from sguide.plots import check_png, draw_figure, pyplot

    pyplot()  # no matplotlib: said now, not after hours of training
    preset = args.preset
    figs = [marked_for(fig, preset) for fig in figures_named(args.name)]
    out = args.out or Path("runs/experiments") / (f"{preset}-quick" if args.quick else preset)
    train_flags = FIGURE_TRAIN_FLAGS + (QUICK_FLAGS if args.quick else []) + extra
    eval_every = eval_every_of(train_flags, TrainConfig().eval_every)

    def seeds_of(fig: Figure) -> int:
        return args.seeds or (QUICK_SEEDS if args.quick else fig.seeds)

    seeds: dict[str, int] = {}  # run -> seeds, the most any chosen figure draws
    for fig in figs:
        n = seeds_of(fig)
        for s in fig.series:
            if s.run is not None:
                seeds[s.run] = max(seeds.get(s.run, 0), n)
    jobs: list[Job | BaselineJob] = [
        Job(run, k, out / run / f"seed{k}", ["--preset", preset, *TRAINED[run], *train_flags])
        for run, n in seeds.items()
        for k in range(n)
    ]
    episodes = QUICK_EPISODES if args.quick else 100
    baselines = {
        (fig.world, s.controller): BaselineJob(
            s.controller,
            s.controller,
            fig.world,
            episodes,
            out / "baselines" / fig.world / s.controller,
            preset=preset,
        )
        for fig in figs
        for s in fig.series
        if s.controller is not None
    }
    jobs += list(baselines.values())
    claim_folder(out, figures_experiment(preset), args.steps, [*TRAINED, "baselines", "figures"])
    lock = lock_folder(out)
    set_aside_corrupt(jobs, args.steps)
    failed = [] if args.summarise_only else run_jobs(jobs, args, lock)
    if failed:
        print(f"sguide experiment: {len(failed)} runs failed: {failed}", file=sys.stderr)
    (out / "figures").mkdir(exist_ok=True)
    kind = "SMOKE RUN (--quick), not evidence" if args.quick else CONFIGURATION[preset]
    summary, problems = {}, []
    for fig in figs:
        runs, missing = {}, []
        for s in fig.series:
            if s.run is None:
                continue
            dirs = [out / s.run / f"seed{k}" for k in range(seeds_of(fig))]
            done = [
                d
                for d in dirs
                if (d / DONE).is_file() and not Job(s.run, 0, d, []).problem(args.steps)
            ]
            missing += [str(d) for d in dirs if d not in done]
            runs[s.label] = done
        results = {
            c: r
            for (w, c), job in baselines.items()
            if w == fig.world and (r := read_json(job.d / BASELINE))
        }
        panels = figure_curves(fig, runs, results, args.steps, eval_every)
        write_curves_csv(out / "figures" / f"{fig.name}.csv", fig, panels)
        n = max((len(v) for v in runs.values()), default=0)
        png = out / "figures" / f"{fig.name}.png"
        seeds = f"{n} seed{'' if n == 1 else 's'}"
        draw_figure(png, fig, panels, f"{kind}: {seeds} x {args.steps} env steps, mean ± std")
        problems += check_png(png)
        summary[fig.name] = final_values(panels) | ({"runs_left_out": missing} if missing else {})
        trained = runs.get(fig.series[0].label)
        if fig.name == "depth" and trained:
            summary["depth_successive_goals"], found = successive_goals_figure(out, trained, kind)
            problems += found
        left = f"; left out (not finished or corrupt): {missing}" if missing else ""
        print(
            f"sguide experiment: {fig.name}: {png} and {png.with_suffix('.csv')}{left}",
            file=sys.stderr,
        )
    for problem in problems:
        print(f"sguide experiment: figure check: {problem}", file=sys.stderr)
    (out / "figures" / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary))
    return 1 if problems or failed else 0


SUCCESSIVE_GOALS = 5


def successive_goals_figure(out: Path, dirs: list[Path], kind: str) -> tuple[dict, list[str]]:
    """The paper's real-robot figure in simulation: the final policy of the depth SGuidance
    run with the best final evaluation drives to SUCCESSIVE_GOALS goals in turn; the
    trajectory on the map goes to figures/depth_goals.png (poses in depth_goals.json)."""
    from sguide.plots import check_png
    from sguide.successive_goals import draw_trajectory, drive_to_goals

    best = max(dirs, key=lambda d: read_rows(d / "eval.csv", EVAL_COLUMNS)[-1]["success_rate"])
    drive = drive_to_goals(RunDir(best).policy, SUCCESSIVE_GOALS)
    (out / "figures" / "depth_goals.json").write_text(json.dumps(drive))
    png = out / "figures" / "depth_goals.png"
    draw_trajectory(png, drive, f"{kind}: final policy of {best.relative_to(out)}")
    print(
        f"sguide experiment: depth: {png}: {drive['reached']}/{drive['goals']} goals",
        file=sys.stderr,
    )
    return {"run": str(best), "reached": drive["reached"], "goals": drive["goals"]}, check_png(png)
