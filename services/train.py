"""`sguide train`: every role in one process, wired through the role interfaces.

actor loop (env + controllers + switch) → TableSink → replay table → LearningLoop →
LatestWeights → actor. The same ActorLoop, table and LearningLoop run as separate services
under `sguide up`, and both write one run-directory layout (`common.rundir`): a run begun
here continues under `sguide up --run-id <name>` and the reverse.

Outputs under --out: metrics.csv (one row per episode), eval.csv (one row per DDPG-alone
evaluation), the learner's and the replay's checkpoints, train/checkpoint.safetensors (this
process's actor: RNG, noise, guidance — so a resumed run acts exactly as the uninterrupted
one), policy.safetensors (the last DDPG policy) and policy_best.safetensors (best evaluation).
A full disk stops none of it: a checkpoint that does not fit is logged and the previous one
stays whole (common.atomic.write_or_keep); csv rows that do not fit wait in memory and are
written whole once there is room (common.atomic.CsvAppender).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

from sguide.common import tensorfile
from sguide.common.atomic import CsvAppender, atomic_write_bytes, write_or_keep
from sguide.common.config import (
    PRESETS,
    Config,
    ConfigError,
    SwitchConfig,
    choices_of,
    describe_config,
    describe_presets,
    load_config,
    with_preset,
)
from sguide.common.evaluate import EvalResult
from sguide.common.experience import Experience
from sguide.common.policy import Policy
from sguide.common.progress import Progress
from sguide.common.rundir import RunDir
from sguide.common.sim.world import shipped_worlds
from sguide.common.viz import Viz
from sguide.services.actor.loop import ActorLoop, EpisodeSummary
from sguide.services.evaluator.evaluator import PolicyEvaluator
from sguide.services.learner.checkpoint import CheckpointError
from sguide.services.learner.learner import Learner
from sguide.services.learner.loop import LearningLoop
from sguide.services.local import LatestWeights, TableSink, rng_state, set_rng_state
from sguide.services.replay.checkpoint import (
    ReplayBooks,
    ReplayCheckpointError,
    load_replay,
    save_replay,
)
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
# The checkpoint of an earlier layout (one file for everything): refused, never half-read.
OLD_LAYOUT_CHECKPOINT = "checkpoint.safetensors"
LOG = logging.getLogger("train")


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
        from sguide.common.sim import training_env

        self.cfg, self.quiet = cfg, quiet
        t = cfg.train
        self.out = Path(t.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.run_dir = RunDir(self.out)
        torch.set_num_threads(t.threads)
        torch.manual_seed(t.seed)
        self.env = training_env(cfg.sim)  # the actor's; the evaluator builds its own
        self.layout = self.env.unwrapped.layout
        self.learner = Learner(self.layout, cfg, t.seed)
        self.table = make_table(cfg.replay, self.layout.dim, self.layout.kind)
        self.sink = TableSink(self.table)
        self.weights = LatestWeights()
        # The live view: runs/<out>/viz/train-0.rrd by default (viz.sink=save).
        self.viz = Viz.open(
            cfg.viz, run_id=self.out.name or "train", service="train", instance=0, run_dir=self.out
        )
        self.viz.log_world(self.env.unwrapped.world)
        self.viz.set_laser_angles(0, self.layout.beam_angles())
        self.loop = LearningLoop(
            cfg,
            self.learner,
            self.run_dir,
            self.weights,
            self.table,
            self.viz,
            view_extra=lambda: {"replay_size": len(self.table)},
        )
        self.loop.broadcast()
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
        self.evaluator = PolicyEvaluator(cfg, self.out, self.viz)
        self.metrics = CsvAppender(self.run_dir.metrics, METRICS_FIELDS, LOG)
        self.update_debt = 0.0
        self.last_eval: EvalResult | None = None
        self.wall_offset = 0.0
        self.t0 = time.monotonic()

    @property
    def best_success(self) -> float:
        return self.evaluator.best_success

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
            self.loop.update(batch)
        episodes = self.sink.take_episodes(cfg.switch.episodes_per_update)
        for problem in self.loop.add_episodes(episodes):
            print(f"sguide train: switch episode dropped: {problem}", file=sys.stderr)

    def evaluate(self) -> EvalResult:
        result = self.evaluator.evaluate(
            self.learner.policy_weights(), self.actor.env_step, self.learner.step, self.wall()
        )
        self.last_eval = result
        if not self.quiet:
            print(
                f"eval @ {self.actor.env_step}: policy success {result.success_rate:.2f} "
                f"crash {result.crash_rate:.2f} timeout {result.timeout_rate:.2f} "
                f"return {result.mean_return:.2f}",
                file=sys.stderr,
                flush=True,
            )
        return result

    def wall(self) -> float:
        return self.wall_offset + time.monotonic() - self.t0

    # -- files ----------------------------------------------------------------------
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
        figures = self.loop.figures()
        row.update({k: round(float(figures[k]), 6) for k in METRICS_FIELDS if k in figures})
        return row

    def checkpoint(self) -> bool:
        """The learner's, the replay's and this actor's state, in the run directory's layout
        (each file atomic; the trainer file, written last, names the learner step and the
        replay's count it belongs with, so a resume can tell a half-written set). A write
        that fails (a full disk) is logged and the files after it are not written, so the
        previous set stays whole for a resume; True if all were written."""
        # The actor takes the newest weights at every checkpoint, so a resumed run (which
        # can only restore the newest) acts exactly as the uninterrupted one.
        self.loop.broadcast()
        self.actor.poll_weights()
        # A checkpoint vouches for the csv rows before it (a resume redoes only those after):
        # while some still wait for room, the previous checkpoint stays.
        a = self.actor
        waiting = [
            str(rows.path) for rows in (self.metrics, self.evaluator.rows) if not rows.flush()
        ]
        if waiting:
            LOG.error(
                "checkpoint at env step %d skipped: rows of %s wait for room",
                a.env_step,
                " and ".join(waiting),
            )
            return False
        if not self.loop.checkpoint({"env_step": a.env_step}):
            return False
        books = ReplayBooks(
            inserted=self.sink.inserted,
            sampled=float(self.learner.step),
            rng=rng_state(self.sample_rng),
            replay_config=asdict(self.cfg.replay),
            experience=Experience.of(self.cfg),
        )
        replay_path = self.run_dir.replay_checkpoint
        if not write_or_keep(
            lambda: save_replay(replay_path, self.table, books),
            f"the replay checkpoint {replay_path}",
            LOG,
        ):
            return False
        meta = {
            "env_step": str(a.env_step),
            "episodes": str(a.episodes),
            "learner_step": str(self.learner.step),
            "replay_inserted": str(self.sink.inserted),
            "actor_rng": json.dumps(rng_state(a.rng)),
            "guidance": json.dumps(a.guidance.state()),
            "update_debt": repr(self.update_debt),
            "wall_s": repr(self.wall()),
            "fingerprint": Experience.of(self.cfg).fingerprint,
        }
        trainer_path = self.run_dir.trainer_checkpoint
        return write_or_keep(
            lambda: tensorfile.save(trainer_path, "trainer", {"ou_state": a.noise.x}, meta),
            f"the trainer checkpoint {trainer_path}",
            LOG,
        )

    def resume(self) -> bool:
        """Continue from the run directory, whichever way it was written; False if there is
        nothing to continue. A run written by `sguide up` has no trainer state: the actor
        then starts a fresh episode at the replay's env-step count."""
        run = self.run_dir
        if not run.learner_checkpoint.exists():
            if (self.out / OLD_LAYOUT_CHECKPOINT).exists():
                raise ConfigError(
                    f"{self.out / OLD_LAYOUT_CHECKPOINT} is a checkpoint of an older sguide layout "
                    "(one file); this version cannot continue it: start a new run directory"
                )
            return False
        try:
            self.loop.restore()
            books = (
                load_replay(run.replay_checkpoint, self.table, self.cfg)
                if run.replay_checkpoint.exists()
                else ReplayBooks()
            )
            tensors, meta = (
                tensorfile.load(run.trainer_checkpoint, "trainer")
                if run.trainer_checkpoint.exists()
                else ({}, {})
            )
        except (CheckpointError, ReplayCheckpointError, tensorfile.TensorFileError) as e:
            raise ConfigError(f"cannot resume {self.out}: {e}") from None
        a = self.actor
        self.sink.inserted = books.inserted
        if books.rng is not None:
            set_rng_state(self.sample_rng, books.rng)
        exact = meta.get("learner_step") == str(self.learner.step) and meta.get(
            "replay_inserted"
        ) == str(books.inserted)
        if exact:
            a.env_step, a.episodes = int(meta["env_step"]), int(meta["episodes"])
            set_rng_state(a.rng, json.loads(meta["actor_rng"]))
            a.guidance.load_state(json.loads(meta["guidance"]))
            a.noise.x[:] = tensors["ou_state"]
            self.update_debt = float(meta["update_debt"])
            self.wall_offset = float(meta["wall_s"])
        else:
            a.env_step = books.inserted
            if meta and not self.quiet:
                print(
                    f"sguide train: {run.trainer_checkpoint} does not match the learner and replay "
                    "checkpoints (a stop between writes, or the stack ran since): continuing from "
                    "the learner and the replay with a fresh episode",
                    file=sys.stderr,
                )
        self.loop.broadcast()
        a.poll_weights()
        # Rows written after the checkpoint (by a run that was then killed) come again.
        for path in (run.metrics, run.evals):
            self._truncate_after(path, a.env_step)
        self.evaluator.reload()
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
        out = io.StringIO(newline="")
        w = csv.DictWriter(out, fieldnames=list(fields))
        w.writeheader()
        w.writerows(keep)
        atomic_write_bytes(path, out.getvalue().encode())

    # -- the run --------------------------------------------------------------------
    def run(self) -> TrainResult:
        t = self.cfg.train
        progress = None
        if not self.quiet:
            progress = Progress(t.steps, "train", every_s=5.0, start_done=self.actor.env_step)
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
                self.metrics.append(self._episode_row(summary))
                recent = (recent + [summary])[-50:]
                # Evaluate and checkpoint at episode boundaries: a resumed run then starts
                # a fresh episode exactly as the uninterrupted one would.
                if pending_eval:
                    pending_eval = False
                    self.evaluate()
                if pending_checkpoint:
                    pending_checkpoint = False
                    self.checkpoint()
            if progress:
                progress.update(step, partial(self._progress_text, recent))
        self.actor.flush(final=True)
        final = self.evaluate()
        self.checkpoint()
        return TrainResult(
            self.actor.env_step,
            self.actor.episodes,
            self.learner.step,
            final,
            self.best_success,
            self.out,
        )

    def _progress_text(self, recent: list[EpisodeSummary]) -> str:
        policy = self.last_eval.success_rate if self.last_eval else None
        policy_text = f"policy success {policy:.2f}" if policy is not None else "policy success -"
        if not recent:
            return f"{policy_text} learner {self.learner.step}"
        usage = np.mean([s.usage for s in recent], axis=0)
        success = np.mean([s.event == "reach" for s in recent])
        ret = np.mean([s.episode_return for s in recent])
        return (
            f"ep {self.actor.episodes} return {ret:.2f} guided success {success:.2f} "
            f"{policy_text} usage ddpg/pid/oa {usage[0]:.2f}/{usage[1]:.2f}/{usage[2]:.2f} "
            f"learner {self.learner.step}"
        )

    def close(self) -> None:
        self.metrics.close()
        self.viz.close()
        self.env.close()
        self.evaluator.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide train",
        description="Train DDPG with stochastic guidance, all roles in one process. Writes metrics.csv, "
        "eval.csv, checkpoint.safetensors and policy.safetensors under --out; --resume continues a run.",
        epilog=describe_presets()
        + "\n\nConfig sections and fields (use --set SECTION.KEY=VALUE):\n"
        + describe_config(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--config", type=Path, help="run config TOML (tables named after the sections below)"
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="named configuration, applied after --config and before --set: paper = the paper's "
        "method exactly (the defaults differ from it where RESULTS.md measured better); "
        "authors = the paper preset plus what the authors' published code runs where it "
        "differs from the text (EXPERIMENTS.md); what each sets is listed below. A flag or "
        "--set that changes a field the preset sets wins, with a warning",
    )
    p.add_argument(
        "--world",
        help=f"shipped world name ({', '.join(shipped_worlds())}), a world TOML file, or random "
        "(generated worlds, a new one every sim.world_every episodes)",
    )
    p.add_argument("--steps", type=int, help="env steps of training (default 100000)")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--out", help="run directory (default runs/train)")
    p.add_argument(
        "--switch",
        choices=choices_of(SwitchConfig, "kind"),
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
        "--turn-off",
        choices=choices_of(SwitchConfig, "turn_off"),
        help="guidance turn-off schedule",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out (begun by sguide train or by sguide up)",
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
    later = overrides + list(args.set)
    return load_config(args.config, with_preset(args.preset, later, "sguide train"))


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
            try:
                resumed = trainer.resume()
            except ConfigError as e:
                print(f"sguide train: {e}", file=sys.stderr)
                return 2
            if resumed:
                print(
                    f"resumed {trainer.out} at env step {trainer.actor.env_step}, "
                    f"learner step {trainer.learner.step}",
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
