"""`sguide experiment NAME`: the paper's comparisons, several variants × seeds.

Each run is a `sguide train` subprocess (so runs use separate cores) writing under
runs/experiments/NAME/<variant>/seed<k>/. When all are done the DDPG-alone evaluation
curves (eval.csv) are summarised per variant: mean and spread of the final and best
success rates, and the first env step at which the success rate reached the target.
The summary goes to summary.json and summary.md beside the runs; the last line printed
is the summary as JSON.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

EXPERIMENTS: dict[str, dict[str, list[str]]] = {
    # SGuidance (PID + OA, stick-breaking, control variates) against vanilla DDPG.
    "compare": {
        "sguidance": [],
        "ddpg": ["--controllers", "ddpg"],
    },
    "controllers": {
        "sguidance": [],
        "ddpg+pid": ["--controllers", "ddpg,pid"],
        "ddpg+oa": ["--controllers", "ddpg,oa"],
        "ddpg": ["--controllers", "ddpg"],
    },
    "switch": {
        "stick-breaking1": [],
        "stick-breaking2": ["--order", "ddpg,oa,pid"],
        "softmax": ["--switch", "softmax"],
        "uniform": ["--switch", "uniform"],
        "argmax": ["--switch", "argmax"],
    },
    "variance": {
        "sguidance": [],
        "no-cv": ["--no-control-variates"],
        "ddpg": ["--controllers", "ddpg"],
    },
    "turn-off": {
        "usage": [],
        "fixed-50k": ["--turn-off", "fixed", "--set", "switch.turn_off_step=50000"],
        "never": ["--turn-off", "never"],
    },
    "returns": {
        "to-go": [],
        "episode": ["--set", "switch.return_kind=episode"],
    },
}


def read_eval(path: Path) -> list[dict[str, float]]:
    if not path.exists():
        return []
    with path.open() as f:
        return [
            {k: float(v) for k, v in row.items() if v not in ("", None)}
            for row in csv.DictReader(f)
        ]


def summarise(runs: dict[str, list[Path]], target: float) -> dict:
    out = {}
    for variant, dirs in runs.items():
        finals, bests, reach_steps, curves = [], [], [], []
        for d in dirs:
            rows = read_eval(d / "eval.csv")
            if not rows:
                continue
            finals.append(rows[-1]["success_rate"])
            bests.append(max(r["success_rate"] for r in rows))
            hit = [r["env_step"] for r in rows if r["success_rate"] >= target]
            reach_steps.append(hit[0] if hit else None)
            curves.append([(r["env_step"], r["success_rate"]) for r in rows])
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
            "seeds_reaching_target": len(reached),
            "median_steps_to_target": float(np.median(reached)) if reached else None,
            "steps_to_target": reach_steps,
            "curves": curves,
        }
    return out


def curve_table(summary: dict) -> list[str]:
    """Mean ± std DDPG-alone success per evaluation point (steps bucketed to the eval period)."""
    steps = [s for v in summary.values() for c in v["curves"] for s, _ in c]
    gaps = [
        b - a
        for v in summary.values()
        for c in v["curves"]
        for (a, _), (b, _) in zip(c, c[1:], strict=False)
    ]
    if not steps or not gaps:
        return []
    period = max(1.0, float(np.median(gaps)))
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
        f"experiment {name}: DDPG-alone success on the fixed evaluation goals",
        "",
        f"| variant | seeds | final success (mean ± std) | best success (mean ± std) | seeds ≥ {target:.0%} | median steps to {target:.0%} |",
        "|---|---|---|---|---|---|",
    ]
    for v, s in summary.items():
        med = "—" if s["median_steps_to_target"] is None else f"{s['median_steps_to_target']:.0f}"
        lines.append(
            f"| {v} | {s['seeds']} | {s['final_success_mean']:.2f} ± {s['final_success_std']:.2f} | "
            f"{s['best_success_mean']:.2f} ± {s['best_success_std']:.2f} | {s['seeds_reaching_target']} | {med} |"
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
        description="Run one of the paper's comparisons over several seeds and summarise DDPG-alone success. "
        + "Experiments: "
        + "; ".join(f"{k} ({', '.join(v)})" for k, v in EXPERIMENTS.items())
        + ".",
    )
    p.add_argument("name", choices=sorted(EXPERIMENTS), help="which comparison")
    p.add_argument("--seeds", type=int, default=5, help="seeds per variant (default 5)")
    p.add_argument("--steps", type=int, default=100_000, help="env steps per run (default 100000)")
    p.add_argument(
        "--jobs",
        type=int,
        default=max(1, (os.cpu_count() or 2)),
        help="runs in parallel (default: cores)",
    )
    p.add_argument("--out", type=Path, default=None, help="folder (default runs/experiments/NAME)")
    p.add_argument("--variants", help="comma-separated subset of the experiment's variants")
    p.add_argument(
        "--target", type=float, default=0.8, help="success rate counted as solved (default 0.8)"
    )
    p.add_argument(
        "--summarise-only", action="store_true", help="only summarise runs already on disk"
    )
    p.epilog = "Options after a lone -- go to every `sguide train` run, e.g. -- --set train.eval_every=5000"
    return p


def main(argv: list[str]) -> int:
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    args = build_parser().parse_args(argv)
    variants = EXPERIMENTS[args.name]
    if args.variants:
        chosen = [v.strip() for v in args.variants.split(",")]
        unknown = [v for v in chosen if v not in variants]
        if unknown:
            print(
                f"sguide experiment: unknown variants {unknown}; {args.name} has {list(variants)}",
                file=sys.stderr,
            )
            return 2
        variants = {v: variants[v] for v in chosen}
    out = args.out or Path("runs/experiments") / args.name
    jobs = []
    runs: dict[str, list[Path]] = {v: [] for v in variants}
    for seed in range(args.seeds):
        for variant, flags in variants.items():
            d = out / variant / f"seed{seed}"
            runs[variant].append(d)
            cmd = [
                sys.executable,
                "-m",
                "sguide.cli",
                "train",
                "--quiet",
                "--seed",
                str(seed),
                "--steps",
                str(args.steps),
                "--out",
                str(d),
                *flags,
                *extra,
            ]
            jobs.append((variant, seed, d, cmd))
    if not args.summarise_only:
        pending, running, failed = list(jobs), [], []
        start = time.monotonic()
        while pending or running:
            while pending and len(running) < args.jobs:
                variant, seed, d, cmd = pending.pop(0)
                d.mkdir(parents=True, exist_ok=True)
                log = (d / "train.log").open("w")
                running.append(
                    (
                        variant,
                        seed,
                        d,
                        subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT),
                        log,
                    )
                )
            time.sleep(1.0)
            for item in list(running):
                variant, seed, d, proc, log = item
                if proc.poll() is not None:
                    log.close()
                    running.remove(item)
                    status = (
                        "ok"
                        if proc.returncode == 0
                        else f"FAILED (exit {proc.returncode}, see {d / 'train.log'})"
                    )
                    if proc.returncode != 0:
                        failed.append(d)
                    done = len(jobs) - len(pending) - len(running)
                    print(
                        f"[{done}/{len(jobs)}] {variant} seed {seed}: {status} "
                        f"({time.monotonic() - start:.0f}s elapsed)",
                        file=sys.stderr,
                        flush=True,
                    )
        if failed:
            print(f"sguide experiment: {len(failed)} runs failed", file=sys.stderr)
    summary = summarise(runs, args.target)
    out.mkdir(parents=True, exist_ok=True)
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
                        "seeds_reaching_target",
                        "median_steps_to_target",
                    )
                }
                for v, s in summary.items()
            }
        )
    )
    return 0
