"""The numbers a claim is judged on, for every finished variant of experiment folders.

    python scripts/claims.py runs/experiments/authors [runs/experiments/why-cv-softmax ...]
        [--steps 100000] [--eval-every 5000] [--window LO:HI] [--json]

Per variant (a folder's `VARIANT/seedK/done.json` runs): the seeds; the training reward at the
end and over the last fifth (episodes binned as the figures bin them: sguide/figures.py);
DDPG-alone success at the last evaluation (eval.csv); held-out success (heldout.json, 200
goals of seed 777) as mean ± std, min and max over seeds; the switch's shares over each run's
last 100 training episodes (metrics.csv usage_*); and the first evaluation at which each seed
reached 0.5 (the median over seeds; never: counted as missing). With --window LO:HI, also
the shares over the episodes that ended between env steps LO and HI (mean of the seeds'
means). A run that is not finished is left out and named.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sguide.figures import (
    EVAL_COLUMNS,
    METRICS_COLUMNS,
    Figure,
    Series,
    figure_curves,
    final_values,
    read_rows,
)

CONTROLLERS = ("ddpg", "pid", "oa")


def mean_shares(runs: list[list[dict]]) -> dict[str, float]:
    """The switch's share of each controller: each run's mean over its episodes, then the
    mean over runs (runs with no episode left out)."""
    runs = [rows for rows in runs if rows]
    return {k: float(np.mean([np.mean([r[f"usage_{k}"] for r in rows]) for rows in runs]))
            for k in CONTROLLERS}  # fmt: skip


def variant_numbers(
    dirs: list[Path], steps: int, eval_every: int, window: tuple[int, int] | None = None
) -> dict:
    fig = Figure("claims", "claims", (Series("v", run="v"),))
    values = final_values(figure_curves(fig, {"v": dirs}, {}, steps, eval_every))["v"]
    held = [json.loads((d / "heldout.json").read_text())["success_rate"] for d in dirs]
    episodes = [read_rows(d / "metrics.csv", (*METRICS_COLUMNS, "usage_ddpg")) for d in dirs]
    first_half = []
    for d in dirs:
        evals = read_rows(d / "eval.csv", EVAL_COLUMNS)
        reached = [r["env_step"] for r in evals if r["success_rate"] >= 0.5]
        first_half.append(reached[0] if reached else None)
    got = [s for s in first_half if s is not None]
    return {
        "seeds": len(dirs),
        "final_reward": values["final_reward"],
        "final_reward_std": values["final_reward_std"],
        "late_reward": values["late_reward"],
        "final_success": values["final_success"],
        "final_success_std": values["final_success_std"],
        "heldout": float(np.mean(held)),
        "heldout_std": float(np.std(held)),
        "heldout_min": min(held),
        "heldout_max": max(held),
        "heldout_per_seed": held,
        "share_last100": mean_shares([rows[-100:] for rows in episodes]),
        "share_window": None
        if window is None
        else mean_shares(
            [[r for r in rows if window[0] <= r["env_step"] < window[1]] for rows in episodes]
        ),
        "first_eval_at_0.5_median": float(np.median(got)) if got else None,
        "seeds_reaching_0.5": len(got),
    }


def folder_numbers(
    folder: Path, steps: int, eval_every: int, window: tuple[int, int] | None = None
) -> tuple[dict, list[str]]:
    out, left_out = {}, []
    for variant in sorted(p for p in folder.iterdir() if p.is_dir()):
        seeds = sorted(variant.glob("seed*"), key=lambda p: p.name)
        seeds = [d for d in seeds if d.name[4:].isdigit()]
        done = [d for d in seeds if (d / "done.json").is_file() and (d / "heldout.json").is_file()]
        left_out += [str(d) for d in seeds if d not in done]
        if done:
            out[variant.name] = variant_numbers(done, steps, eval_every, window)
    return out, left_out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--eval-every", type=int, default=5000)
    ap.add_argument(
        "--window", help="LO:HI env steps: also the shares over the episodes ending there"
    )
    ap.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    args = ap.parse_args()
    window = None
    if args.window:
        lo, sep, hi = args.window.partition(":")
        if not (sep and lo.isdigit() and hi.isdigit() and int(lo) < int(hi)):
            ap.error(f"--window {args.window!r}: expected LO:HI env steps, LO < HI")
        window = (int(lo), int(hi))
    everything = {}
    for folder in args.folders:
        numbers, left_out = folder_numbers(folder, args.steps, args.eval_every, window)
        everything[str(folder)] = numbers
        if args.json:
            continue
        print(f"\n{folder}" + (f"  (not finished, left out: {len(left_out)})" if left_out else ""))
        print("variant | seeds | reward end | last fifth | success end | held-out | min–max "
              "| DDPG/PID/OA share (last 100 ep.) | first eval ≥ 0.5 (median; seeds)")  # fmt: skip
        for v, n in numbers.items():
            s = n["share_last100"]
            first = n["first_eval_at_0.5_median"]
            print(
                f"{v} | {n['seeds']} | {n['final_reward']:.2f} ± {n['final_reward_std']:.2f} | "
                f"{n['late_reward']:.2f} | {n['final_success']:.2f} ± {n['final_success_std']:.2f}"
                f" | {n['heldout']:.2f} ± {n['heldout_std']:.2f} | "
                f"{n['heldout_min']:.2f}–{n['heldout_max']:.2f} | "
                f"{s['ddpg']:.2f}/{s['pid']:.2f}/{s['oa']:.2f} | "
                f"{'never' if first is None else f'{first / 1000:.0f}k'}; {n['seeds_reaching_0.5']}"
                + ("" if window is None else " | in {}–{}: {ddpg:.2f}/{pid:.2f}/{oa:.2f}".format(
                    *window, **n["share_window"]))
            )  # fmt: skip
    if args.json:
        print(json.dumps(everything, indent=1))


if __name__ == "__main__":
    main()
