"""What a learner update engine is (learner.PlainEngine, fused.FusedEngine) and what both share.

The engines compute the same maths; the Learner (learner.py) picks one and hands itself
over as `LearnerParts`. This module sits below both so that neither engine imports the
other's module.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch
from torch import nn

from sguide.common.config import Config
from sguide.common.obs import ObsLayout
from sguide.common.switch import SwitchSpec

ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8


class LearnerParts(Protocol):
    """What an engine reads of its Learner."""

    layout: ObsLayout
    cfg: Config
    spec: SwitchSpec
    centring: nn.Parameter  # b^c

    def param_groups(self) -> dict[str, list[tuple[str, nn.Parameter]]]: ...

    def learning_rates(self) -> dict[str, float]: ...

    def target_pairs(self) -> list[tuple[str, torch.Tensor, torch.Tensor]]: ...


class Engine:
    """What an update engine provides (PlainEngine, fused.FusedEngine)."""

    def ddpg_update(
        self,
        obs,
        action,
        reward,
        next_obs,
        discount,
        weights,
        target_noise: torch.Tensor | None = None,
        update_actor: bool = True,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """One critic step on y = reward + discount Q'(next_obs, mu'(next_obs)), `discount`
        each transition's own (gamma^m, 0 where terminal); TD3's twin critics when the nets
        have critic2; `target_noise` [B, 2] added to the target action, then clamped to the
        action bounds. Then, when
        `update_actor`, one actor step and the soft target update. Returns (td [B], metrics)."""
        raise NotImplementedError

    def switch_update(
        self, obs: torch.Tensor, decision: np.ndarray, ret: torch.Tensor, n_episodes: int
    ) -> dict[str, float]:
        raise NotImplementedError

    def optim_state(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def load_optim_state(self, state: dict[str, torch.Tensor]) -> None:
        raise NotImplementedError


def switch_metrics(lp, policy_loss, baseline_loss, advantage, ret, centring) -> dict[str, float]:
    """Logged figures of a switch update (lp: [M, 3] log-probabilities, detached)."""
    p = lp.exp()
    entropy = -(torch.where(p > 0, p * lp, torch.zeros_like(p))).sum(1).mean()
    mean_p = p.mean(0)
    return {
        "switch_loss": policy_loss.item(),
        "baseline_loss": baseline_loss.item(),
        "advantage_mean": float(advantage.mean()),
        "advantage_std": float(advantage.std(unbiased=False)),
        "return_mean": float(ret.mean()),
        "centring": centring.item(),
        "switch_entropy": float(entropy),
        "p_ddpg": float(mean_p[0]),
        "p_pid": float(mean_p[1]),
        "p_oa": float(mean_p[2]),
    }
