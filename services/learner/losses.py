"""The method's losses as pure functions of tensors (cf. TorchRL objectives/ddpg.py).

Each returns a NamedTuple of named terms: the scalar to minimise plus the detached
quantities callers log or need (the per-sample TD error for replay priorities).

DDPG (paper §2.3): the critic regresses Q(x_t, a_t) on y = r + d Q'(x', mu'(x')), d the
transition's own discount (gamma^m for the m rewards r sums, 0 where the episode ended),
where a_t is the action the switch *executed* (the batch's action, not mu(x_t)); the
actor ascends Q(x, mu(x)). REINFORCE (Eq. 7-9): the switch ascends
sum_t log pi(s_t | x_t) (R - b^c - b(x_t)), and b^c, b(x) minimise E[(R - b^c - b(x))^2].
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn
from torch.func import functional_call

# ----------------------------------------------------------------------------- DDPG


class CriticLoss(NamedTuple):
    loss: torch.Tensor  # scalar: mean_i w_i (y_i - Q_i)^2
    td_error: torch.Tensor  # [B] y - Q, detached (priorities are |td| + eps)
    q: torch.Tensor  # [B] Q(x, a), detached
    target: torch.Tensor  # [B] y, detached


class ActorLoss(NamedTuple):
    loss: torch.Tensor  # scalar: -mean Q(x, mu(x))
    q: torch.Tensor  # [B] Q(x, mu(x)), detached


def td_target(reward: torch.Tensor, discount: torch.Tensor, next_q: torch.Tensor) -> torch.Tensor:
    """y = r + d Q'(x', mu'(x')), detached. `discount` d is each transition's own: gamma^m
    for the m rewards r sums (m = n_step, fewer where a time-out cut the window: a time-out
    bootstraps like any other step), 0 for terminal states (reach, crash)."""
    return (reward + discount * next_q).detach()


def critic_loss(
    q: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> CriticLoss:
    """Importance-weighted squared TD error. `q` carries the critic's graph; `weights`
    (prioritised replay's max-normalised IS weights) default to ones."""
    td = target.detach() - q
    sq = td.square()
    loss = (weights * sq).mean() if weights is not None else sq.mean()
    return CriticLoss(loss, td.detach(), q.detach(), target.detach())


def target_action(
    target_actor: nn.Module,
    next_features: torch.Tensor,
    noise: torch.Tensor | None = None,
    bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """mu'(x'), plus TD3's smoothing `noise` (already clipped, action units) clamped back
    into the action `bounds` (low, high)."""
    a = target_actor(next_features)
    return a if noise is None else noisy_action(a, noise, bounds)


def noisy_action(
    action: torch.Tensor, noise: torch.Tensor, bounds: tuple[torch.Tensor, torch.Tensor]
) -> torch.Tensor:
    """action + noise, clamped into the action bounds (low, high): both engines' formula."""
    low, high = bounds
    return torch.max(torch.min(action + noise, high), low)


def ddpg_critic_loss(
    critic: nn.Module,
    target_critic: nn.Module,
    target_actor: nn.Module,
    features: torch.Tensor,
    action: torch.Tensor,
    reward: torch.Tensor,
    next_features: torch.Tensor,
    discount: torch.Tensor,
    weights: torch.Tensor | None = None,
    twin: tuple[nn.Module, nn.Module] | None = None,
    noise: torch.Tensor | None = None,
    bounds: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> CriticLoss:
    """The critic's loss on a batch: Q is evaluated at the batch's (executed) `action`;
    the target nets run without gradient. With `twin` = (critic2, target_critic2) it is
    TD3's clipped double-Q: y uses the smaller target value, both critics regress on it,
    `loss` is their sum, and td_error / q are the first critic's."""
    with torch.no_grad():
        next_action = target_action(target_actor, next_features, noise, bounds)
        next_q = target_critic(next_features, next_action)
        if twin is not None:
            next_q = torch.min(next_q, twin[1](next_features, next_action))
    y = td_target(reward, discount, next_q)
    first = critic_loss(critic(features, action), y, weights)
    if twin is None:
        return first
    second = critic_loss(twin[0](features, action), y, weights)
    return first._replace(loss=first.loss + second.loss)


def actor_loss(actor: nn.Module, critic: nn.Module, features: torch.Tensor) -> ActorLoss:
    """-mean Q(x, mu(x)). The critic's parameters enter as constants (detached), so this
    loss gives gradients to the actor only; `features` should be detached by the caller
    if the perception must not learn from the actor."""
    frozen = {name: p.detach() for name, p in critic.named_parameters()}
    q = functional_call(critic, frozen, (features, actor(features)))
    return ActorLoss(-q.mean(), q.detach())


# ----------------------------------------------------------------------------- switch


class SwitchLoss(NamedTuple):
    policy_loss: torch.Tensor  # scalar: -(1/N) sum_n sum_t log pi(s_t|x_t) * advantage_t
    baseline_loss: torch.Tensor  # scalar: mean_t (R_t - b^c - b(x_t))^2; 0 without CVs
    advantage: torch.Tensor  # [M] the detached learning signal R - b^c - b(x) (or R)
    log_prob: torch.Tensor  # [M] log pi(s_t|x_t), detached


def reinforce_loss(
    log_prob: torch.Tensor,
    returns: torch.Tensor,
    n_episodes: int,
    baseline: torch.Tensor | None = None,
    centring: torch.Tensor | None = None,
) -> SwitchLoss:
    """REINFORCE with the two control variates of Eq. 9.

    `log_prob` [M]: log pi(s_t | x_t) of the decisions taken, over all M decisions of the
    `n_episodes` episodes, carrying the switch's graph. `returns` [M]: the R credited to
    each decision. `baseline` [M] = b(x_t) and `centring` (scalar b^c) carry their own
    graphs; both None is the no-control-variate variant (advantage = R). The advantage
    is detached in the policy term, so the policy loss trains only the switch and the
    baseline loss only b(x) and b^c.
    """
    if n_episodes < 1:
        raise ValueError(f"reinforce_loss: n_episodes must be >= 1, got {n_episodes}")
    returns = returns.detach()
    if baseline is None and centring is None:
        residual = None
        advantage = returns
    else:
        residual = returns
        if centring is not None:
            residual = residual - centring
        if baseline is not None:
            residual = residual - baseline
        advantage = residual.detach()
    policy = -(log_prob * advantage).sum() / n_episodes
    base = residual.square().mean() if residual is not None else log_prob.new_zeros(())
    return SwitchLoss(policy, base, advantage, log_prob.detach())


def taken_log_prob(log_probs: torch.Tensor, decision: torch.Tensor) -> torch.Tensor:
    """log pi(s_t | x_t): the [M, 3] log-probabilities gathered at the [M] decisions."""
    return log_probs.gather(1, decision.long().unsqueeze(1)).squeeze(1)
