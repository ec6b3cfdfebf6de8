"""Train and evaluate candidate `--world random` configurations over seeds, resumably.

    python scripts/clutter.py run --variants default,old --seeds 0,1,2 [--jobs 2]
    python scripts/clutter.py table --variants default,old --seeds 0,1,2

`run` trains each variant × seed with `sguide train --world random` (300k env steps unless
the variant says otherwise) into runs/clutter/<variant>-s<seed>/ (resumed from its checkpoint
if stopped), then evaluates its FINAL policy on the evaluation suite below with `sguide eval`
(goal seed 777), each set into results/clutter/<variant>-s<seed>/<set>.json; the policy file
and the run's eval.csv are copied beside them. Finished pieces are skipped, so running the
same command again continues a stopped experiment. `table` prints a markdown table of the
success (and crash) rates, per seed and the mean and minimum over the seeds.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RUNS, RESULTS = ROOT / "runs" / "clutter", ROOT / "results" / "clutter"
SGUIDE = [sys.executable, "-m", "sguide.cli"]
GOAL_SEED = 777
EPISODES_OUT = True  # sguide eval --episodes-out: per-episode lines beside each set
STEPS = 300_000

# Evaluation sets: name -> (--world, episodes per world).
SCALED = ROOT / "runs" / "worlds" / "field-x0.8"  # scripts/scale_worlds.py, made when missing
SUITE = {
    "field": ("heldout-field", 5),
    "field-x0.8": (str(SCALED), 5),
    "heldout": ("heldout", 10),
    "stage": ("stage", 100),
    "corridor": ("corridor", 100),
    "office": ("office", 100),
    "cluttered": ("cluttered", 100),
    "warehouse": ("warehouse", 100),
}

# Variant -> extra `sguide train` flags (after --world random). "steps=N" sets the budget.
VARIANTS: dict[str, list[str]] = {
    # Today's defaults: every world kind (fields included), six rays per beam.
    "default": [],
    # The defaults before this work: the four room-like kinds, one ray per beam.
    "old": ["--set", "sim.world_kinds=boxes,rooms,corridor,aisles", "--set", "sim.laser_rays=1"],
    "rays1": ["--set", "sim.laser_rays=1"],
    "classic": ["--set", "sim.world_kinds=boxes,rooms,corridor,aisles"],
    "margin10": ["--set", "sim.train_crash_margin=0.10"],
    # A crash margin that grows with speed: 5 cm + 0.2 s x v (15 cm at full speed).
    "speed": ["--set", "sim.train_margin_per_speed=0.2"],
    "speed600k": ["--set", "sim.train_margin_per_speed=0.2", "steps=600000"],
    "speed01": ["--set", "sim.train_margin_per_speed=0.1"],
    "speed-trail": ["--set", "sim.train_margin_per_speed=0.2", "--set", "sim.trail=6"],
    "speed-stack5": ["--set", "sim.train_margin_per_speed=0.2", "--set", "sim.stack=5"],
    # Finer beams, the same rays: 60 sectors of 4 degrees, 4 rays each (240 rays, as 40 x 6).
    "speed-beams60": [
        "--set",
        "sim.train_margin_per_speed=0.2",
        "--set",
        "sim.laser_beams=60",
        "--set",
        "sim.laser_rays=4",
    ],  # fmt: skip
    "m10-speed01": [
        "--set",
        "sim.train_crash_margin=0.10",
        "--set",
        "sim.train_margin_per_speed=0.1",
    ],  # fmt: skip
    "speed-c02": ["--set", "sim.train_margin_per_speed=0.2", "--set", "sim.time_penalty=0.02"],
    "steps600k": ["steps=600000"],
}


def flags_of(variant: str) -> tuple[list[str], int]:
    flags, steps = [], STEPS
    for item in VARIANTS[variant]:
        if item.startswith("steps="):
            steps = int(item.removeprefix("steps="))
        else:
            flags.append(item)
    return flags, steps


def log(msg: str) -> None:
    print(time.strftime("%H:%M:%S"), msg, flush=True)


def evaluate(out: Path, who: list[str], name: str) -> None:
    """Every SUITE set not yet in `out`: `sguide eval <who>` into out/<set>.json."""
    if not SCALED.is_dir():
        field = ROOT / "common" / "sim" / "worlds" / "heldout-field"
        script = ROOT / "scripts" / "scale_worlds.py"
        subprocess.run([sys.executable, str(script), str(field), "0.8", str(SCALED)], check=True)
    for set_name, (world, episodes) in SUITE.items():
        target = out / f"{set_name}.json"
        if target.is_file():
            continue
        cmd = [*SGUIDE, "eval", *who, "--world", world]
        cmd += ["--episodes", str(episodes), "--seed", str(GOAL_SEED)]
        cmd += ["--episodes-out", str(out / f"{set_name}.jsonl")] if EPISODES_OUT else []
        r = subprocess.run(cmd, capture_output=True, text=True)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        if r.returncode != 0 or not lines:
            log(f"{name}: eval {set_name} failed: {r.stderr[-500:]}")
            continue
        result = json.loads(lines[-1])
        tmp = target.with_suffix(".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(target)
        rates = f"success {result['success_rate']:.3f} crash {result['crash_rate']:.3f}"
        log(f"{name}: {set_name} {rates}")


def run_baseline(controller: str) -> None:
    out = RESULTS / "baselines" / controller
    out.mkdir(parents=True, exist_ok=True)
    evaluate(out, ["--controller", controller], controller)


def run_one(variant: str, seed: int) -> None:
    name = f"{variant}-s{seed}"
    run, out = RUNS / name, RESULTS / name
    out.mkdir(parents=True, exist_ok=True)
    flags, steps = flags_of(variant)
    if not (run / "done.json").is_file():
        resume = ["--resume"] if (run / "train" / "checkpoint.safetensors").is_file() else []
        cmd = [*SGUIDE, "train", "--world", "random", "--steps", str(steps), "--seed", str(seed)]
        cmd += ["--out", str(run), "--quiet", "--set", "viz.sink=off", *resume, *flags]
        log(f"{name}: train {' '.join(cmd[3:])}")
        run.mkdir(parents=True, exist_ok=True)
        with open(run / "train.log", "a") as f:
            r = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT)
        if r.returncode != 0:
            log(f"{name}: train failed ({r.returncode}); see {run / 'train.log'}")
            return
        (run / "done.json").write_text(json.dumps({"steps": steps, "flags": flags}))
        # Paths relative to the checkout: the command reads the same on any machine.
        said = [str(Path(a).relative_to(ROOT)) if a.startswith(str(ROOT)) else a for a in cmd[3:]]
        (out / "command.txt").write_text(" ".join(["sguide", *said]) + "\n")
    shutil.copy2(run / "policy.safetensors", out / "policy.safetensors")
    if (run / "eval.csv").is_file():
        shutil.copy2(run / "eval.csv", out / "eval.csv")
    evaluate(out, ["--policy", str(out / "policy.safetensors")], name)


def table(variants: list[str], seeds: list[int]) -> str:
    head = "| run | " + " | ".join(SUITE) + " |"
    lines = [head, "|---" * (len(SUITE) + 1) + "|"]
    for v in variants:
        per_set: dict[str, list[tuple[float, float]]] = {s: [] for s in SUITE}
        cells = []
        for s in SUITE:
            vals = []
            for seed in seeds:
                path = RESULTS / f"{v}-s{seed}" / f"{s}.json"
                if path.is_file():
                    r = json.loads(path.read_text())
                    vals.append((r["success_rate"], r["crash_rate"]))
            per_set[s] = vals
            cells.append(" / ".join(f"{a:.3f}".rstrip("0").rstrip(".") for a, _ in vals) or "—")
        lines.append(f"| {v}, seeds {','.join(map(str, seeds))} | " + " | ".join(cells) + " |")
        summary = []
        for s in SUITE:
            vals = per_set[s]
            if vals:
                mean = sum(a for a, _ in vals) / len(vals)
                crash = sum(c for _, c in vals) / len(vals)
                summary.append(f"{mean:.3f} ({min(a for a, _ in vals):.2f}; crash {crash:.3f})")
            else:
                summary.append("—")
        lines.append(f"| {v}: mean (min; crash) | " + " | ".join(summary) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("action", choices=["run", "table", "baselines"])
    ap.add_argument("--variants", default="default")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        sys.exit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.action == "table":
        print(table(variants, seeds))
        return
    if args.action == "baselines":
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(run_baseline, ["movebase", "oracle"]))
        return
    jobs = [(v, s) for s in seeds for v in variants]
    with ThreadPoolExecutor(args.jobs) as pool:
        for _ in pool.map(lambda job: run_one(*job), jobs):
            pass
    print(table(variants, seeds))


if __name__ == "__main__":
    main()
