"""REINFORCE (Eq. 7-9) on small bandits: unbiased, and the control variates cut variance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sguide.common.config import Config, SwitchConfig
from sguide.common.obs import ObsLayout
from sguide.common.policy import Policy
from sguide.common.switch import choose, log_probs, switch_spec
from sguide.common.types import SwitchEpisode
from sguide.services.learner import losses
from sguide.services.learner.learner import Learner

SPEC = switch_spec(SwitchConfig())  # stick-breaking over (ddpg, pid, oa)
# Two equally likely contexts with a common reward level (what b^c removes) and different
# levels per context (what b(x) removes),
# and a mean reward per (context, controller) -- in CONTROLLERS order (ddpg, pid, oa).
OFFSET = np.array([4.0, 12.0])
MEAN = np.array([[1.0, 2.0, 0.5], [0.0, -1.0, 1.5]])
NOISE = 0.5
THETA = torch.tensor([[0.3, -0.4], [-0.5, 0.8]], dtype=torch.float64)  # logits per context


def analytic_gradient() -> np.ndarray:
    """dJ/dtheta for J = sum_x p(x) sum_s xi_s(theta_x) E[R | x, s], by hand for Eq. 5."""
    grad = np.zeros((2, 2))
    for x in range(2):
        e1, e2 = 1 / (1 + np.exp(-THETA[x].numpy()))
        r1, r2, r3 = MEAN[x] + OFFSET[x]
        grad[x, 0] = 0.5 * e1 * (1 - e1) * (r1 - e2 * r2 - (1 - e2) * r3)
        grad[x, 1] = 0.5 * (1 - e1) * e2 * (1 - e2) * (r2 - r3)
    return grad


def sample(n: int, rng: np.random.Generator):
    x = rng.integers(0, 2, n)
    p = log_probs(THETA[x], SPEC).exp().numpy()
    u = rng.random(n)[:, None]
    s = (u > np.cumsum(p, axis=1)).sum(axis=1)
    r = OFFSET[x] + MEAN[x, s] + NOISE * rng.standard_normal(n)
    return x, s, torch.from_numpy(r)


def per_sample_gradients(x, s, ret, baseline=None, centring=None) -> np.ndarray:
    """The ascent direction g_i = d/dtheta log pi(s_i|x_i) * advantage_i, one row per sample,
    computed through losses.reinforce_loss (each sample its own episode)."""
    n = len(x)
    rows = THETA[x].clone().requires_grad_(True)
    taken = losses.taken_log_prob(log_probs(rows, SPEC), torch.from_numpy(s))
    out = losses.reinforce_loss(taken, ret, n, baseline, centring)
    out.policy_loss.backward()
    g_rows = -rows.grad.numpy() * n
    full = np.zeros((n, 2, 2))
    full[np.arange(n), x] = g_rows
    return full.reshape(n, 4)


def fit_baselines(x, ret, with_input: bool):
    """Fit b^c (and a per-context b(x) table) by gradient descent on the baseline loss."""
    centring = torch.zeros((), dtype=torch.float64, requires_grad=True)
    table = torch.zeros(2, dtype=torch.float64, requires_grad=True)
    logp = torch.zeros(len(x), dtype=torch.float64)
    for _ in range(200):
        b = table[x] if with_input else None
        losses.reinforce_loss(logp, ret, 1, b, centring).baseline_loss.backward()
        with torch.no_grad():
            for p in (centring, table):
                if p.grad is not None:
                    p -= 0.4 * p.grad
                    p.grad = None
    return centring.detach(), table.detach()


def test_reinforce_is_unbiased_and_control_variates_reduce_variance():
    rng = np.random.default_rng(0)
    truth = analytic_gradient().reshape(4)
    fx, _, fret = sample(20_000, rng)  # an independent sample to fit the baselines on
    c_only, _ = fit_baselines(fx, fret, with_input=False)
    c_both, table = fit_baselines(fx, fret, with_input=True)
    # The baseline loss drives b^c to E[R] and b^c + b(x) to E[R | x].
    assert c_only.item() == pytest.approx(fret.mean().item(), abs=1e-3)
    for ctx in range(2):
        assert (c_both + table[ctx]).item() == pytest.approx(
            fret[fx == ctx].mean().item(), abs=1e-2
        )

    x, s, ret = sample(200_000, rng)
    estimators = {
        "none": per_sample_gradients(x, s, ret),
        "centring": per_sample_gradients(x, s, ret, centring=c_only),
        "both": per_sample_gradients(
            x, s, ret, baseline=torch.from_numpy(table.numpy()[x]), centring=c_both
        ),
    }
    variance = {}
    for name, g in estimators.items():
        mean, se = g.mean(0), g.std(0) / np.sqrt(len(g))
        assert np.all(np.abs(mean - truth) < 4 * se + 1e-4), (name, mean, truth, se)
        variance[name] = g.var(0).sum()
    assert variance["centring"] < 0.7 * variance["none"]
    assert variance["both"] < 0.2 * variance["centring"]


def test_analytic_gradient_matches_autograd_of_the_expected_reward():
    theta = THETA.clone().requires_grad_(True)
    p = log_probs(theta, SPEC).exp()  # [2 contexts, 3]
    j = 0.5 * (p * torch.from_numpy(MEAN + OFFSET[:, None])).sum()
    j.backward()
    np.testing.assert_allclose(theta.grad.numpy(), analytic_gradient(), atol=1e-12)


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_learner_switch_learns_a_contextual_bandit(impl):
    """The best controller is PID when obs[0] > 0 and OA otherwise; the switch finds it."""
    layout = ObsLayout("laser", 3)
    cfg = Config()
    cfg.switch.lr = 3e-3
    learner = Learner(layout, cfg, seed=0, impl=impl)
    policy = Policy(layout, cfg)
    rng = np.random.default_rng(0)

    def best(obs):
        return np.where(obs[:, 0] > 0, 1, 2)

    for _ in range(120):
        policy.load(learner.policy_weights())
        obs = rng.uniform(-0.5, 0.5, (40, layout.dim)).astype(np.float32)
        probs = policy.switch_probs(obs)
        decision = np.array([choose(p, cfg.switch.kind, rng) for p in probs], dtype=np.int8)
        ret = (decision == best(obs)).astype(np.float32)
        learner.update_switch([SwitchEpisode(obs, decision, ret, float(ret.sum()), "timeout")])
    policy.load(learner.policy_weights())
    test = rng.uniform(-0.5, 0.5, (400, layout.dim)).astype(np.float32)
    p_best = policy.switch_probs(test)[np.arange(400), best(test)]
    assert p_best.mean() > 0.5  # from 0.25 at the start
