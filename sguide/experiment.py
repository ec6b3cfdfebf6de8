"""`sguide experiment NAME`: the paper's comparisons, several variants × seeds.

Each run is a `sguide train` subprocess (so runs use separate cores) writing under
runs/experiments/NAME/<variant>/seed<k>/. When a run ends, its final policy
(policy.safetensors) is evaluated DDPG-alone on held-out goals (`sguide eval`, a goal seed
training never uses) into heldout.json. When all are done the evaluation curves (eval.csv)
and the held-out results are summarised per variant: mean and spread of the final and best
success rates, the std of each run's last five evaluations, the held-out success, and the
first env step at which the success rate reached the target. The summary goes to
summary.json and summary.md beside the runs; the last line printed is the summary as JSON.

The paper's figures (fig3a ... fig5b, depth, all; sguide/figures.py) run `--preset paper`
variants into one shared folder (runs/experiments/paper), evaluate the heuristic and planner
baselines, and draw each figure's CSV and PNG under its figures/ (EXPERIMENTS.md).

Resumable (sguide/runner.py): a run with a done.json is skipped, a run with a checkpoint
continues (`sguide train --resume`), and a missing heldout.json is evaluated again; so a
stopped experiment is continued by running the same command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from sguide.figure_runs import (
    CONFIGURATION,
    QUICK_EPISODES,
    QUICK_SEEDS,
    QUICK_STEPS,
    run_figures,
)
from sguide.figures import (
    EVAL_COLUMNS,
    FIGURE_NAMES,
    FIGURES,
    TRAINED,
    RunDataError,
    eval_period,
    read_rows,
)
from sguide.runner import (
    HELDOUT,
    ExperimentError,
    Job,
    claim_folder,
    lock_folder,
    read_json,
    run_jobs,
    set_aside_corrupt,
)


def _trained(*variants: str) -> dict[str, list[str]]:
    """The flags of variants a figure also trains (TRAINED: one list per variant), copied."""
    return {v: list(TRAINED[v]) for v in variants}


EXPERIMENTS: dict[str, dict[str, list[str]]] = {
    # SGuidance (PID + OA, stick-breaking, control variates) against vanilla DDPG.
    "compare": _trained("sguidance", "ddpg"),
    "controllers": _trained("sguidance", "ddpg+pid", "ddpg+oa", "ddpg"),
    "switch": {
        "stick-breaking1": list(TRAINED["sguidance"]),
        **_trained("stick-breaking2", "softmax", "uniform", "argmax"),
    },
    "variance": _trained("sguidance", "no-cv", "ddpg"),
    "turn-off": {
        "usage": list(TRAINED["sguidance"]),
        "fixed-50k": ["--turn-off", "fixed", "--set", "switch.turn_off_step=50000"],
        "never": list(TRAINED["never"]),
    },
    # Issue 9: what makes the final DDPG-alone policy good and stable.
    "quality": {
        "default": [],  # = to-go+td3+avg+3-step (RESULTS.md)
        "default-ddpg": ["--controllers", "ddpg"],  # vanilla DDPG under the defaults
        # The default with an actor (and averaged-actor) update every critic update.
        "actor-every-1": ["--set", "ddpg.actor_every=1"],
        "actor-every-1-ddpg": ["--set", "ddpg.actor_every=1", "--controllers", "ddpg"],
        "paper": ["--preset", "paper"],
        # The default before 3-step critic targets (2026-12-21), and its vanilla DDPG.
        "one-step": ["--set", "ddpg.n_step=1"],
        "one-step-ddpg": ["--set", "ddpg.n_step=1", "--controllers", "ddpg"],
        "to-go": ["--preset", "paper", "--set", "switch.return_kind=to_go"],
        "to-go+avg": [
            "--preset",
            "paper",
            "--set",
            "switch.return_kind=to_go",
            "--set",
            "ddpg.policy_average=0.0002",
        ],
        "to-go+td3": [
            "--preset",
            "paper",
            "--set",
            "switch.return_kind=to_go",
            "--set",
            "ddpg.twin_critic=true",
            "--set",
            "ddpg.target_noise=0.2",
            "--set",
            "ddpg.actor_every=2",
        ],
    },
    "returns": {
        "to-go": [],
        "episode": ["--set", "switch.return_kind=episode"],
    },
    # Why PID+OA < PID (Fig. 3b): DDPG's share of the decisions held at 0.75 for both, so
    # that the learned switch cannot give OA the decisions DDPG would otherwise drive.
    "shares": {
        "pid+oa-fixed": ["--switch", "fixed", "--set", "switch.shares=0.75,0.125,0.125"],
        "pid-fixed": [
            "--switch",
            "fixed",
            "--controllers",
            "ddpg,pid",
            "--set",
            "switch.shares=0.75,0.25",
        ],
    },
}


def read_eval(path: Path) -> list[dict[str, float]]:
    """A run's evaluations so far ([] before the first); a corrupt file is reported and left
    out, never averaged."""
    if not path.exists():
        return []
    try:
        return read_rows(path, EVAL_COLUMNS)
    except RunDataError as e:
        print(f"sguide experiment: left out of the summary: {e}", file=sys.stderr)
        return []


def _known(xs: list) -> list:
    return [x for x in xs if x is not None]


def summarise(runs: dict[str, list[Path]], target: float) -> dict:
    out = {}
    for variant, dirs in runs.items():
        finals, bests, reach_steps, curves, last5, heldout = [], [], [], [], [], []
        for d in dirs:
            rows = read_eval(d / "eval.csv")
            if not rows:
                continue
            finals.append(rows[-1]["success_rate"])
            bests.append(max(r["success_rate"] for r in rows))
            hit = [r["env_step"] for r in rows if r["success_rate"] >= target]
            reach_steps.append(hit[0] if hit else None)
            curves.append([(r["env_step"], r["success_rate"]) for r in rows])
            last5.append(float(np.std([r["success_rate"] for r in rows[-5:]])))
            held = read_json(d / HELDOUT)
            heldout.append(held.get("success_rate") if held else None)
        if not finals:
            continue
        reached = [s for s in reach_steps if s is not None]
        out[variant] = {
            "seeds": len(finals),
            "final_success_mean": float(np.mean(finals)),
            "final_success_std": float(np.std(finals)),
            "best_success_mean": float(np.mean(bests)),
            "best_success_std": float(np.std(bests)),
            "final_success": finals,
            "best_success": bests,
            "last5_std_mean": float(np.mean(last5)),
            "last5_std_max": float(np.max(last5)),
            "last5_std": last5,
            "heldout_success": heldout,
            "heldout_success_mean": float(np.mean(held)) if (held := _known(heldout)) else None,
            "heldout_success_std": float(np.std(held)) if held else None,
            "heldout_success_min": float(np.min(held)) if held else None,
            "seeds_reaching_target": len(reached),
            "median_steps_to_target": float(np.median(reached)) if reached else None,
            "steps_to_target": reach_steps,
            "curves": curves,
        }
    return out


def curve_table(summary: dict) -> list[str]:
    """Mean ± std DDPG-alone success per evaluation point (steps bucketed to the eval period)."""
    curves = [[{"env_step": s} for s, _ in c] for v in summary.values() for c in v["curves"]]
    if not any(len(c) > 1 for c in curves):
        return []
    period = eval_period(curves)
    buckets: dict[int, dict[str, list[float]]] = {}
    for variant, v in summary.items():
        for c in v["curves"]:
            for step, success in c:
                b = int(round(step / period) * period)
                buckets.setdefault(b, {}).setdefault(variant, []).append(success)
    variants = list(summary)
    lines = ["| env steps | " + " | ".join(variants) + " |", "|---" * (len(variants) + 1) + "|"]
    for b in sorted(buckets):
        cells = []
        for variant in variants:
            xs = buckets[b].get(variant, [])
            cells.append(f"{np.mean(xs):.2f} ± {np.std(xs):.2f}" if xs else "—")
        lines.append(f"| {b} | " + " | ".join(cells) + " |")
    return lines


def format_summary(name: str, summary: dict, target: float) -> str:
    lines = [
        f"experiment {name}: DDPG-alone success (final = the policy at the end of the run, "
        "best = the best of its evaluations on the fixed goals, held-out = the final policy on "
        "other goals)",
        "",
        f"| variant | seeds | final (mean ± std) | held-out final (mean ± std, min) | best (mean ± std) "
        f"| last-5 std (mean, max) | seeds ≥ {target:.0%} | median steps to {target:.0%} |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for v, s in summary.items():
        med = "—" if s["median_steps_to_target"] is None else f"{s['median_steps_to_target']:.0f}"
        held = (
            "—"
            if s["heldout_success_mean"] is None
            else f"{s['heldout_success_mean']:.2f} ± {s['heldout_success_std']:.2f}, "
            f"{s['heldout_success_min']:.2f}"
        )
        lines.append(
            f"| {v} | {s['seeds']} | {s['final_success_mean']:.2f} ± {s['final_success_std']:.2f} "
            f"| {held} | {s['best_success_mean']:.2f} ± {s['best_success_std']:.2f} "
            f"| {s['last5_std_mean']:.3f}, {s['last5_std_max']:.3f} "
            f"| {s['seeds_reaching_target']} | {med} |"
        )
    curve = curve_table(summary)
    if curve:
        lines += [
            "",
            "DDPG-alone success rate during training (mean ± std over seeds):",
            "",
            *curve,
        ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide experiment",
        description="Run one of the paper's comparisons over several seeds and summarise "
        "DDPG-alone success, or draw one of the paper's figures. Experiments: "
        + "; ".join(f"{k} ({', '.join(v)})" for k, v in EXPERIMENTS.items())
        + ". Figures (--preset paper, shared runs in runs/experiments/paper): "
        + "; ".join(f"{k} ({', '.join(s.label for s in f.series)})" for k, f in FIGURES.items())
        + "; all (every figure).",
    )
    p.add_argument("name", choices=[*sorted(EXPERIMENTS), *FIGURE_NAMES], help="which one")
    p.add_argument("--seeds", type=int, help="seeds per variant (default 5; depth 3; --quick 2)")
    p.add_argument(
        "--steps", type=int, help=f"env steps per run (default 100000; --quick {QUICK_STEPS})"
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=max(1, (os.cpu_count() or 2)),
        help="runs in parallel (default: cores)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder (default runs/experiments/NAME; figures: runs/experiments/paper, "
        "--quick: paper-quick)",
    )
    p.add_argument(
        "--preset",
        choices=sorted(CONFIGURATION),
        default="paper",
        help="figures: the configuration every run trains under (default paper; authors = "
        "the authors' published code, `sguide train --help` lists what it sets), in its own "
        "folder runs/experiments/PRESET",
    )
    p.add_argument("--variants", help="comma-separated subset of the experiment's variants")
    p.add_argument(
        "--quick",
        action="store_true",
        help=f"figures: a smoke run ({QUICK_SEEDS} seeds x {QUICK_STEPS} steps, "
        f"{QUICK_EPISODES} evaluation goals): it checks the machinery, not the paper's claims",
    )
    p.add_argument(
        "--target", type=float, default=0.8, help="success rate counted as solved (default 0.8)"
    )
    p.add_argument(
        "--summarise-only", action="store_true", help="only summarise runs already on disk"
    )
    p.add_argument(
        "--heldout-episodes",
        type=int,
        help="held-out goals the final policy is evaluated on after each run (0: none; "
        f"default 200, --quick {QUICK_EPISODES})",
    )
    p.add_argument(
        "--heldout-seed",
        type=int,
        default=777,
        help="goal seed of the held-out evaluation (default 777; training evaluates on 12345)",
    )
    p.epilog = "Options after a lone -- go to every `sguide train` run, e.g. -- --set train.eval_every=5000"
    return p


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """The options and the extra `sguide train` flags (after a lone --); ExperimentError
    naming a bad value."""
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    args = build_parser().parse_args(argv)
    figure = args.name in FIGURE_NAMES
    if args.quick and not figure:
        raise ExperimentError(f"--quick is for the figures ({', '.join(FIGURE_NAMES)})")
    if args.preset != "paper" and not figure:
        raise ExperimentError(
            f"--preset is for the figures ({', '.join(FIGURE_NAMES)}); a named experiment "
            "takes `-- --preset NAME`"
        )
    if args.variants and figure:
        raise ExperimentError(
            "--variants is for the named experiments; a figure draws all its series"
        )
    quick = args.quick
    args.steps = args.steps if args.steps is not None else QUICK_STEPS if quick else 100_000
    if args.heldout_episodes is None:
        args.heldout_episodes = QUICK_EPISODES if quick else 200
    for name in ("seeds", "steps", "jobs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ExperimentError(f"--{name} must be at least 1, not {value}")
    if args.heldout_episodes < 0:
        raise ExperimentError(f"--heldout-episodes must be 0 or more, not {args.heldout_episodes}")
    return args, extra


def main(argv: list[str]) -> int:
    try:
        args, extra = parse(argv)
        if args.name in FIGURE_NAMES:
            return run_figures(args, extra)
        return run_experiment(args, extra)
    except ExperimentError as e:
        print(f"sguide experiment: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sguide experiment: stopped; the same command continues it", file=sys.stderr)
        return 130


def run_experiment(args: argparse.Namespace, extra: list[str]) -> int:
    variants = EXPERIMENTS[args.name]
    if args.variants:
        chosen = [v.strip() for v in args.variants.split(",")]
        unknown = [v for v in chosen if v not in variants]
        if unknown:
            raise ExperimentError(f"unknown variants {unknown}; {args.name} has {list(variants)}")
        variants = {v: variants[v] for v in chosen}
    seeds = args.seeds or 5
    out = args.out or Path("runs/experiments") / args.name
    claim_folder(out, args.name, args.steps, list(EXPERIMENTS[args.name]))
    lock = lock_folder(out)
    runs: dict[str, list[Path]] = {v: [] for v in variants}
    jobs: list[Job] = []
    for seed in range(seeds):
        for variant, flags in variants.items():
            d = out / variant / f"seed{seed}"
            runs[variant].append(d)
            jobs.append(Job(variant, seed, d, [*flags, *extra]))
    set_aside_corrupt(jobs, args.steps)
    if not args.summarise_only:
        failed = run_jobs(jobs, args, lock)
        if failed:
            print(f"sguide experiment: {len(failed)} runs failed", file=sys.stderr)
    summary = summarise(runs, args.target)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    text = format_summary(args.name, summary, args.target)
    (out / "summary.md").write_text(text + "\n")
    print(text)
    print(
        json.dumps(
            {
                v: {
                    k: s[k]
                    for k in (
                        "seeds",
                        "final_success_mean",
                        "final_success_std",
                        "best_success_mean",
                        "heldout_success_mean",
                        "heldout_success_min",
                        "last5_std_mean",
                        "seeds_reaching_target",
                        "median_steps_to_target",
                    )
                }
                for v, s in summary.items()
            }
        )
    )
    return 0
