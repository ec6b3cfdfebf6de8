"""Networks (common/nets.py) and the numpy actor-side Policy (common/policy.py)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from sguide.common.arch import (
    action_squash,
    conv_out_hw,
    critic_action_columns,
    critic_state_columns,
    feature_dim,
)
from sguide.common.config import Config
from sguide.common.nets import Actor, Critic, build_nets, policy_weights
from sguide.common.obs import ObsLayout
from sguide.common.policy import Policy, acting_weight_shapes, policy_weight_shapes
from sguide.common.switch import probs as switch_probs
from sguide.services.learner.learner import Learner

LASER = ObsLayout("laser", 3)
DEPTH = ObsLayout("depth", 3)


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_actor_bounds_even_for_extreme_outputs():
    torch.manual_seed(0)  # some draws put every output at one end (the last assert)
    cfg = Config()
    actor = Actor(LASER.dim, 100, cfg.sim.v_min, cfg.sim.v_max, cfg.sim.w_max)
    with torch.no_grad():
        actor.out.weight.mul_(1e4)
    a = actor(torch.randn(256, LASER.dim) * 10)
    assert a.shape == (256, 2)
    assert (a[:, 0] >= cfg.sim.v_min).all() and (a[:, 0] <= cfg.sim.v_max).all()
    assert (a[:, 1].abs() <= cfg.sim.w_max + 1e-6).all()
    # Both ends of the v range are reachable.
    assert a[:, 0].min() < cfg.sim.v_min + 0.01 and a[:, 0].max() > cfg.sim.v_max - 0.01


def test_critic_takes_the_action_at_the_second_layer():
    c = Critic(LASER.dim, 100)
    assert c.fc0.weight.shape == (100, LASER.dim) and c.fc1.weight.shape == (100, 102)
    x = torch.randn(5, LASER.dim)
    q1, q2 = c(x, torch.zeros(5, 2)), c(x, torch.ones(5, 2))
    assert q1.shape == (5,) and not torch.allclose(q1, q2)


def test_the_critic_reads_the_action_through_the_arch_columns_only():
    c = Critic(LASER.dim, 100)
    x = torch.randn(5, LASER.dim)
    with torch.no_grad():
        c.fc1.weight[:, critic_action_columns(100)] = 0.0
    assert torch.equal(c(x, torch.zeros(5, 2)), c(x, torch.ones(5, 2)))
    assert critic_state_columns(100).stop == critic_action_columns(100).start == 100


def test_action_squash_maps_onto_the_bounds_and_its_derivative_is_exact():
    cfg = Config()
    s = cfg.sim
    sq = action_squash(s.v_min, s.v_max, s.w_max).to(lambda a: torch.from_numpy(a).double())
    z = torch.linspace(-6, 6, 25, dtype=torch.float64).reshape(-1, 1).repeat(1, 2)
    z.requires_grad_(True)
    a = sq(z, torch)
    # The paper's form: v = v_min + (v_max - v_min) sigmoid(z0), w = w_max tanh(z1).
    expected_v = s.v_min + (s.v_max - s.v_min) * torch.sigmoid(z[:, 0])
    torch.testing.assert_close(a[:, 0], expected_v)
    torch.testing.assert_close(a[:, 1], s.w_max * torch.tanh(z[:, 1]))
    upstream = torch.linspace(-1, 2, 50, dtype=torch.float64).reshape(25, 2)
    (grad,) = torch.autograd.grad((a * upstream).sum(), z)
    torch.testing.assert_close(sq.backward(sq.inner(z, torch), upstream, torch).detach(), grad)
    # numpy and torch read the same numbers.
    np_sq = action_squash(s.v_min, s.v_max, s.w_max)
    np.testing.assert_allclose(np_sq(z.detach().numpy(), np), a.detach().numpy(), atol=1e-6)


@pytest.mark.parametrize("layout", [LASER, DEPTH])
@pytest.mark.parametrize("kind", ["stick-breaking", "softmax", "uniform"])
def test_the_torch_nets_have_the_arch_shapes(layout, kind):
    cfg = Config()
    cfg.switch.kind = kind
    weights = policy_weights(build_nets(layout, cfg, gen()))
    assert {k: v.shape for k, v in weights.items()} == acting_weight_shapes(layout, cfg)


def test_ddpg_init_and_seeding():
    cfg = Config()
    n = build_nets(LASER, cfg, gen(3))
    assert n.actor.out.weight.abs().max() <= 3e-3 and n.critic.out.bias.abs().max() <= 3e-3
    bound = 1 / np.sqrt(LASER.dim)
    assert n.actor.fc0.weight.abs().max() <= bound and n.actor.fc0.weight.abs().max() > 0.9 * bound
    assert n.critic.fc1.weight.abs().max() <= 1 / np.sqrt(102)
    same, other = build_nets(LASER, cfg, gen(3)), build_nets(LASER, cfg, gen(4))
    assert torch.equal(n.critic.fc0.weight, same.critic.fc0.weight)
    assert not torch.equal(n.critic.fc0.weight, other.critic.fc0.weight)


@pytest.mark.parametrize(
    "kind,controllers,n_logits,has_switch",
    [
        ("stick-breaking", ["ddpg", "pid", "oa"], 2, True),
        ("softmax", ["ddpg", "pid", "oa"], 3, True),
        ("argmax", ["ddpg", "oa"], 1, True),
        ("uniform", ["ddpg", "pid", "oa"], 0, False),
        ("stick-breaking", ["ddpg"], 0, False),
    ],
)
def test_switch_and_baseline_heads(kind, controllers, n_logits, has_switch):
    cfg = Config()
    cfg.switch.kind, cfg.switch.controllers = kind, controllers
    n = build_nets(LASER, cfg, gen())
    assert (n.switch is not None) == has_switch and (n.baseline is not None) == has_switch
    if has_switch:
        x = torch.randn(7, LASER.dim)
        assert n.switch(x).shape == (7, n_logits)
        assert n.baseline(x).shape == (7,)
    cfg.switch.control_variates = False
    assert build_nets(LASER, cfg, gen()).baseline is None


def test_switch_starts_near_its_prior():
    # Small final-layer init: stick-breaking starts at (1/2, 1/4, 1/4), the DDPG bias.
    n = build_nets(LASER, Config(), gen())
    p = switch_probs(n.switch(torch.randn(16, LASER.dim)), n.spec)
    np.testing.assert_allclose(p.detach().numpy(), np.tile([0.5, 0.25, 0.25], (16, 1)), atol=0.02)


def test_depth_cnn_filters_and_feature_size():
    n = build_nets(DEPTH, Config(), gen())
    shapes = [tuple(getattr(n.perception, f"conv{i}").weight.shape) for i in range(3)]
    assert shapes == [
        (8, 3, 4, 4),
        (16, 8, 4, 4),
        (32, 16, 4, 4),
    ]  # [4,4,3,8], [4,4,8,16], [4,4,16,32]
    h, w = conv_out_hw(DEPTH.height, DEPTH.width)
    assert n.perception.out_dim == 32 * h * w + 4 == feature_dim(DEPTH)
    f = n.perception(torch.rand(2, DEPTH.dim))
    assert f.shape == (2, n.perception.out_dim)
    assert n.actor.fc0.weight.shape[1] == n.perception.out_dim
    assert LASER.dim == 124 and n.perception.out_dim < DEPTH.dim


# ----------------------------------------------------------------------------- Policy


def _torch_outputs(learner: Learner, obs: np.ndarray):
    with torch.no_grad():
        f = learner.nets.perception(torch.from_numpy(obs))
        act = learner.nets.actor(f).numpy()
        p = (
            switch_probs(learner.nets.switch(f), learner.spec).numpy()
            if learner.nets.switch is not None
            else None
        )
    return act, p


def _perturbed_learner(layout, cfg, seed=0) -> Learner:
    learner = Learner(layout, cfg, seed, impl="plain")
    with torch.no_grad():  # move away from the near-constant init so outputs vary with obs
        for m in (learner.nets.actor, learner.nets.switch):
            if m is not None:
                m.out.weight.normal_(0, 0.3, generator=gen(seed + 1))
    return learner


@pytest.mark.parametrize("kind", ["stick-breaking", "softmax"])
def test_policy_equals_torch_nets_laser(kind):
    cfg = Config()
    cfg.switch.kind = kind
    learner = _perturbed_learner(LASER, cfg)
    pol = Policy(LASER, cfg)
    pol.load(learner.policy_weights())
    obs = np.random.default_rng(0).uniform(-0.5, 0.5, (9, LASER.dim)).astype(np.float32)
    act, p = _torch_outputs(learner, obs)
    np.testing.assert_allclose(pol.act(obs), act, atol=1e-5)
    np.testing.assert_allclose(pol.switch_probs(obs), p, atol=1e-5)
    one = pol.act(obs[3])
    assert one.shape == (2,) and one.dtype == np.float32
    np.testing.assert_allclose(one, act[3], atol=1e-5)
    assert pol.switch_probs(obs[3]).shape == (3,)


def test_policy_equals_torch_nets_depth():
    cfg = Config()
    learner = _perturbed_learner(DEPTH, cfg)
    with torch.no_grad():
        learner.nets.actor.fc0.weight.mul_(30)  # make the CNN features matter in the output
    pol = Policy(DEPTH, cfg)
    pol.load(learner.policy_weights())
    obs = np.random.default_rng(1).uniform(0, 1, (3, DEPTH.dim)).astype(np.float32)
    act, p = _torch_outputs(learner, obs)
    assert np.ptp(act[:, 1]) > 1e-3
    np.testing.assert_allclose(pol.act(obs), act, atol=1e-5)
    np.testing.assert_allclose(pol.switch_probs(obs), p, atol=1e-5)
    np.testing.assert_allclose(pol.act(obs[1]), act[1], atol=1e-5)


def test_policy_fixed_probabilities_without_a_switch_network():
    cfg = Config()
    cfg.switch.kind = "uniform"
    cfg.switch.controllers = ["ddpg", "oa"]
    pol = Policy(LASER, cfg)
    pol.load(Learner(LASER, cfg, 0, impl="plain").policy_weights())
    assert pol.switch_probs(np.zeros(LASER.dim, np.float32)).tolist() == [0.5, 0.0, 0.5]
    assert not any(k.startswith("switch.") for k in pol.shapes)


def test_policy_load_validates():
    cfg = Config()
    pol = Policy(LASER, cfg)
    with pytest.raises(RuntimeError, match="no weights"):
        pol.act(np.zeros(LASER.dim, np.float32))
    good = Learner(LASER, cfg, 0, impl="plain").policy_weights()
    assert set(good) == set(policy_weight_shapes(LASER, cfg))
    missing = dict(good)
    del missing["actor.fc1.bias"]
    with pytest.raises(ValueError, match="missing weights.*actor.fc1.bias"):
        pol.load(missing)
    with pytest.raises(ValueError, match="unexpected weights.*critic.fc0.weight"):
        pol.load({**good, "critic.fc0.weight": np.zeros((100, 124), np.float32)})
    with pytest.raises(ValueError, match=r"actor.out.weight has shape \(3, 100\)"):
        pol.load({**good, "actor.out.weight": np.zeros((3, 100), np.float32)})
    with pytest.raises(ValueError, match="switch.fc0.bias has non-finite"):
        pol.load({**good, "switch.fc0.bias": np.full(100, np.nan, np.float32)})
    pol.load(good)
    with pytest.raises(ValueError, match="observation must be"):
        pol.act(np.zeros(10, np.float32))


def test_policy_module_does_not_import_torch():
    code = (
        "import sys, sguide.common.policy, sguide.common.switch; sys.exit('torch' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
