"""The learning loop: one learner's work, whatever carries its data.

    batch ─▶ DDPG update ─▶ priorities out (PrioritySink)
                         └▶ every broadcast_every updates: weights out (WeightSink)
    switch episodes in ─▶ REINFORCE update every switch.episodes_per_update episodes
    every checkpoint_every updates: <run dir>/learner/checkpoint.safetensors + policy file

`sguide train` feeds it from an in-process table (`LatestWeights`, the table itself as the
priority sink); `sguide learner` from the replay service over Zenoh (`ZenohWeights`,
`ZenohPriorities` in service.py). Both write the same run-directory files
(`common.rundir`), so either can continue a run the other began.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from sguide.common.atomic import write_or_keep
from sguide.common.config import Config
from sguide.common.interfaces import PrioritySink, WeightSink
from sguide.common.policy_file import save_policy_file
from sguide.common.rundir import RunDir
from sguide.common.types import SampledBatch, SwitchEpisode
from sguide.common.viz import Viz
from sguide.services.learner.checkpoint import load_learner, save_learner
from sguide.services.learner.learner import Learner

LOG = logging.getLogger("learner")  # named as the learner service's logger
VIZ_EVERY = 100  # updates between learner figures in the Rerun view
USAGE_EPISODES = 50  # recent switch episodes in the overall controller shares
LOSS_FIELDS = ("critic_loss", "actor_loss", "q_mean", "td_abs_mean")
SWITCH_FIELDS = ("switch_loss", "baseline_loss", "switch_entropy", "p_ddpg", "p_pid", "p_oa")


@dataclass(frozen=True)
class LoopSchedule:
    """When the loop writes files, in learner updates (None: only when asked)."""

    checkpoint_every: int | None = None
    policy_every: int | None = None


class LearningLoop:
    """Updates, priorities, weights, switch episodes, figures and files of one learner."""

    def __init__(
        self,
        cfg: Config,
        learner: Learner,
        run: RunDir,
        weights: WeightSink,
        priorities: PrioritySink,
        viz: Viz,
        schedule: LoopSchedule = LoopSchedule(),
        view_extra: Callable[[], dict[str, float]] = dict,
        flush_priorities: Callable[[], None] = lambda: None,
    ) -> None:
        """`view_extra`: the owner's figures logged beside the learner's (e.g. replay size).
        `flush_priorities`: sends what a sink that batches priorities holds, called before
        every checkpoint (a restart resumes from it: what it held would be lost)."""
        self.cfg, self.learner, self.run = cfg, learner, run
        self.weights, self.priorities, self.viz = weights, priorities, viz
        self.schedule, self.view_extra = schedule, view_extra
        self.flush_priorities = flush_priorities
        self.metrics: dict[str, float] = {}  # of the newest DDPG update
        self.switch_metrics: dict[str, float] = {}  # of the newest switch update
        self.pending: list[SwitchEpisode] = []  # episodes waiting for a switch update
        self.usage: deque[np.ndarray] = deque(maxlen=USAGE_EPISODES)  # decisions per controller
        self.episodes_seen = 0
        self.checkpoints = 0
        self.weight_version = -1

    @property
    def step(self) -> int:
        return self.learner.step

    # ------------------------------------------------------------------ learning
    def update(self, batch: SampledBatch) -> None:
        """One DDPG update on `batch`; its priorities go out, and on schedule the weights,
        the figures and the files."""
        priorities, self.metrics = self.learner.update(batch)
        self.priorities.update_priorities(batch.indices, batch.keys, priorities)
        step, sched = self.learner.step, self.schedule
        if step % self.cfg.learner.broadcast_every == 0:
            self.broadcast()
        if self.viz.enabled and step % VIZ_EVERY == 0:
            self.view_stats()
        if sched.checkpoint_every and step % sched.checkpoint_every == 0:
            self.checkpoint()
        elif sched.policy_every and step % sched.policy_every == 0:
            self.save_policy()

    def add_episodes(self, episodes: Iterable[SwitchEpisode]) -> list[str]:
        """Queue switch episodes; REINFORCE runs on every switch.episodes_per_update of them.
        Returns the problems of groups the learner refused (e.g. a decision for a controller
        not in play): those episodes are dropped, the loop goes on."""
        added = 0
        for ep in episodes:
            self.pending.append(ep)
            self.usage.append(np.bincount(ep.decision, minlength=3)[:3])
            added += 1
        self.episodes_seen += added
        if added and self.viz.enabled:
            self.viz.usage_overall(np.sum(self.usage, axis=0), self.learner.step, timeline="update")
        problems = []
        n = self.cfg.switch.episodes_per_update
        while len(self.pending) >= n:
            group, self.pending = self.pending[:n], self.pending[n:]
            try:
                self.switch_metrics = self.learner.update_switch(group) or self.switch_metrics
            except ValueError as e:
                problems.append(str(e))
        return problems

    def broadcast(self) -> None:
        self.weights.publish(self.learner.step, self.learner.policy_weights())
        self.weight_version = self.learner.step

    def figures(self) -> dict[str, float]:
        """The newest losses and switch figures, by name."""
        out = {k: self.metrics[k] for k in LOSS_FIELDS if k in self.metrics}
        out.update({k: self.switch_metrics[k] for k in SWITCH_FIELDS if k in self.switch_metrics})
        return out

    def view_stats(self) -> None:
        """The learner's figures in the Rerun view, on the ``update`` timeline."""
        self.viz.learner_stats({**self.view_extra(), **self.figures()}, self.learner.step)

    # ------------------------------------------------------------------ files
    def save_policy(self, extra: dict[str, int] | None = None) -> None:
        meta = {"learner_step": self.learner.step, **(extra or {})}
        policy = self.learner.policy_weights()
        write_or_keep(
            lambda: save_policy_file(self.run.policy, policy, self.cfg, meta),
            f"the policy file {self.run.policy}",
            LOG,
        )

    def checkpoint(self, extra: dict[str, int] | None = None) -> bool:
        """The learner's checkpoint and the policy file (both atomic; a write that fails,
        e.g. on a full disk, is logged and leaves the previous file: the loop goes on).
        True if the checkpoint was written."""
        self.flush_priorities()
        path, meta = self.run.learner_checkpoint, {"episodes_seen": str(self.episodes_seen)}
        what = f"the learner checkpoint {path}"
        written = write_or_keep(lambda: save_learner(path, self.learner, self.cfg, meta), what, LOG)
        if written:
            self.checkpoints += 1
        self.save_policy(extra)
        return written

    def restore(self) -> bool:
        """Continue from the run's learner checkpoint if there is one (CheckpointError if it
        cannot be read); True if restored."""
        if not self.run.learner_checkpoint.exists():
            return False
        meta = load_learner(self.run.learner_checkpoint, self.learner, self.cfg)
        self.episodes_seen = int(meta.get("episodes_seen", "0"))
        return True
