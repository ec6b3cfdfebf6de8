"""DDPG-alone evaluation of policy weights: no noise, switch off, on fixed seeded goals.

`PolicyEvaluator` owns its own env and goal set (train.eval_episodes goals drawn from
train.eval_seed: the set `sguide train` and `sguide eval --seed` use), so it never shares
an env with the learning: `sguide train` calls it in-process, `sguide evaluator`
(services/evaluator/service.py) in a process of its own. It does not touch Zenoh.

Each `evaluate` appends one row to ``<run dir>/eval.csv`` (`EVAL_FIELDS`), logs the result
to the Rerun view (``curves/eval/*``) and, when the success rate beats the best so far,
writes ``<run dir>/policy_best.safetensors`` (the last policy stays the learner's
``policy.safetensors`` beside it). The best so far is rebuilt from eval.csv when the
evaluator is built (or `reload`ed), so a restarted evaluator keeps the right best; without
a policy_best file there is no best yet.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path

from sguide.common.atomic import CsvAppender, write_or_keep
from sguide.common.config import Config
from sguide.common.evaluate import ActFn, EvalResult, policy_act, pooled, run_episodes
from sguide.common.policy import Policy
from sguide.common.policy_file import save_policy_file
from sguide.common.rundir import RunDir
from sguide.common.viz import Viz

EVAL_WORLDS = 10  # validation worlds of a `--world random` run
LOG = logging.getLogger("evaluator")  # named as the evaluator service's logger

EVAL_FIELDS = [
    "env_step",
    "learner_step",
    "success_rate",
    "crash_rate",
    "timeout_rate",
    "mean_return",
    "episodes",
    "wall_s",
]


class EvaluationStopped(Exception):
    """Raised by a `between_steps` hook to abandon an evaluation; nothing is recorded."""


def read_eval_rows(path: Path) -> list[dict[str, str]]:
    """The rows of an eval.csv ([] if there is none); ValueError naming the file and the
    problem if its header is not `EVAL_FIELDS` or a row holds anything but numbers."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        header = reader.fieldnames
    if header is None:  # an empty file: nothing recorded yet
        return []
    if list(header) != EVAL_FIELDS:
        raise ValueError(
            f"{path}: header {','.join(header)} is not the evaluator's {','.join(EVAL_FIELDS)}; "
            "move the file away or point the run at another directory"
        )
    for i, row in enumerate(rows, start=2):
        for name in EVAL_FIELDS:
            try:
                value = float(row[name])
            except (TypeError, ValueError):
                value = math.nan
            if not math.isfinite(value):
                raise ValueError(f"{path}: line {i}: {name} {row[name]!r} is not a number")
    return rows


class PolicyEvaluator:
    """DDPG alone on a fixed goal set; records every result under `run_dir`."""

    def __init__(self, cfg: Config, run_dir: Path, viz: Viz) -> None:
        from sguide.common.sim import TurtlebotEnv, sample_goal_set
        from sguide.common.sim.world import RANDOM_WORLD
        from sguide.common.sim.worldgen import generate_world, params_for, world_seeds

        self.cfg, self.viz = cfg, viz
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        run = RunDir(self.run_dir)
        self.csv_path, self.best_path = run.evals, run.policy_best
        self.rows = CsvAppender(self.csv_path, EVAL_FIELDS, LOG)  # whole rows, a full disk too
        self.env = TurtlebotEnv(config=cfg.sim)
        self.layout = self.env.unwrapped.layout
        # (world, goals) pairs: the run's world, or for `--world random` EVAL_WORLDS
        # generated validation worlds (training seed space, drawn by train.eval_seed: never
        # the held-out test set, which must not pick the best checkpoint), goals split
        # evenly among them.
        worlds = [self.env.unwrapped.world]
        if cfg.sim.world == RANDOM_WORLD:
            seeds = world_seeds(cfg.train.eval_seed, EVAL_WORLDS)
            kinds = params_for(cfg.sim.world_kinds)
            worlds = [generate_world(s, kinds).world for s in seeds]
        per_world = -(-cfg.train.eval_episodes // len(worlds))
        self.sets = [
            (w, sample_goal_set(w, per_world, cfg.train.eval_seed + i))
            for i, w in enumerate(worlds)
        ]
        self.policy = Policy(self.layout, cfg, deployed=True)
        self.started = time.monotonic()
        self.best_success = -1.0  # no evaluation yet: the first one is the best
        self.last_row: dict[str, str] | None = None
        self.reload()

    def reload(self) -> None:
        """Rebuild the best success and the last row from eval.csv (e.g. after a caller
        truncated it on resume)."""
        rows = read_eval_rows(self.csv_path)
        self.last_row = rows[-1] if rows else None
        best = max((float(r["success_rate"]) for r in rows), default=-1.0)
        self.best_success = best if self.best_path.exists() else -1.0

    @property
    def goals(self) -> list:
        """Every evaluation goal (over all the evaluation worlds)."""
        return [g for _, goals in self.sets for g in goals]

    def run(self, act: ActFn) -> EvalResult:
        """Any controller `act` on this evaluator's worlds and goals, nothing recorded (so
        other learners' policies are judged on exactly the same episodes)."""
        results = []
        for world, goals in self.sets:
            if len(self.sets) > 1:
                self.env.unwrapped.set_world(world)
            results.append(run_episodes(self.env, act, goals))
        return pooled(results)

    @property
    def last_learner_step(self) -> int | None:
        """The learner step of the last recorded evaluation (None before any)."""
        return None if self.last_row is None else int(float(self.last_row["learner_step"]))

    def evaluate(
        self,
        weights: dict,
        env_step: int,
        learner_step: int,
        wall_s: float | None = None,
        between_steps: Callable[[], None] | None = None,
    ) -> EvalResult:
        """Run the DDPG policy of `weights` alone on the goal set and record the result.

        `env_step` and `learner_step` say where the run was when the weights were made;
        `wall_s` is the run's clock then (default: seconds since this evaluator was built).
        `between_steps` is called before every env step (a service answers its status
        queries there); it may raise EvaluationStopped to abandon the evaluation. Raises
        ValueError (from Policy.load) for weights of another network."""
        self.policy.load(weights)
        act = policy_act(self.policy)
        if between_steps is not None:
            act = _with_hook(act, between_steps)
        result = self.run(act)
        row = {
            "env_step": int(env_step),
            "learner_step": int(learner_step),
            **result.summary(),
            "wall_s": round(time.monotonic() - self.started if wall_s is None else wall_s, 2),
        }
        self.rows.append(row)
        self.last_row = {k: str(v) for k, v in row.items()}
        if result.success_rate > self.best_success:
            meta = {
                "env_step": int(env_step),
                "learner_step": int(learner_step),
                "success_rate": result.success_rate,
            }
            if write_or_keep(
                lambda: save_policy_file(self.best_path, weights, self.cfg, meta),
                f"the best policy {self.best_path}",
                LOG,
            ):  # not written (a full disk): the next better one tries again
                self.best_success = result.success_rate
        self.viz.eval_result(result.summary(), int(env_step))
        return result

    def close(self) -> None:
        self.rows.close()
        self.env.close()


def _with_hook(act: ActFn, hook: Callable[[], None]) -> ActFn:
    def act_after_hook(obs, info):
        hook()
        return act(obs, info)

    return act_after_hook
