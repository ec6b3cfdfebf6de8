"""Package a trained policy as a shipped policy of sguide, with its model card.

    python scripts/generalist_card.py RUN_DIR RESULTS_DIR --command "sguide train ..." \\
        --train-wall-s 2400 --notes NOTES.md [--name generalist] [--commit SHA]

Copies RUN_DIR/policy.safetensors to common/policies/<name>.safetensors and writes the model
card common/policies/<name>.md: the prose of NOTES.md (what it is for, how it fails), its
{{TABLE}} replaced by the evaluation table and its {{CARD}} by one ```toml block that the code and tests read (common/policies/__init__.py): the file's
sha256, the command and commit that trained it, its sensor and observation layout, its action
bounds, its evaluation on every set of RESULTS_DIR (<set>.json from `sguide eval`, as
scripts/clutter.py writes them) and seeded samples that tests/test_shipped_policy.py plays
again (each episode's end, in order).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
from pathlib import Path

from sguide.common.evaluate import policy_act, run_episodes
from sguide.common.policies import POLICIES_DIR, file_sha256
from sguide.common.policy_file import load_policy_file
from sguide.common.sim import TurtlebotEnv, layout_for, resolve_world, sample_goal_set
from sguide.common.sim.world import load_world, world_files, world_folder

ROOT = Path(__file__).resolve().parent.parent
# Sets of the card's table, in order: name -> (the --world evaluated, episodes per world).
SETS = {
    "stage": ("stage", 100),
    "corridor": ("corridor", 100),
    "office": ("office", 100),
    "cluttered": ("cluttered", 100),
    "warehouse": ("warehouse", 100),
    "heldout": ("heldout", 10),
    "field": ("heldout-field", 5),
}
GOAL_SEED = 777
# Seeded samples of the table the test plays again: (set, worlds, goals per world).
SAMPLES = (("stage", 1, 20), ("field", 4, 5))
EVENT_CODE = {"reach": "r", "crash": "c", "timeout": "t"}


def sample_events(policy_path: Path, world: str, worlds: int, goals: int) -> str:
    """The ends of the first `goals` episodes (sguide eval's goal set, GOAL_SEED) of the first
    `worlds` worlds of `world` (a name or a shipped folder), one letter each."""
    folder = world_folder(world)
    files = [load_world(f) for f in world_files(folder)][:worlds] if folder else [world]
    out = []
    for w in files:
        w = resolve_world(w)
        policy, cfg = load_policy_file(policy_path, [f"sim.world={w.source}"])
        env = TurtlebotEnv(world=w, config=cfg.sim)
        try:
            result = run_episodes(env, policy_act(policy), sample_goal_set(w, goals, GOAL_SEED))
        finally:
            env.close()
        out.append("".join(EVENT_CODE[e] for e in result.events))
    return " ".join(out)


def toml_value(value) -> str:
    if value is None:
        return '"none"'
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(round(float(value), 4)) if isinstance(value, float) else str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("results", type=Path)
    ap.add_argument("--command", required=True)
    ap.add_argument("--train-wall-s", type=float, required=True)
    ap.add_argument("--notes", type=Path, required=True)
    ap.add_argument("--name", default="generalist")
    ap.add_argument("--commit", help="the commit the run trained at (default: HEAD now)")
    args = ap.parse_args()
    target = POLICIES_DIR / f"{args.name}.safetensors"
    shutil.copyfile(args.run / "policy.safetensors", target)
    _, cfg = load_policy_file(target)
    lay = layout_for(cfg.sim, resolve_world(cfg.sim.world))
    commit = (
        args.commit
        or subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
    )
    lines = [
        f"name = {toml_value(args.name)}",
        f"file = {toml_value(target.name)}",
        f"sha256 = {toml_value(file_sha256(target))}",
        f"size_bytes = {target.stat().st_size}",
        f"command = {toml_value(args.command)}",
        f"commit = {toml_value(commit)}",
        f"train_wall_s = {round(args.train_wall_s)}",
        'machine = "2-core x86_64 VM, no GPU"',
        "",
        "[observation]",
        f"kind = {toml_value(lay.kind)}",
        f"beams = {lay.beams}",
        f"fov_deg = {toml_value(lay.fov_deg)}",
        f"max_range = {toml_value(lay.max_range)}",
        f"laser_scale = {toml_value(lay.laser_scale)}",
        f"laser_rays = {cfg.sim.laser_rays}",
        f"stack = {lay.stack}",
        f"trail = {lay.trail}",
        f"goal_observation = {toml_value(cfg.sim.goal_observation)}",
        f"dim = {lay.dim}",
        "",
        "[actions]",
        f"v = [{cfg.sim.v_min!r}, {cfg.sim.v_max!r}]",
        f"w = [{-cfg.sim.w_max!r}, {cfg.sim.w_max!r}]",
        f"control_dt = {cfg.sim.control_dt!r}",
        "",
        "[network]",
        f"hidden = {cfg.ddpg.hidden}",
    ]
    table = [
        "| set | episodes | success | crash | time-out | time to goal (s) | path (m) | "
        "min clearance (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, (world, per_world) in SETS.items():
        result = json.loads((args.results / f"{name}.json").read_text())
        figures = [result.get(k) for k in ("time_to_goal_s", "path_length_m", "min_clearance_m")]
        table.append(
            f"| {name} (`--world {world}`) | {result['episodes']} | "
            f"{result['success_rate']:.3f} | {result['crash_rate']:.3f} | "
            f"{result['timeout_rate']:.3f} | "
            + " | ".join("—" if f is None else f"{f:.2f}" for f in figures)
            + " |"
        )
        lines += ["", "[[evaluation]]", f"set = {toml_value(name)}"]
        lines += [f"world = {toml_value(world)}", f"episodes_per_world = {per_world}"]
        lines += [f"seed = {GOAL_SEED}"]
        for key in (
            "episodes", "success_rate", "crash_rate", "timeout_rate", "time_to_goal_s",
            "path_length_m", "min_clearance_m", "mean_min_clearance_m",
        ):  # fmt: skip
            lines.append(f"{key} = {toml_value(result.get(key))}")
    for name, worlds, goals in SAMPLES:
        world = SETS[name][0]
        events = sample_events(target, world, worlds, goals)
        lines += ["", "[[sample]]", f"set = {toml_value(name)}", f"world = {toml_value(world)}"]
        lines += [f"worlds = {worlds}", f"goals = {goals}", f"seed = {GOAL_SEED}"]
        lines += [f"events = {toml_value(events)}"]
    notes = args.notes.read_text().rstrip()
    card = notes.replace("{{TABLE}}", "\n".join(table))
    card = card.replace("{{CARD}}", "```toml\n" + "\n".join(lines) + "\n```")
    (POLICIES_DIR / f"{args.name}.md").write_text(card + "\n")
    print(f"wrote {target} and {POLICIES_DIR / (args.name + '.md')}")


if __name__ == "__main__":
    main()
