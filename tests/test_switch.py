"""The switch constructions (Eq. 5-6) and the sampler."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sguide.common.config import ConfigError, SwitchConfig, load_config
from sguide.common.switch import SwitchSpec, choose, log_probs, probs, probs_numpy, switch_spec
from sguide.common.types import DDPG, OA, PID


def sig(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def spec(kind="stick-breaking", order=("ddpg", "pid", "oa"), controllers=("ddpg", "pid", "oa")):
    return switch_spec(SwitchConfig(kind=kind, order=list(order), controllers=list(controllers)))


@pytest.mark.parametrize("a1,a2", [(0.0, 0.0), (1.5, -0.7), (-2.0, 3.0), (4.0, 4.0)])
def test_stick_breaking_default_order_matches_eq5(a1, a2):
    e1, e2 = sig(a1), sig(a2)
    p = probs(torch.tensor([[a1, a2]], dtype=torch.float64), spec())[0].numpy()
    assert p[DDPG] == pytest.approx(e1, abs=1e-12)
    assert p[PID] == pytest.approx(e2 * (1 - e1), abs=1e-12)
    assert p[OA] == pytest.approx((1 - e1) * (1 - e2), abs=1e-12)
    np.testing.assert_allclose(probs_numpy(np.array([a1, a2]), spec()), p, atol=1e-12)


@pytest.mark.parametrize("a1,a2", [(0.0, 0.0), (1.5, -0.7), (-2.0, 3.0)])
def test_stick_breaking2_order_ddpg_oa_pid(a1, a2):
    s = spec(order=("ddpg", "oa", "pid"))
    e1, e2 = sig(a1), sig(a2)
    p = probs(torch.tensor([[a1, a2]], dtype=torch.float64), s)[0].numpy()
    assert p[DDPG] == pytest.approx(e1, abs=1e-12)
    assert p[OA] == pytest.approx(e2 * (1 - e1), abs=1e-12)
    assert p[PID] == pytest.approx((1 - e1) * (1 - e2), abs=1e-12)


def test_zero_logits_bias_towards_ddpg():
    p = probs(torch.zeros(1, 2), spec())[0]
    assert p.tolist() == pytest.approx([0.5, 0.25, 0.25])


def test_softmax_and_uniform_and_argmax():
    a = torch.tensor([[0.2, -1.0, 2.0]], dtype=torch.float64)
    p = probs(a, spec("softmax"))[0]
    np.testing.assert_allclose(p.numpy(), torch.softmax(a, 1)[0].numpy(), atol=1e-12)
    u = probs(torch.zeros(1, 0), spec("uniform"))[0]
    assert u.tolist() == pytest.approx([1 / 3] * 3)
    u2 = probs_numpy(np.zeros(0), spec("uniform", controllers=("ddpg", "oa")))
    assert u2.tolist() == pytest.approx([0.5, 0.0, 0.5])
    b = torch.tensor([[0.4, 1.1]])
    np.testing.assert_allclose(probs(b, spec("argmax")).numpy(), probs(b, spec()).numpy())
    rng = np.random.default_rng(0)
    assert choose(np.array([0.2, 0.5, 0.3]), "argmax", rng) == PID
    assert choose(np.array([0.4, 0.2, 0.4]), "argmax", rng) == DDPG  # ties go to DDPG


def test_number_of_logits_per_construction_and_subset():
    assert spec().n_logits == 2
    assert spec("softmax").n_logits == 3
    assert spec("uniform").n_logits == 0
    assert spec("argmax").n_logits == 2
    assert spec(controllers=("ddpg", "pid")).n_logits == 1
    assert spec(controllers=("ddpg",)).n_logits == 0
    assert spec("softmax", controllers=("ddpg",)).n_logits == 0


@pytest.mark.parametrize(
    "controllers,expected_zero",
    [
        (("ddpg",), [PID, OA]),
        (("ddpg", "pid"), [OA]),
        (("ddpg", "oa"), [PID]),
        (("ddpg", "pid", "oa"), []),
    ],
)
@pytest.mark.parametrize("kind", ["stick-breaking", "softmax", "uniform", "argmax"])
def test_subsets_put_zero_on_absent_controllers(controllers, expected_zero, kind):
    s = spec(kind, controllers=controllers)
    logits = torch.randn(4, s.n_logits, generator=torch.Generator().manual_seed(1))
    p = probs(logits, s)
    assert p.shape == (4, 3)
    for i in expected_zero:
        assert (p[:, i] == 0).all()
    assert (p[:, DDPG] > 0).all()
    np.testing.assert_allclose(p.sum(1).numpy(), 1.0, atol=1e-6)


def test_two_controller_stick_breaking_is_a_sigmoid():
    s = spec(controllers=("ddpg", "oa"))
    p = probs(torch.tensor([[0.8]], dtype=torch.float64), s)[0]
    assert p[DDPG].item() == pytest.approx(sig(0.8))
    assert p[OA].item() == pytest.approx(1 - sig(0.8))


def test_a_fixed_switch_gives_each_controller_its_share_whatever_the_order():
    cfg = SwitchConfig(
        kind="fixed",
        order=["ddpg", "oa", "pid"],
        controllers=["ddpg", "pid", "oa"],
        shares=[0.75, 0.2, 0.05],  # in the controllers' order: ddpg, pid, oa
    )
    s = switch_spec(cfg)
    assert s.n_logits == 0 and not s.trainable
    p = probs(torch.zeros(4, 0, dtype=torch.float64), s)
    assert p.shape == (4, 3) and p[2].tolist() == pytest.approx([0.75, 0.2, 0.05])
    np.testing.assert_allclose(probs_numpy(np.zeros(0), s), p[0].numpy(), atol=1e-12)
    two = SwitchConfig(kind="fixed", controllers=["ddpg", "oa"], shares=[0.9, 0.1])
    assert probs_numpy(np.zeros(0), switch_spec(two)).tolist() == pytest.approx([0.9, 0, 0.1])
    rng = np.random.default_rng(0)
    drawn = [choose(probs_numpy(np.zeros(0), s), "fixed", rng) for _ in range(4000)]
    assert np.bincount(drawn, minlength=3) / 4000 == pytest.approx([0.75, 0.2, 0.05], abs=0.03)


@pytest.mark.parametrize(
    "sets,problem",
    [
        (["switch.shares=0.5,0.5"], r"each of switch\.controllers .* summing to 1"),
        (["switch.shares=0.5,0.3,0.1"], r"summing to 1.*got \['0\.5', '0\.3', '0\.1'\]"),
        (["switch.shares=0.5,0.6,-0.1"], r"switch\.shares.*in \(0, 1\]"),
        (["switch.shares=a,b,c"], r"switch\.shares.*in \(0, 1\]"),
    ],
)
def test_fixed_shares_that_do_not_fit_are_refused_naming_the_field(sets, problem):
    with pytest.raises(ConfigError, match=problem):
        load_config(None, ["switch.kind=fixed", *sets])
    assert load_config(None, ["switch.kind=fixed", "switch.shares=0.8,0.1,0.1"]).switch.shares


@settings(max_examples=60, deadline=None)
@given(
    kind=st.sampled_from(["stick-breaking", "softmax", "uniform", "argmax"]),
    controllers=st.sampled_from(
        [("ddpg",), ("ddpg", "pid"), ("ddpg", "oa"), ("ddpg", "pid", "oa")]
    ),
    order=st.permutations(["ddpg", "pid", "oa"]),
    data=st.data(),
)
def test_every_construction_sums_to_one(kind, controllers, order, data):
    s = spec(kind, order=order, controllers=controllers)
    logits = data.draw(st.lists(st.floats(-60, 60), min_size=s.n_logits, max_size=s.n_logits))
    t = torch.tensor([logits], dtype=torch.float64).reshape(1, s.n_logits)
    lp = log_probs(t, s)
    p = lp.exp()
    assert p.sum().item() == pytest.approx(1.0, abs=1e-9)
    assert (p >= 0).all()
    present = list(s.order)
    assert torch.isfinite(lp[0, present]).all()  # log-probs stay finite even at extreme logits
    np.testing.assert_allclose(probs_numpy(np.array(logits), s), p[0].numpy(), atol=1e-9)


def test_log_probs_are_stable_and_differentiable_at_large_logits():
    a = torch.tensor([[80.0, -80.0]], requires_grad=True)
    lp = log_probs(a, spec())
    assert torch.isfinite(lp).all()
    lp[0, OA].backward()
    assert torch.isfinite(a.grad).all()
    # log xi_oa = logsig(-a1) + logsig(-a2): d/da1 = -sigmoid(a1)
    assert a.grad[0, 0].item() == pytest.approx(-1.0, abs=1e-6)


def test_choose_samples_in_proportion_and_never_picks_zero():
    rng = np.random.default_rng(0)
    p = np.array([0.6, 0.0, 0.4])
    draws = np.array([choose(p, "stick-breaking", rng) for _ in range(20000)])
    assert not (draws == PID).any()
    assert (draws == DDPG).mean() == pytest.approx(0.6, abs=0.02)
    # Unnormalised input (the actor masks absent controllers) is normalised.
    draws = np.array([choose(np.array([1.0, 3.0, 0.0]), "softmax", rng) for _ in range(8000)])
    assert (draws == PID).mean() == pytest.approx(0.75, abs=0.03)
    assert not (draws == OA).any()


def test_choose_rejects_bad_probabilities():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="shape"):
        choose(np.array([0.5, 0.5]), "softmax", rng)
    with pytest.raises(ValueError, match="finite"):
        choose(np.array([np.nan, 0.5, 0.5]), "softmax", rng)
    with pytest.raises(ValueError, match="zero"):
        choose(np.zeros(3), "softmax", rng)
    with pytest.raises(ValueError, match="unknown switch kind"):
        choose(np.ones(3), "gumbel", rng)


def test_spec_errors_name_the_problem():
    # Bad switch configs are refused by common/config (tests/test_config.py); the spec
    # itself refuses decisions and logits that do not fit it, and a kind it cannot build.
    with pytest.raises(ValueError, match="not in play"):
        spec(controllers=("ddpg", "pid")).position(np.array([0, 2]))
    with pytest.raises(ValueError, match="takes 2 logits"):
        probs(torch.zeros(1, 3), spec())
    unknown = SwitchSpec(kind="gumbel", order=(DDPG, PID, OA))
    with pytest.raises(ValueError, match="unknown switch kind 'gumbel'"):
        log_probs(torch.zeros(1, unknown.n_logits), unknown)
    with pytest.raises(ValueError, match="unknown switch kind 'gumbel'"):
        probs_numpy(np.zeros((1, unknown.n_logits)), unknown)
