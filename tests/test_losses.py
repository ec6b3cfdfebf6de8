"""services/learner/losses.py against hand-computed values on tiny inputs."""

from __future__ import annotations

import math

import pytest
import torch

from sguide.common.nets import Actor, Critic
from sguide.services.learner import losses


def tiny_nets():
    """1-unit actor and critic with hand-set weights.

    actor: z = 0 for every input, so mu(x) = (v_min + v_range/2, 0) = (1, 0) with v in [0, 2].
    critic: Q(x, a) = relu(relu(x) + v + w) (fc0 = 1, fc1 = [1, 1, 1], out = 1, biases 0).
    """
    actor = Actor(1, 1, v_min=0.0, v_max=2.0, w_max=1.0)
    critic = Critic(1, 1)
    with torch.no_grad():
        for m in (actor, critic):
            for p in m.parameters():
                p.zero_()
        actor.fc0.weight.fill_(1.0)
        actor.fc1.weight.fill_(1.0)
        critic.fc0.weight.fill_(1.0)
        critic.fc1.weight.copy_(torch.tensor([[1.0, 1.0, 1.0]]))
        critic.out.weight.fill_(1.0)
    return actor, critic


def test_td_target_by_hand():
    """Each transition bootstraps with its own discount: a whole window's, one a time-out
    cut short (fewer rewards, a larger discount), a terminal one (none)."""
    y = losses.td_target(
        torch.tensor([1.0, 1.0, 2.0]), torch.tensor([0.125, 0.5, 0.0]), torch.tensor([3.0] * 3)
    )
    assert y.tolist() == [1.375, 2.5, 2.0]  # 1 + 0.5^3*3; 1 + 0.5*3; terminal: 2


def test_critic_loss_by_hand_with_importance_weights():
    q = torch.tensor([1.0, 2.0], requires_grad=True)
    out = losses.critic_loss(q, torch.tensor([2.0, 0.0]), torch.tensor([1.0, 0.5]))
    assert out.td_error.tolist() == [1.0, -2.0]
    assert out.loss.item() == pytest.approx((1.0 * 1.0 + 0.5 * 4.0) / 2)
    out.loss.backward()
    assert q.grad.tolist() == pytest.approx([-1.0, 1.0])  # -2 w td / B
    assert losses.critic_loss(q.detach(), torch.tensor([2.0, 0.0])).loss.item() == pytest.approx(
        2.5
    )


def test_ddpg_critic_loss_by_hand_uses_the_executed_action():
    actor, critic = tiny_nets()
    x, x_next = torch.tensor([[1.0]]), torch.tensor([[2.0]])
    executed = torch.tensor([[0.5, 0.5]])
    out = losses.ddpg_critic_loss(
        critic,
        critic,
        actor,
        x,
        executed,
        torch.tensor([1.0]),
        x_next,
        torch.tensor([0.9]),
    )
    # Q(x, a) = relu(1 + 0.5 + 0.5) = 2; y = 1 + 0.9 * Q(2, mu(2) = (1, 0)) = 1 + 0.9 * 3 = 3.7
    assert out.q.item() == pytest.approx(2.0)
    assert out.target.item() == pytest.approx(3.7)
    assert out.td_error.item() == pytest.approx(1.7)
    assert out.loss.item() == pytest.approx(1.7**2)
    # Another executed action gives another Q: the loss is taken at the batch's action, not mu(x).
    other = losses.ddpg_critic_loss(
        critic,
        critic,
        actor,
        x,
        torch.tensor([[0.0, -0.5]]),
        torch.tensor([1.0]),
        x_next,
        torch.tensor([0.9]),
    )
    assert other.q.item() == pytest.approx(0.5)


def test_terminal_transition_does_not_bootstrap():
    actor, critic = tiny_nets()
    out = losses.ddpg_critic_loss(
        critic, critic, actor, torch.tensor([[1.0]]), torch.tensor([[0.5, 0.5]]), torch.tensor([-5.0]),
        torch.tensor([[2.0]]), torch.tensor([0.0]),
    )  # fmt: skip
    assert out.target.item() == pytest.approx(-5.0)


def test_actor_loss_by_hand_and_gradient_isolation():
    actor, critic = tiny_nets()
    out = losses.actor_loss(actor, critic, torch.tensor([[1.0], [3.0]]))
    # mu = (1, 0): Q = relu(x + 1) -> (2, 4): loss = -3
    assert out.loss.item() == pytest.approx(-3.0)
    out.loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in critic.parameters())
    # d loss / d actor.out.bias[0] = -mean dQ/dv * dv/dz0 = -(1 * 2 * sigmoid'(0)) = -0.5
    assert actor.out.bias.grad[0].item() == pytest.approx(-0.5)
    assert actor.out.bias.grad[1].item() == pytest.approx(-1.0)  # w = tanh(z1): dw/dz1 = 1


def test_critic_loss_leaves_actor_gradients_zero():
    actor, critic = tiny_nets()
    target_actor, target_critic = tiny_nets()
    out = losses.ddpg_critic_loss(
        critic, target_critic, target_actor, torch.tensor([[1.0]]), torch.tensor([[0.5, 0.5]]),
        torch.tensor([1.0]), torch.tensor([[2.0]]), torch.tensor([0.9]),
    )  # fmt: skip
    out.loss.backward()
    for m in (actor, target_actor, target_critic):
        assert all(p.grad is None for p in m.parameters())
    assert critic.out.weight.grad is not None and critic.out.weight.grad.abs().item() > 0


def test_reinforce_loss_with_control_variates_by_hand():
    logp = torch.tensor([math.log(0.5), math.log(0.25)], requires_grad=True)
    baseline = torch.tensor([0.5, 1.0], requires_grad=True)
    centring = torch.tensor(0.5, requires_grad=True)
    out = losses.reinforce_loss(logp, torch.tensor([2.0, 2.0]), 1, baseline, centring)
    # advantage = R - b^c - b(x) = (1, 0.5)
    assert out.advantage.tolist() == pytest.approx([1.0, 0.5])
    assert out.policy_loss.item() == pytest.approx(-(math.log(0.5) * 1.0 + math.log(0.25) * 0.5))
    assert out.baseline_loss.item() == pytest.approx((1.0 + 0.25) / 2)
    out.policy_loss.backward(retain_graph=True)
    assert logp.grad.tolist() == pytest.approx([-1.0, -0.5])
    assert baseline.grad is None and centring.grad is None  # advantage is detached
    out.baseline_loss.backward()
    assert baseline.grad.tolist() == pytest.approx([-1.0, -0.5])  # -2 e / M
    assert centring.grad.item() == pytest.approx(-1.5)
    assert logp.grad.tolist() == pytest.approx([-1.0, -0.5])  # unchanged by the baseline loss


def test_reinforce_loss_without_control_variates_and_episode_normalisation():
    logp = torch.tensor([-1.0, -2.0, -0.5], requires_grad=True)
    out = losses.reinforce_loss(logp, torch.tensor([3.0, 3.0, -1.0]), n_episodes=2)
    assert out.advantage.tolist() == [3.0, 3.0, -1.0]
    assert out.policy_loss.item() == pytest.approx(-(-3.0 - 6.0 + 0.5) / 2)
    assert out.baseline_loss.item() == 0.0
    with pytest.raises(ValueError, match="n_episodes"):
        losses.reinforce_loss(logp, torch.zeros(3), n_episodes=0)


def test_taken_log_prob_gathers_the_decision():
    lp = torch.log(torch.tensor([[0.5, 0.25, 0.25], [0.7, 0.3, 0.0]]))
    out = losses.taken_log_prob(lp, torch.tensor([2, 1], dtype=torch.int8))
    assert out.tolist() == pytest.approx([math.log(0.25), math.log(0.3)])
