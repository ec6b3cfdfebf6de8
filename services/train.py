"""`sguide train`: every role in one process, wired through the role interfaces.

actor loop (env + controllers + switch) → TableSink → replay table → Learner → LatestWeights
→ actor. The same ActorLoop, table and Learner run as separate services under `sguide up`.

Outputs under --out: metrics.csv (one row per episode), eval.csv (one row per DDPG-alone
evaluation), checkpoint.safetensors (everything needed to resume, written atomically),
policy.safetensors (the last DDPG policy) and policy_best.safetensors (best evaluation).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sguide.common.config import Config, ConfigError, describe_config, load_config, to_dict
from sguide.common.evaluate import EvalResult, policy_act, run_episodes
from sguide.common.policy import Policy
from sguide.common.policy_file import save_policy_file
from sguide.common.progress import Progress
from sguide.common.viz import Viz
from sguide.services.actor.loop import ActorLoop, EpisodeSummary
from sguide.services.learner.checkpoint import load_checkpoint, save_checkpoint
from sguide.services.learner.learner import Learner
from sguide.services.local import LatestWeights, TableSink, rng_state, set_rng_state
from sguide.services.replay.table import make_table

METRICS_FIELDS = [
    "env_step",
    "episode",
    "steps",
    "episode_return",
    "success",
    "event",
    "usage_ddpg",
    "usage_pid",
    "usage_oa",
    "window_heuristic_share",
    "guidance_exec_prob",
    "learner_step",
    "critic_loss",
    "actor_loss",
    "q_mean",
    "switch_loss",
    "baseline_loss",
    "switch_entropy",
    "wall_s",
]
EVAL_FIELDS = [
    "env_step",
    "success_rate",
    "crash_rate",
    "timeout_rate",
    "mean_return",
    "episodes",
    "wall_s",
]


@dataclass
class TrainResult:
    env_steps: int
    episodes: int
    learner_steps: int
    last_eval: EvalResult | None
    best_success: float
    out: Path


class Trainer:
    """Holds the wired roles of one in-process run; `run()` trains to cfg.train.steps."""

    def __init__(self, cfg: Config, quiet: bool = False) -> None:
        from sguide.common.sim import TurtlebotEnv, sample_goal_set

        self.cfg, self.quiet = cfg, quiet
        t = cfg.train
        self.out = Path(t.out)
        self.out.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(t.threads)
        torch.manual_seed(t.seed)
        self.env = TurtlebotEnv(config=cfg.sim)
        self.layout = self.env.unwrapped.layout
        self.learner = Learner(self.layout, cfg, t.seed)
        self.table = make_table(cfg.replay, self.layout.dim)
        self.sink = TableSink(self.table)
        self.weights = LatestWeights()
        self.weights.publish(0, self.learner.policy_weights())
        # The live view: runs/<out>/viz/train-0.rrd by default (viz.sink=save).
        self.viz = Viz.open(
            cfg.viz, run_id=self.out.name or "train", service="train", instance=0, run_dir=self.out
        )
        self.viz.log_world(self.env.unwrapped.world)
        self.viz.set_laser_angles(0, self.layout.beam_angles())
        self.actor = ActorLoop(
            self.env,
            self.layout,
            cfg,
            Policy(self.layout, cfg),
            self.sink,
            self.weights,
            seed=t.seed,
            observer=self.viz.observe if self.viz.enabled else None,
        )
        self.sample_rng = np.random.default_rng(t.seed + 1)
        self.eval_env = TurtlebotEnv(config=cfg.sim)
        self.eval_goals = sample_goal_set(
            self.eval_env.unwrapped.world, t.eval_episodes, t.eval_seed
        )
        self.eval_policy = Policy(self.layout, cfg)
        self.update_debt = 0.0
        self.last_metrics: dict[str, float] = {}
        self.last_switch: dict[str, float] = {}
        self.best_success = -1.0
        self.last_eval: EvalResult | None = None
        self.wall_offset = 0.0
        self.t0 = time.monotonic()

    # -- one iteration ------------------------------------------------------------------
    def _learn(self) -> None:
        cfg = self.cfg
        if len(self.table) < max(cfg.replay.min_size, cfg.ddpg.batch_size):
            return
        self.update_debt += cfg.train.updates_per_step
        while self.update_debt >= 1.0:
            self.update_debt -= 1.0
            batch = self.table.sample(
                cfg.ddpg.batch_size, self.sample_rng
            )  # β annealed by the table
            priorities, self.last_metrics = self.learner.update(batch)
            self.table.update_priorities(batch.indices, batch.keys, priorities)
            if self.viz.enabled and self.learner.step % 100 == 0:
                self.viz.learner_stats(
                    {**self.last_metrics, "replay_size": len(self.table)}, self.learner.step
                )
            if self.learner.step % cfg.learner.broadcast_every == 0:
                self.weights.publish(self.learner.step, self.learner.policy_weights())
        episodes = self.sink.take_episodes(cfg.switch.episodes_per_update)
        if episodes:
            self.last_switch = self.learner.update_switch(episodes) or self.last_switch
            if self.viz.enabled and self.last_switch:
                self.viz.learner_stats(self.last_switch, self.learner.step)

    def evaluate(self) -> EvalResult:
        self.eval_policy.load(self.learner.policy_weights())
        return run_episodes(self.eval_env, policy_act(self.eval_policy), self.eval_goals)

    def wall(self) -> float:
        return self.wall_offset + time.monotonic() - self.t0

    # -- files ----------------------------------------------------------------------
    def _append(self, name: str, fields: list[str], row: dict) -> None:
        path = self.out / name
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)

    def _episode_row(self, s: EpisodeSummary) -> dict:
        g = self.actor.guidance
        row = {
            "env_step": s.env_step,
            "episode": s.episode,
            "steps": s.steps,
            "episode_return": round(s.episode_return, 5),
            "success": int(s.event == "reach"),
            "event": s.event,
            "usage_ddpg": round(float(s.usage[0]), 4),
            "usage_pid": round(float(s.usage[1]), 4),
            "usage_oa": round(float(s.usage[2]), 4),
            "window_heuristic_share": round(g.heuristic_share(), 4),
            "guidance_exec_prob": round(g.exec_probability(s.env_step), 4),
            "learner_step": self.learner.step,
            "wall_s": round(self.wall(), 2),
        }
        for k in ("critic_loss", "actor_loss", "q_mean"):
            if k in self.last_metrics:
                row[k] = round(float(self.last_metrics[k]), 6)
        for k in ("switch_loss", "baseline_loss", "switch_entropy"):
            if k in self.last_switch:
                row[k] = round(float(self.last_switch[k]), 6)
        return row

    def save_policy(self, name: str) -> None:
        save_policy_file(
            self.out / name,
            self.learner.policy_weights(),
            self.cfg,
            {"env_step": self.actor.env_step, "learner_step": self.learner.step},
        )

    def checkpoint(self) -> None:
        # The actor takes the newest weights at every checkpoint, so a resumed run (which
        # can only restore the newest) acts exactly as the uninterrupted one.
        self.weights.publish(self.learner.step, self.learner.policy_weights())
        self.actor.poll_weights()
        tensors: dict = {f"learner/{k}": v for k, v in self.learner.state_dict().items()}
        tensors.update(
            {
                f"replay/{k}": torch.from_numpy(np.ascontiguousarray(v))
                for k, v in self.table.state_dict().items()
            }
        )
        meta = {
            "config": json.dumps(to_dict(self.cfg)),
            "env_step": str(self.actor.env_step),
            "episodes": str(self.actor.episodes),
            "actor_rng": json.dumps(rng_state(self.actor.rng)),
            "ou_state": json.dumps(self.actor.noise.x.tolist()),
            "sample_rng": json.dumps(rng_state(self.sample_rng)),
            "guidance": json.dumps(self.actor.guidance.state()),
            "update_debt": repr(self.update_debt),
            "best_success": repr(self.best_success),
            "wall_s": repr(self.wall()),
        }
        save_checkpoint(self.out / "checkpoint.safetensors", tensors, meta)

    def resume(self) -> bool:
        path = self.out / "checkpoint.safetensors"
        if not path.exists():
            return False
        tensors, meta = load_checkpoint(path)
        self.learner.load_state_dict(
            {k[8:]: v for k, v in tensors.items() if k.startswith("learner/")}
        )
        self.table.load_state_dict(
            {k[7:]: v.numpy() for k, v in tensors.items() if k.startswith("replay/")}
        )
        a = self.actor
        a.env_step, a.episodes = int(meta["env_step"]), int(meta["episodes"])
        set_rng_state(a.rng, json.loads(meta["actor_rng"]))
        set_rng_state(self.sample_rng, json.loads(meta["sample_rng"]))
        a.guidance.load_state(json.loads(meta["guidance"]))
        a.noise.x[:] = json.loads(meta["ou_state"])
        self.update_debt = float(meta["update_debt"])
        self.best_success = float(meta["best_success"])
        self.wall_offset = float(meta["wall_s"])
        self.weights.publish(self.learner.step, self.learner.policy_weights())
        a.poll_weights()
        # Rows written after the checkpoint (by a run that was then killed) come again.
        for name in ("metrics.csv", "eval.csv"):
            self._truncate_after(self.out / name, a.env_step)
        return True

    @staticmethod
    def _truncate_after(path: Path, env_step: int) -> None:
        if not path.exists():
            return
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
            fields = rows[0].keys() if rows else None
        keep = [r for r in rows if int(r["env_step"]) <= env_step]
        if fields is None or len(keep) == len(rows):
            return
        tmp = path.with_suffix(".tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(fields))
            w.writeheader()
            w.writerows(keep)
        os.replace(tmp, path)

    # -- the run --------------------------------------------------------------------
    def run(self) -> TrainResult:
        t = self.cfg.train
        progress = None if self.quiet else Progress(t.steps, "train", every_s=5.0)
        recent: list[EpisodeSummary] = []
        pending_checkpoint = pending_eval = False
        while self.actor.env_step < t.steps:
            summary = self.actor.step()
            self._learn()
            step = self.actor.env_step
            if t.eval_every and step % t.eval_every == 0:
                pending_eval = True
            if t.checkpoint_every and step % t.checkpoint_every == 0:
                pending_checkpoint = True
            if summary is not None:
                self._append("metrics.csv", METRICS_FIELDS, self._episode_row(summary))
                recent = (recent + [summary])[-50:]
                if self.viz.enabled:
                    self.viz.usage_overall(np.mean([r.usage for r in recent], axis=0), step)
                # Evaluate and checkpoint at episode boundaries: a resumed run then starts
                # a fresh episode exactly as the uninterrupted one would.
                if pending_eval:
                    pending_eval = False
                    self._record_eval(self.evaluate())
                if pending_checkpoint:
                    pending_checkpoint = False
                    self.save_policy("policy.safetensors")
                    self.checkpoint()
            if progress:
                progress.update(step, self._progress_text(recent))
        self.actor.flush()
        final = self.evaluate()
        self._record_eval(final)
        self.save_policy("policy.safetensors")
        self.checkpoint()
        return TrainResult(
            self.actor.env_step,
            self.actor.episodes,
            self.learner.step,
            final,
            self.best_success,
            self.out,
        )

    def _record_eval(self, result: EvalResult) -> None:
        self.last_eval = result
        self.viz.eval_result(result.summary(), self.actor.env_step)
        self._append(
            "eval.csv",
            EVAL_FIELDS,
            {"env_step": self.actor.env_step, **result.summary(), "wall_s": round(self.wall(), 2)},
        )
        if result.success_rate > self.best_success:
            self.best_success = result.success_rate
            self.save_policy("policy_best.safetensors")
        if not self.quiet:
            print(
                f"eval @ {self.actor.env_step}: success {result.success_rate:.2f} crash {result.crash_rate:.2f} "
                f"timeout {result.timeout_rate:.2f} return {result.mean_return:.2f}",
                file=sys.stderr,
                flush=True,
            )

    def _progress_text(self, recent: list[EpisodeSummary]) -> str:
        if not recent:
            return f"learner {self.learner.step}"
        usage = np.mean([s.usage for s in recent], axis=0)
        success = np.mean([s.event == "reach" for s in recent])
        ret = np.mean([s.episode_return for s in recent])
        return (
            f"ep {self.actor.episodes} return {ret:.2f} success {success:.2f} usage "
            f"ddpg/pid/oa {usage[0]:.2f}/{usage[1]:.2f}/{usage[2]:.2f} learner {self.learner.step}"
        )

    def close(self) -> None:
        self.viz.close()
        self.env.close()
        self.eval_env.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide train",
        description="Train DDPG with stochastic guidance, all roles in one process. Writes metrics.csv, "
        "eval.csv, checkpoint.safetensors and policy.safetensors under --out; --resume continues a run.",
        epilog="Config sections and fields (use --set SECTION.KEY=VALUE):\n" + describe_config(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config", type=Path, help="run config TOML (tables named after the sections below)"
    )
    p.add_argument("--world", help="shipped world name (stage, gazebo) or a world TOML file")
    p.add_argument("--steps", type=int, help="env steps of training (default 100000)")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--out", help="run directory (default runs/train)")
    p.add_argument(
        "--switch",
        choices=("stick-breaking", "softmax", "uniform", "argmax"),
        help="switch construction",
    )
    p.add_argument("--order", help="stick-breaking order, e.g. ddpg,oa,pid (StickBreaking2)")
    p.add_argument(
        "--controllers",
        help="controllers the switch may pick, a subset including ddpg (e.g. ddpg,pid)",
    )
    p.add_argument(
        "--no-control-variates", action="store_true", help="REINFORCE without b^c and b(x)"
    )
    p.add_argument(
        "--turn-off", choices=("usage", "fixed", "never"), help="guidance turn-off schedule"
    )
    p.add_argument(
        "--resume", action="store_true", help="continue from --out/checkpoint.safetensors"
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def config_from_args(args: argparse.Namespace) -> Config:
    overrides = []
    for flag, key in (
        ("world", "sim.world"),
        ("steps", "train.steps"),
        ("seed", "train.seed"),
        ("out", "train.out"),
        ("switch", "switch.kind"),
        ("order", "switch.order"),
        ("controllers", "switch.controllers"),
        ("turn_off", "switch.turn_off"),
    ):
        value = getattr(args, flag)
        if value is not None:
            overrides.append(f"{key}={value}")
    if args.no_control_variates:
        overrides.append("switch.control_variates=false")
    return load_config(args.config, overrides + list(args.set))


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(args)
        trainer = Trainer(cfg, quiet=args.quiet)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"sguide train: {e}", file=sys.stderr)
        return 2
    try:
        if args.resume:
            if trainer.resume():
                print(
                    f"resumed from {trainer.out / 'checkpoint.safetensors'} at env step {trainer.actor.env_step}",
                    file=sys.stderr,
                )
            else:
                print(f"no checkpoint in {trainer.out}; starting fresh", file=sys.stderr)
        result = trainer.run()
    finally:
        trainer.close()
    summary = {
        "env_steps": result.env_steps,
        "train_episodes": result.episodes,
        "learner_steps": result.learner_steps,
        "best_success_rate": result.best_success,
        "out": str(result.out),
        **(result.last_eval.summary() if result.last_eval else {}),
    }
    print(json.dumps(summary))
    return 0
