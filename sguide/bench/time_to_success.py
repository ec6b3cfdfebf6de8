"""`sguide bench time-to-success`: wall-clock to a good DDPG-alone policy, sguide against SB3.

Four contenders, one after the other, each from a fresh start on this machine:

- ``train``: `sguide train` (every role in one process), a subprocess;
- ``up``: `sguide up` (router, replay, learner, evaluator, 2 actors), a subprocess;
- ``td3``, ``ddpg``: stable-baselines3's TD3 and DDPG (the `bench` extra), a subprocess each, on
  the project's Gymnasium env (TurtlebotEnv, the configured world: stage by default) with the
  project's network sizes and DDPG settings (ddpg.hidden 100-100, lr_actor, lr_critic, gamma,
  tau, batch_size, OU noise theta/sigma; replay.min_size steps before learning) and 3x the
  env-step budget. SB3's replay is its own (uniform) and so are its first random steps.

Each policy is evaluated alone every --eval-every env steps on the same train.eval_episodes
goals and headings (train.eval_seed) by the same code: sguide's rows come from its eval.csv
(services/evaluator; `sguide train` counts env steps, the stack's evaluator learner updates,
which the replay's rate limit keeps at one per env step past replay.min_size); SB3's actor is
wrapped as a policy callable and run on a PolicyEvaluator's own worlds and goals by its
`run`. `sguide train` and SB3 evaluate their last policy too.

Time to success: wall-clock from a contender's process start to the end of its first
evaluation with success >= --target (for sguide, the moment eval.csv got that row); the
contender is stopped there. One that never reaches it runs its whole budget; its time is null
and its whole wall time is reported under "lower_bound". Each contender's result is written
to <--out>/<settings>/<contender>.json as it ends (its run directory and log beside it); a
rerun with the same settings skips finished contenders unless --fresh.

The last line is one JSON object: {"sguide_train_s", "sguide_up_s", "sb3_td3_s",
"sb3_ddpg_s", "speedup_vs_best_sb3", "lower_bound", "speedup_is_lower_bound", and the
settings}. The speedup is the best SB3 time (a lower bound for one that never got there) over
the best sguide time; null when no sguide contender reached the target or no SB3 one ran.

With --seeds (e.g. 0-4), all of it runs once per seed (each seed's results cached in its own
folder, as a --seed run writes them), each seed's line is printed as it ends, and the last
line holds medians over the seeds under the same keys (see `summarize_seeds`), with "seeds"
and "per_seed" (every seed's own line). One seed's time is noisy: SB3 DDPG took 20k env
steps to 0.9 on one seed and 185k on the next.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sguide.common.atomic import atomic_write_bytes
from sguide.common.config import Config, ConfigError, load_config
from sguide.common.rundir import RunDir

PROG = "sguide bench time-to-success"
# contender -> its key in the JSON line, in the order they run
CONTENDERS = {
    "train": "sguide_train_s",
    "up": "sguide_up_s",
    "td3": "sb3_td3_s",
    "ddpg": "sb3_ddpg_s",
}
SGUIDE, SB3 = ("train", "up"), ("td3", "ddpg")
# the settings in the JSON line, beside the times (and "seed", or "seeds" over several)
SETTING_KEYS = ("target", "budget", "sb3_budget", "eval_every", "eval_episodes")
SB3_BUDGET_FACTOR = 3
POLL_S = 0.5  # between looks at a subprocess's eval.csv
HEARTBEAT_S = 30.0  # between "still running" lines
STOP_WAIT_S = 120.0  # for a stopped contender to exit (`sguide up` stops a whole stack)
OUTCOME_FIELDS = {"contender", "budget", "wall_s", "evals", "reached_s", "reached_env_step"}
SB3_MISSING = (
    "stable-baselines3 is not installed (it is in the bench extra: pip install -e '.[bench]'); "
    "or leave SB3 out with --only train,up"
)


@dataclass(frozen=True)
class Settings:
    budget: int  # sguide's env steps; SB3 gets SB3_BUDGET_FACTOR times as many
    target: float
    seed: int
    eval_every: int
    eval_episodes: int
    overrides: tuple[str, ...] = ()

    def budget_of(self, contender: str) -> int:
        return self.budget * (SB3_BUDGET_FACTOR if contender in SB3 else 1)

    def tag(self) -> str:
        """The folder name of these settings' results: a rerun with others starts afresh."""
        digest = hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()
        return f"budget{self.budget}-seed{self.seed}-{digest[:8]}"

    def config_overrides(self) -> list[str]:
        """The config every contender runs with (the --set ones last, so they win)."""
        return [
            f"train.seed={self.seed}",
            f"train.eval_episodes={self.eval_episodes}",
            *self.overrides,
        ]


@dataclass
class Outcome:
    """One contender's run: its evaluations (env step, success, wall s since its start)."""

    contender: str
    budget: int
    wall_s: float
    evals: list[dict] = field(default_factory=list)
    reached_s: float | None = None  # None: the target was never reached
    reached_env_step: int | None = None


def first_reaching(evals: list[dict], target: float) -> dict | None:
    """The first evaluation with success_rate >= target, or None."""
    return next((e for e in evals if e["success_rate"] >= target), None)


def finish(contender: str, budget: int, evals: list[dict], wall_s: float, target: float) -> Outcome:
    hit = first_reaching(evals, target)
    return Outcome(
        contender,
        budget,
        round(wall_s, 2),
        evals,
        hit["wall_s"] if hit else None,
        hit["env_step"] if hit else None,
    )


def announce(contender: str, row: dict) -> None:
    print(
        f"  {contender}: eval @ {row['env_step']} env steps: policy success "
        f"{row['success_rate']:.2f} ({row['wall_s']:.1f} s)",
        flush=True,
    )


# ----------------------------------------------------------------------------- sguide


def sguide_command(contender: str, s: Settings, run_dir: Path) -> list[str]:
    sets = [f"--set={o}" for o in s.config_overrides()]
    base = [sys.executable, "-m", "sguide.cli"]
    if contender == "train":
        return [
            *base,
            "train",
            f"--out={run_dir}",
            f"--steps={s.budget}",
            f"--set=train.eval_every={s.eval_every}",
            *sets,
        ]
    from sguide.common.net import free_port

    return [
        *base,
        "up",
        f"--run-id=tts-{run_dir.parent.name[-8:]}",
        f"--run-dir={run_dir}",
        f"--port={free_port()}",
        f"--steps={s.budget}",
        f"--set=evaluator.eval_every={s.eval_every}",
        *sets,
    ]


def new_eval_rows(path: Path, have: int, final: bool) -> list[dict[str, str]]:
    """eval.csv's rows after the first `have`; while the run goes on, a row caught half
    written is left for the next look (`final`: the file is complete, any problem raises)."""
    from sguide.services.evaluator.evaluator import read_eval_rows

    try:
        rows = read_eval_rows(path)
    except ValueError:
        if final:
            raise
        return []
    return rows[have:]


def run_sguide(contender: str, s: Settings, run_dir: Path, log_path: Path) -> Outcome:
    """Start `sguide train|up`, record each eval.csv row with its wall time from the start
    (the file's modification time), stop it at the first row that reaches the target."""
    csv_path = RunDir(run_dir).evals
    evals: list[dict] = []
    with log_path.open("w") as log:
        start = time.time()
        proc = subprocess.Popen(
            sguide_command(contender, s, run_dir),
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # our Ctrl-C reaches it through `stop_process`, in order
        )
        try:
            beat = start
            while True:
                ended = proc.poll() is not None
                for row in new_eval_rows(csv_path, len(evals), final=ended):
                    evals.append(
                        {
                            "env_step": int(float(row["env_step"])),
                            "success_rate": float(row["success_rate"]),
                            "wall_s": round(csv_path.stat().st_mtime - start, 2),
                        }
                    )
                    announce(contender, evals[-1])
                if ended or first_reaching(evals, s.target):
                    break
                if time.time() - beat >= HEARTBEAT_S:
                    beat = time.time()
                    print(f"  {contender}: {beat - start:.0f} s: {last_line(log_path)}", flush=True)
                time.sleep(POLL_S)
            wall = time.time() - start
        finally:
            stop_process(proc, run_dir if contender == "up" else None)
    if ended and proc.returncode != 0:
        raise RuntimeError(f"{contender} exited with status {proc.returncode}; see {log_path}")
    return finish(contender, s.budget, evals, wall, s.target)


def last_line(path: Path, width: int = 110) -> str:
    """The newest line of a log (its progress line), cut to `width` characters."""
    with path.open("rb") as f:
        f.seek(max(0, f.seek(0, os.SEEK_END) - 4096))
        lines = f.read().decode(errors="replace").strip().splitlines()
    return lines[-1][:width] if lines else "(no output yet)"


def stop_process(proc: subprocess.Popen, stack_dir: Path | None) -> None:
    """SIGTERM (`sguide up` then stops its stack in order), SIGKILL of its group after
    STOP_WAIT_S; then kill whatever the stack in `stack_dir` left behind."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if stack_dir is not None:
        from sguide.services.stack import stack_pids
        from sguide.services.supervisor_conf import socket_path

        for pid in stack_pids(str(socket_path(stack_dir))):
            print(f"  warning: killing process {pid} the stack left behind", file=sys.stderr)
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


# ----------------------------------------------------------------------------- SB3


def build_sb3(algo: str, env, cfg: Config, seed: int, budget: int):
    """SB3's TD3 or DDPG with the project's network sizes and DDPG settings."""
    import numpy as np
    from stable_baselines3 import DDPG, TD3
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise
    from stable_baselines3.common.utils import update_learning_rate

    d = cfg.ddpg
    shape = env.action_space.shape
    # SB3 adds its noise in the [-1, 1] action scale, sguide's actor in half-ranges of the
    # action box: the same noise, with SB3's dt = 1.
    noise = OrnsteinUhlenbeckActionNoise(
        mean=np.zeros(shape), sigma=np.full(shape, d.ou_sigma), theta=d.ou_theta, dt=1.0
    )
    model = {"td3": TD3, "ddpg": DDPG}[algo](
        "MlpPolicy",
        env,
        learning_rate=d.lr_critic,
        buffer_size=min(cfg.replay.capacity, budget),
        learning_starts=cfg.replay.min_size,
        batch_size=d.batch_size,
        tau=d.tau,
        gamma=d.gamma,
        train_freq=1,
        gradient_steps=1,
        action_noise=noise,
        policy_kwargs={"net_arch": [d.hidden, d.hidden]},
        seed=seed,
        device="cpu",
    )

    def own_rates(_optimizers=None) -> None:
        # SB3 sets one learning rate on every optimizer; actor and critic have their own here.
        update_learning_rate(model.actor.optimizer, d.lr_actor)
        update_learning_rate(model.critic.optimizer, d.lr_critic)

    model._update_learning_rate = own_rates
    own_rates()
    return model


def run_sb3_process(algo: str, s: Settings, out: Path) -> None:
    """`run_sb3` in a process of its own (a fresh start, like sguide's), its progress lines
    on ours; it writes the outcome file."""
    start = time.time()
    cmd = [sys.executable, "-m", "sguide.bench.time_to_success", *settings_argv(s)]
    cmd += [f"--out={out}", f"--only={algo}", f"--sb3-worker={start!r}"]
    done = subprocess.run(cmd)
    if done.returncode != 0:
        raise RuntimeError(f"{algo} exited with status {done.returncode}")


def run_sb3(algo: str, s: Settings, run_dir: Path, start: float) -> Outcome:
    """Train SB3 `algo` for its budget, evaluating its actor every s.eval_every env steps
    (and at the end); stop at the first evaluation that reaches the target. `start`: the
    time.time() this contender's process was started."""
    import torch

    from sguide.common.sim import TurtlebotEnv
    from sguide.common.viz import Viz
    from sguide.services.evaluator.evaluator import PolicyEvaluator

    cfg = load_config(None, s.config_overrides())
    torch.set_num_threads(cfg.train.threads)
    budget = s.budget_of(algo)
    evaluator = PolicyEvaluator(cfg, run_dir, Viz.disabled())  # the goals sguide is judged on
    env = TurtlebotEnv(config=cfg.sim)
    evals: list[dict] = []
    try:
        model = build_sb3(algo, env, cfg, s.seed, budget)

        def act(obs, info):
            return model.predict(obs, deterministic=True)[0]

        beat = [start]

        def on_step(_locals, _globals) -> bool:
            n = model.num_timesteps
            if n % s.eval_every and n < budget:
                if time.time() - beat[0] >= HEARTBEAT_S:
                    beat[0] = time.time()
                    print(f"  {algo}: {n}/{budget} env steps, {beat[0] - start:.0f} s", flush=True)
                return True
            result = evaluator.run(act)
            row = {"env_step": n, "success_rate": result.success_rate}
            evals.append({**row, "wall_s": round(time.time() - start, 2)})
            announce(algo, evals[-1])
            return result.success_rate < s.target  # False stops the learning

        model.learn(total_timesteps=budget, callback=on_step)
        wall = time.time() - start
    finally:
        env.close()
        evaluator.close()
    return finish(algo, budget, evals, wall, s.target)


# ----------------------------------------------------------------------------- results


def save_outcome(path: Path, o: Outcome) -> None:
    atomic_write_bytes(path, json.dumps(asdict(o), indent=1).encode(), fsync=False)


def load_outcome(path: Path, contender: str) -> Outcome:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(
            f"{path}: cannot read an earlier result ({e}); rerun with --fresh"
        ) from None
    if not isinstance(data, dict) or set(data) != OUTCOME_FIELDS:
        raise ValueError(f"{path}: not a result of this bench; rerun with --fresh")
    if data["contender"] != contender:
        raise ValueError(f"{path}: holds contender {data['contender']!r}, not {contender!r}")
    return Outcome(**data)


def summarize(outcomes: dict[str, Outcome], s: Settings) -> dict:
    """The JSON line: each contender's time (null: not reached or not run), the whole wall
    time of each that never reached the target, the speedup of sguide's best over SB3's."""
    times = {key: None for key in CONTENDERS.values()}
    lower: dict[str, float] = {}
    for c, o in outcomes.items():
        times[CONTENDERS[c]] = o.reached_s
        if o.reached_s is None:
            lower[CONTENDERS[c]] = o.wall_s
    reached = [o.reached_s for c, o in outcomes.items() if c in SGUIDE and o.reached_s is not None]
    best_sguide = min(reached, default=None)
    sb3 = [
        (o.wall_s, True) if o.reached_s is None else (o.reached_s, False)
        for c, o in outcomes.items()
        if c in SB3
    ]
    speedup, bound = None, False
    if best_sguide is not None and sb3:
        best_sb3, bound = min(sb3)
        speedup = round(best_sb3 / best_sguide, 3)
    return {
        **times,
        "speedup_vs_best_sb3": speedup,
        "lower_bound": lower,
        "speedup_is_lower_bound": bound,
        "target": s.target,
        "budget": s.budget,
        "sb3_budget": s.budget_of("td3"),
        "eval_every": s.eval_every,
        "eval_episodes": s.eval_episodes,
        "seed": s.seed,
    }


def median_or_none(values: list[float]) -> float | None:
    """The median, math.inf standing for "never got there"; None where the median is such a
    value (the contender failed on half the seeds or more)."""
    m = statistics.median(values)
    return None if m == math.inf else round(m, 3)


def was_run(line: dict, key: str) -> bool:
    """Whether a seed's `summarize` line has a result for contender `key` (not left out)."""
    return line[key] is not None or key in line["lower_bound"]


def summarize_seeds(per_seed: list[dict]) -> dict:
    """One line for several seeds' `summarize` lines, under the same keys.

    - A contender's time is the median over the seeds, a seed where it never reached the
      target counting as slower than any that did; null where the median is such a seed.
      Then `lower_bound` holds the median of its times and whole wall times: each seed's real
      time is at least its value there, so the median's is too.
    - The speedup is the median of the seeds' own speedups (paired: same seed, same goals), a
      seed where no sguide contender reached the target counting as the worst; null where the
      median is such a seed or no SB3 contender ran; a lower bound if any seed's is.
    """
    times: dict[str, float | None] = {}
    lower: dict[str, float] = {}
    for key in CONTENDERS.values():
        times[key] = None
        if not all(was_run(line, key) for line in per_seed):
            continue
        times[key] = median_or_none([math.inf if s[key] is None else s[key] for s in per_seed])
        if times[key] is None:
            bounds = [s[key] if s[key] is not None else s["lower_bound"][key] for s in per_seed]
            lower[key] = round(statistics.median(bounds), 2)
    speedup = None
    if all(any(was_run(s, CONTENDERS[c]) for c in SB3) for s in per_seed):
        # a seed without a speedup had no sguide time: the worst (0) of the lot
        m = statistics.median([s["speedup_vs_best_sb3"] or 0.0 for s in per_seed])
        speedup = round(m, 3) if m > 0 else None
    first = per_seed[0]
    return {
        **times,
        "speedup_vs_best_sb3": speedup,
        "lower_bound": lower,
        "speedup_is_lower_bound": any(s["speedup_is_lower_bound"] for s in per_seed),
        **{k: first[k] for k in SETTING_KEYS},
        "statistic": "median",
        "seeds": [s["seed"] for s in per_seed],
        "per_seed": per_seed,
    }


# ----------------------------------------------------------------------------- command


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Wall-clock to the first DDPG-alone evaluation with success >= --target, for "
        "`sguide train`, `sguide up`, SB3 TD3 and SB3 DDPG (3x the env-step budget), one after "
        "the other, on the same evaluation goals. Last line: JSON.",
    )
    p.add_argument("--budget", type=int, default=100_000, help="sguide's env steps (100000)")
    p.add_argument("--target", type=float, default=0.9, help="success rate to reach (0.9)")
    p.add_argument("--seed", type=int, default=0, help="seed of every contender (0)")
    p.add_argument(
        "--seeds",
        metavar="LIST",
        help="run once per seed and report medians, e.g. 0-4 or 0,1,2 (replaces --seed)",
    )
    p.add_argument("--only", default=",".join(CONTENDERS), help="subset, e.g. train,td3 (all)")
    p.add_argument("--eval-episodes", type=int, default=100, help="goals per evaluation (100)")
    p.add_argument("--eval-every", type=int, default=5000, help="env steps between evals (5000)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override for every contender (repeatable)",
    )
    p.add_argument(
        "--out", type=Path, default=Path("runs/bench/time-to-success"), help="results folder"
    )
    p.add_argument("--fresh", action="store_true", help="rerun contenders measured before")
    p.add_argument("--sb3-worker", type=float, help=argparse.SUPPRESS)  # run_sb3_process
    return p


def settings_argv(s: Settings) -> list[str]:
    """The command-line options that give `s` again."""
    argv = [f"--budget={s.budget}", f"--target={s.target!r}", f"--seed={s.seed}"]
    argv += [f"--eval-every={s.eval_every}", f"--eval-episodes={s.eval_episodes}"]
    return argv + [f"--set={o}" for o in s.overrides]


def parse_seeds(text: str) -> list[int]:
    """`0-4` or `0,1,2` (or both: `0-2,7`) -> the seeds in that order; ValueError naming it."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            first, _, last = part.strip().partition("-")
            seeds += range(int(first), int(last or first) + 1)
    except ValueError:
        raise ValueError(f"--seeds {text!r}: give seeds as 0-4 or 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r}: give each seed once, at least one")
    return seeds


def parse(argv: list[str]) -> tuple[list[Settings], list[str], argparse.Namespace]:
    """Settings (one per seed) and contenders from the command line; ValueError naming a bad
    option."""
    args = build_parser().parse_args(argv)
    for name in ("budget", "eval_episodes", "eval_every"):
        if getattr(args, name) <= 0:
            raise ValueError(
                f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}"
            )
    if not 0.0 <= args.target <= 1.0:
        raise ValueError(f"--target is a success rate in [0, 1], got {args.target}")
    only = [c.strip() for c in args.only.split(",") if c.strip()]
    unknown = [c for c in only if c not in CONTENDERS]
    if unknown or not only:
        raise ValueError(f"--only {args.only!r}: choose from {','.join(CONTENDERS)}")
    seeds = [args.seed] if args.seeds is None else parse_seeds(args.seeds)
    settings = [
        Settings(
            args.budget, args.target, seed, args.eval_every, args.eval_episodes, tuple(args.set)
        )
        for seed in seeds
    ]
    return settings, [c for c in CONTENDERS if c in only], args


def exit_on_sigterm(signum: int, _frame) -> None:
    raise SystemExit(128 + signum)  # unwinds through `finally`: the running contender stops


def main(argv: list[str]) -> int:
    try:
        settings, only, args = parse(argv)
        load_config(None, settings[0].config_overrides())  # a bad --set fails before any run
        if any(c in SB3 for c in only) and importlib.util.find_spec("stable_baselines3") is None:
            raise ValueError(SB3_MISSING)
    except (ConfigError, ValueError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, exit_on_sigterm)
    if args.sb3_worker is not None:
        ((s,), (algo,)) = settings, only
        folder = args.out / s.tag()
        save_outcome(folder / f"{algo}.json", run_sb3(algo, s, folder / algo, args.sb3_worker))
        return 0
    lines = []
    try:
        for s in settings:
            lines.append(summarize(run_contenders(s, only, args.out, args.fresh), s))
            if len(settings) > 1:
                print(f"seed {s.seed}: {json.dumps(lines[-1])}", flush=True)
    except (RuntimeError, ValueError) as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 1
    print(json.dumps(lines[0] if len(lines) == 1 else summarize_seeds(lines)))
    return 0


def run_contenders(s: Settings, only: list[str], out: Path, fresh: bool) -> dict[str, Outcome]:
    """Each contender in turn under settings `s`, or its result of an earlier run (unless
    `fresh`); RuntimeError or ValueError when one fails or a saved result is unreadable."""
    folder = out / s.tag()
    print(
        f"bench time-to-success: target {s.target}, sguide {s.budget} env steps, SB3 "
        f"{s.budget_of('td3')}, eval every {s.eval_every} on {s.eval_episodes} goals, seed "
        f"{s.seed}; {folder}",
        flush=True,
    )
    outcomes: dict[str, Outcome] = {}
    for c in only:
        path = folder / f"{c}.json"
        if path.exists() and not fresh:
            outcomes[c] = o = load_outcome(path, c)
            print(f"  {c}: measured before ({path}): {describe(o)}", flush=True)
            continue
        run_dir = folder / c
        shutil.rmtree(run_dir, ignore_errors=True)  # a half-done run starts afresh
        run_dir.mkdir(parents=True)
        print(f"  {c}: starting ({s.budget_of(c)} env steps; {run_dir})", flush=True)
        if c in SGUIDE:
            save_outcome(path, run_sguide(c, s, run_dir, folder / f"{c}.log"))
        else:
            run_sb3_process(c, s, out)
        outcomes[c] = o = load_outcome(path, c)
        print(f"  {c}: {describe(o)}", flush=True)
    return outcomes


def describe(o: Outcome) -> str:
    if o.reached_s is None:
        return f"never reached the target in {o.budget} env steps ({o.wall_s:.1f} s: lower bound)"
    return f"reached the target at {o.reached_env_step} env steps, {o.reached_s:.1f} s"


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
