"""The Learner: fused == plain, checkpoint -> resume, parameter isolation, validation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from sguide.common import tensorfile
from sguide.common.config import (
    SWITCH_KINDS,
    Config,
    ConfigError,
    load_config,
    preset_overrides,
)
from sguide.common.nets import initial_policy_weights
from sguide.common.obs import ObsLayout
from sguide.common.policy import Policy, policy_weight_shapes
from sguide.common.policy_file import load_policy_file, save_policy_file
from sguide.common.switch import SwitchSpec
from sguide.common.types import SampledBatch, SwitchEpisode, TransitionBatch
from sguide.services.learner import losses
from sguide.services.learner.checkpoint import CheckpointError, load_learner, save_learner
from sguide.services.learner.fused import FusedEngine
from sguide.services.learner.learner import Learner

LASER = ObsLayout("laser", 3)


def make_batch(rng: np.random.Generator, b: int = 32, dim: int = LASER.dim) -> SampledBatch:
    """Random transitions; each discount is its own: 0.99^m for m in 1..3 rewards summed (a
    window cut short by a time-out sums fewer), 0 where done."""
    obs = rng.uniform(-0.5, 0.5, (b, dim)).astype(np.float32)
    action = np.stack([rng.uniform(0.05, 0.5, b), rng.uniform(-1, 1, b)], 1).astype(np.float32)
    reward = rng.normal(0, 1, b).astype(np.float32)
    next_obs = rng.uniform(-0.5, 0.5, (b, dim)).astype(np.float32)
    done = (rng.random(b) < 0.2).astype(np.float32)
    summed = rng.integers(1, 4, b)
    t = TransitionBatch(
        obs=obs,
        action=action,
        reward=reward,
        next_obs=next_obs,
        done=done,
        discount=(0.99**summed * (1 - done)).astype(np.float32),
        controller=rng.integers(0, 3, b).astype(np.int8),
    )
    return SampledBatch(t, np.arange(b), np.arange(b), rng.uniform(0.2, 1.0, b).astype(np.float32))


def make_episode(rng: np.random.Generator, learner: Learner, t: int = 30) -> SwitchEpisode:
    decision = rng.choice(learner.spec.order, t).astype(np.int8)
    ret = np.full(t, rng.normal(0, 3), dtype=np.float32)
    return SwitchEpisode(
        rng.uniform(-0.5, 0.5, (t, learner.layout.dim)).astype(np.float32),
        decision,
        ret,
        0.0,
        "crash",
    )


def max_state_diff(a: dict, b: dict) -> float:
    assert set(a) == set(b)
    return max(
        (a[k].double() - b[k].double()).abs().max().item() if a[k].numel() else 0.0 for k in a
    )


CONFIGS = {
    "default": {},
    "softmax": {"switch.kind": "softmax"},
    "sb2-moving-average": {
        "switch.order": ["ddpg", "oa", "pid"],
        "switch.centring": "moving-average",
    },
    "no-cv": {"switch.control_variates": False},
    "ddpg+oa-argmax": {"switch.controllers": ["ddpg", "oa"], "switch.kind": "argmax"},
    "uniform-weight-decay": {"switch.kind": "uniform", "ddpg.critic_weight_decay": 0.01},
    "td3-averaged": {
        "ddpg.twin_critic": True,
        "ddpg.target_noise": 0.2,
        "ddpg.actor_every": 2,
        "ddpg.policy_average": 0.01,
    },
}


def config(overrides: dict) -> Config:
    cfg = Config()
    for key, value in overrides.items():
        section, name = key.split(".")
        setattr(getattr(cfg, section), name, value)
    return cfg


@pytest.mark.parametrize("name", list(CONFIGS))
def test_fused_update_matches_plain(name):
    cfg = config(CONFIGS[name])
    plain, fused = Learner(LASER, cfg, 7, impl="plain"), Learner(LASER, cfg, 7, impl="fused")
    assert max_state_diff(plain.state_dict(), fused.state_dict()) == 0.0  # same init
    rng = np.random.default_rng(0)
    for i in range(12):
        batch = make_batch(rng)
        p_plain, m_plain = plain.update(batch)
        p_fused, m_fused = fused.update(batch)
        np.testing.assert_allclose(p_fused, p_plain, atol=1e-5)
        assert m_fused.keys() == m_plain.keys()
        if i % 3 == 2:
            episodes = [make_episode(rng, plain), make_episode(rng, plain, 11)]
            s_plain, s_fused = plain.update_switch(episodes), fused.update_switch(episodes)
            assert s_plain.keys() == s_fused.keys()
            for k in s_plain:
                assert s_fused[k] == pytest.approx(s_plain[k], rel=1e-4, abs=1e-5), k
    assert max_state_diff(plain.state_dict(), fused.state_dict()) < 1e-5
    assert plain.step == fused.step == 12


def test_fused_engine_fallback_adam_matches_plain(monkeypatch):
    """Without torch's fused CPU Adam kernel the engine runs Adam op by op: same result."""
    import sguide.services.learner.fused as fused_module

    monkeypatch.setattr(fused_module, "_HAS_FUSED_ADAM", False)
    cfg = config({"ddpg.critic_weight_decay": 0.01})
    plain, fused = Learner(LASER, cfg, 3, impl="plain"), Learner(LASER, cfg, 3, impl="fused")
    rng = np.random.default_rng(13)
    for _ in range(5):
        batch, episode = make_batch(rng), make_episode(rng, plain)
        plain.update(batch), fused.update(batch)
        plain.update_switch([episode]), fused.update_switch([episode])
    assert max_state_diff(plain.state_dict(), fused.state_dict()) < 1e-5


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_checkpoint_resume_gives_the_same_next_update(tmp_path, impl):
    cfg = Config()
    rng = np.random.default_rng(1)
    a = Learner(LASER, cfg, 0, impl=impl)
    for _ in range(4):
        a.update(make_batch(rng))
        a.update_switch([make_episode(rng, a)])
    path = save_learner(tmp_path / "learner.safetensors", a, cfg, {"impl": impl})
    b = Learner(LASER, cfg, 123, impl=impl)  # different init, overwritten by the checkpoint
    meta = load_learner(path, b)
    assert meta["impl"] == impl and meta["step"] == "4"
    assert b.step == 4 and b.switch_step == 4
    batch, episode = make_batch(rng), make_episode(rng, a)
    pa, ma = a.update(batch)
    pb, mb = b.update(batch)
    assert np.array_equal(pa, pb) and ma == mb
    assert a.update_switch([episode]) == b.update_switch([episode])
    assert max_state_diff(a.state_dict(), b.state_dict()) == 0.0


def test_checkpoint_moves_between_engines():
    cfg = Config()
    rng = np.random.default_rng(2)
    plain = Learner(LASER, cfg, 0, impl="plain")
    for _ in range(3):
        plain.update(make_batch(rng))
        plain.update_switch([make_episode(rng, plain)])
    fused = Learner(LASER, cfg, 5, impl="fused")
    fused.load_state_dict(plain.state_dict())
    batch = make_batch(rng)
    np.testing.assert_allclose(fused.update(batch)[0], plain.update(batch)[0], atol=1e-5)
    assert max_state_diff(plain.state_dict(), fused.state_dict()) < 1e-5


def paper_config() -> Config:
    """The paper's DDPG (one critic, no target noise, no delay, no average)."""
    return load_config(None, preset_overrides("paper"))


def test_priorities_are_abs_td_at_the_executed_action_plus_eps():
    cfg = paper_config()
    learner = Learner(LASER, cfg, 0, impl="plain")
    batch = make_batch(np.random.default_rng(3))
    t = batch.transitions
    n = learner.nets
    expected = losses.ddpg_critic_loss(
        n.critic, learner.target_critic, learner.target_actor, torch.from_numpy(t.obs), torch.from_numpy(t.action),
        torch.from_numpy(t.reward), torch.from_numpy(t.next_obs), torch.from_numpy(t.discount),
    )  # fmt: skip
    priorities, metrics = learner.update(batch)
    assert priorities.shape == (32,) and priorities.dtype == np.float32
    np.testing.assert_allclose(
        priorities, expected.td_error.abs().numpy() + cfg.replay.eps, rtol=1e-6
    )
    assert {"critic_loss", "actor_loss", "q_mean", "td_abs_mean"} <= metrics.keys()


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_critic_step_uses_the_batch_action_not_the_policy(impl):
    cfg = Config()
    rng = np.random.default_rng(4)
    batch = make_batch(rng)
    a, b = Learner(LASER, cfg, 0, impl=impl), Learner(LASER, cfg, 0, impl=impl)
    with torch.no_grad():
        b.nets.actor.out.bias.add_(1.0)
    # A different online policy does not change the TD errors (the target nets and the
    # batch's executed action make them) ...
    assert np.array_equal(a.update(batch)[0], b.update(batch)[0])
    # ... a different executed action does.
    moved = batch._replace(
        transitions=batch.transitions._replace(action=batch.transitions.action[::-1].copy())
    )
    c = Learner(LASER, cfg, 0, impl=impl)
    assert not np.allclose(c.update(moved)[0], Learner(LASER, cfg, 0, impl=impl).update(batch)[0])


def ddpg_state(learner: Learner) -> dict:
    return {
        k: v
        for k, v in learner.state_dict().items()
        if k.split(".")[0] in ("actor", "critic", "target_actor", "target_critic")
    }


def switch_state(learner: Learner) -> dict:
    return {
        k: v
        for k, v in learner.state_dict().items()
        if k.split(".")[0] in ("switch", "baseline", "centring")
    }


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_each_update_touches_only_its_own_parameters(impl):
    learner = Learner(LASER, Config(), 0, impl=impl)
    rng = np.random.default_rng(5)
    before_ddpg, before_switch = ddpg_state(learner), switch_state(learner)
    learner.update_switch([make_episode(rng, learner)])
    assert max_state_diff(before_ddpg, ddpg_state(learner)) == 0.0
    assert max_state_diff(before_switch, switch_state(learner)) > 0.0
    before_switch = switch_state(learner)
    learner.update(make_batch(rng))
    assert max_state_diff(before_switch, switch_state(learner)) == 0.0
    after = ddpg_state(learner)
    for k in (
        "actor.fc0.weight",
        "critic.fc0.weight",
        "target_actor.out.bias",
        "target_critic.out.bias",
    ):
        assert not torch.equal(before_ddpg[k], after[k]), k


def test_soft_target_update_is_tau_lerp():
    cfg = Config()
    learner = Learner(LASER, cfg, 0)
    target0 = learner.target_critic.fc0.weight.detach().clone()
    learner.update(make_batch(np.random.default_rng(6)))
    online = learner.nets.critic.fc0.weight.detach()
    torch.testing.assert_close(
        learner.target_critic.fc0.weight, target0 + cfg.ddpg.tau * (online - target0)
    )


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_moving_average_centring(impl):
    cfg = Config()
    cfg.switch.centring = "moving-average"
    learner = Learner(LASER, cfg, 0, impl=impl)
    ep = make_episode(np.random.default_rng(7), learner)
    with torch.no_grad():
        b = learner.nets.baseline(torch.from_numpy(ep.obs))
    learner.update_switch([ep])
    expected = (1 - cfg.switch.centring_decay) * (torch.from_numpy(ep.ret) - b).mean()
    assert learner.centring.item() == pytest.approx(expected.item(), rel=1e-5)


@pytest.mark.parametrize(
    "overrides", [{"switch.kind": "uniform"}, {"switch.controllers": ["ddpg"]}]
)
def test_update_switch_is_a_no_op_without_a_switch_network(overrides):
    learner = Learner(LASER, config(overrides), 0)
    before = learner.state_dict()
    assert learner.update_switch([make_episode(np.random.default_rng(8), learner)]) == {}
    assert max_state_diff(before, learner.state_dict()) == 0.0 and learner.switch_step == 0


def test_update_switch_ignores_empty_and_rejects_bad_episodes():
    learner = Learner(LASER, config({"switch.controllers": ["ddpg", "pid"]}), 0)
    empty = SwitchEpisode(
        np.zeros((0, LASER.dim), np.float32),
        np.zeros(0, np.int8),
        np.zeros(0, np.float32),
        0.0,
        "crash",
    )
    assert learner.update_switch([empty]) == {} and learner.update_switch([]) == {}
    rng = np.random.default_rng(9)
    ep = make_episode(rng, learner)
    with pytest.raises(ValueError, match="not in play.*oa"):
        learner.update_switch([ep._replace(decision=np.full(len(ep.decision), 2, np.int8))])
    with pytest.raises(ValueError, match="episode 0 obs"):
        learner.update_switch([ep._replace(obs=ep.obs[:, :10])])
    with pytest.raises(ValueError, match="finite"):
        learner.update_switch([ep._replace(ret=np.full(len(ep.ret), np.inf, np.float32))])


def test_update_rejects_a_malformed_batch():
    learner = Learner(LASER, Config(), 0)
    batch = make_batch(np.random.default_rng(10))
    with pytest.raises(ValueError, match=r"obs has shape \(32, 10\)"):
        learner.update(
            batch._replace(
                transitions=batch.transitions._replace(obs=batch.transitions.obs[:, :10])
            )
        )
    with pytest.raises(ValueError, match="weights"):
        learner.update(batch._replace(weights=batch.weights[:5]))


def test_policy_weights_are_float32_copies_with_the_policy_names():
    cfg = Config()
    learner = Learner(LASER, cfg, 0)
    w = learner.policy_weights()
    assert {k: v.shape for k, v in w.items()} == policy_weight_shapes(LASER, cfg)
    assert all(v.dtype == np.float32 for v in w.values())
    w["actor.fc0.weight"][:] = 0.0
    assert learner.nets.actor.fc0.weight.abs().sum() > 0


def test_load_state_dict_names_mismatches():
    learner = Learner(LASER, Config(), 0)
    state = learner.state_dict()
    del state["optim.critic.step"]
    with pytest.raises(ValueError, match="missing.*optim.critic.step"):
        learner.load_state_dict(state)
    state = learner.state_dict()
    state["critic.out.bias"] = torch.zeros(3)
    with pytest.raises(ValueError, match="critic.out.bias has shape"):
        learner.load_state_dict(state)
    other = Learner(LASER, config({"switch.kind": "uniform"}), 0)
    with pytest.raises(ValueError, match="unexpected.*switch.fc0.weight"):
        other.load_state_dict(learner.state_dict())


def test_impl_choice():
    assert Learner(LASER, Config(), 0).impl == "fused"
    assert Learner(ObsLayout("depth", 3), Config(), 0).impl == "plain"
    with pytest.raises(ConfigError, match="laser worlds only"):
        Learner(ObsLayout("depth", 3), Config(), 0, impl="fused")
    with pytest.raises(ConfigError, match="ddpg.impl"):
        Learner(LASER, Config(), 0, impl="jit")


def test_fused_engine_refuses_a_switch_kind_it_has_no_gradient_for():
    # A construction added to common/switch.py but not to the fused engine's backward pass
    # must fail loudly at construction, not train with another kind's gradient.
    learner = Learner(LASER, Config(), 0, impl="plain")
    learner.spec = SwitchSpec(kind="sparsemax", order=learner.spec.order)
    with pytest.raises(ValueError, match="no switch gradient for switch.kind = 'sparsemax'"):
        FusedEngine(learner)
    # Every kind the config accepts trains, or has nothing to train (uniform, fixed).
    for kind in SWITCH_KINDS:
        cfg = Config()
        cfg.switch.kind = kind
        cfg.switch.shares = [0.5, 0.25, 0.25] if kind == "fixed" else []
        assert Learner(LASER, cfg, 0, impl="fused").impl == "fused"


@pytest.mark.parametrize(
    "layout,overrides",
    [(LASER, {}), (LASER, {"switch.kind": "uniform"}), (ObsLayout("depth", 3), {})],
)
def test_initial_policy_weights_equal_the_learners_at_step_0(layout, overrides):
    cfg = config(overrides)
    for seed in (0, 7):
        built = initial_policy_weights(layout, cfg, seed)
        published = Learner(layout, cfg, seed).policy_weights()
        assert built.keys() == published.keys()
        assert all(np.array_equal(built[k], published[k]) for k in built)
    other = initial_policy_weights(layout, cfg, 1)
    assert not np.array_equal(other["actor.fc0.weight"], built["actor.fc0.weight"])


def test_depth_learner_trains_the_shared_perception_with_the_critic():
    layout = ObsLayout("depth", 3)
    learner = Learner(layout, Config(), 0)
    rng = np.random.default_rng(11)
    conv0 = learner.nets.perception.conv0.weight.detach().clone()
    target0 = learner.target_perception.conv0.weight.detach().clone()
    batch = make_batch(rng, b=4, dim=layout.dim)
    priorities, _ = learner.update(batch)
    assert priorities.shape == (4,)
    assert not torch.equal(conv0, learner.nets.perception.conv0.weight)
    assert not torch.equal(target0, learner.target_perception.conv0.weight)
    assert learner.update_switch([make_episode(rng, learner, 3)])
    assert "perception.conv0.weight" in learner.policy_weights()


def test_critic_learns_terminal_rewards():
    """Terminal transitions with r = obs[0]: Q(x, a) should regress to it."""
    learner = Learner(LASER, Config(), 0)
    rng = np.random.default_rng(12)
    first = []
    for i in range(300):
        batch = make_batch(rng)
        t = batch.transitions
        t = t._replace(reward=2 * t.obs[:, 0], done=np.ones(32, np.float32))
        _, m = learner.update(batch._replace(transitions=t, weights=np.ones(32, np.float32)))
        if i < 10:
            first.append(m["critic_loss"])
        last = m["critic_loss"]
    assert last < 0.2 * np.mean(first)


def test_checkpoint_file_errors_name_the_file(tmp_path):
    learner = Learner(LASER, Config(), 0)
    with pytest.raises(CheckpointError, match="missing.safetensors"):
        load_learner(tmp_path / "missing.safetensors", learner)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(CheckpointError, match="bad.safetensors"):
        load_learner(bad, learner)
    # A checkpoint of another network (no switch head) is refused, the learner untouched.
    other_cfg = Config()
    other_cfg.switch.kind = "uniform"
    path = save_learner(tmp_path / "other.safetensors", Learner(LASER, other_cfg, 1), other_cfg, {})
    before = learner.state_dict()
    with pytest.raises(CheckpointError, match="other.safetensors.*missing"):
        load_learner(path, learner)
    assert max_state_diff(before, learner.state_dict()) == 0.0


def test_a_checkpoint_of_other_observations_is_refused_naming_the_field(tmp_path):
    # A laser scale changes no tensor's shape: only the saved config tells a resume that
    # its networks and replay were trained on other inputs.
    linear = Config()
    linear.sim.laser_scale = "linear"
    path = save_learner(tmp_path / "ck.safetensors", Learner(LASER, linear, 1), linear, {})
    learner = Learner(LASER, Config(), 0)
    before = learner.state_dict()
    with pytest.raises(
        CheckpointError,
        match=r'sim.laser_scale was "linear", now "log".*--set sim.laser_scale=linear',
    ):
        load_learner(path, learner, Config())
    assert max_state_diff(before, learner.state_dict()) == 0.0
    load_learner(path, learner, linear)  # the same observations: restored
    assert max_state_diff(Learner(LASER, linear, 1).state_dict(), learner.state_dict()) == 0.0
    # A checkpoint from before the field was saved on the linear scale.
    arrays, meta = tensorfile.load(path, "learner")
    sections = json.loads(meta["config"])
    del sections["sim"]["laser_scale"]
    old = tmp_path / "old.safetensors"
    tensorfile.save(old, "learner", arrays, {**meta, "config": json.dumps(sections)})
    load_learner(old, learner, linear)
    with pytest.raises(CheckpointError, match="laser_scale"):
        load_learner(old, learner, Config())


# ----------------------------------------------------------------------------- TD3 and averaging

TD3 = CONFIGS["td3-averaged"]


def test_twin_critic_target_is_the_smaller_target_value():
    torch.manual_seed(0)
    learner = Learner(LASER, config({"ddpg.twin_critic": True}), 0, impl="plain")
    n, rng = learner.nets, np.random.default_rng(0)
    with torch.no_grad():  # make the two target critics disagree, in both directions
        learner.target_critic2.out.bias.fill_(0.3)
        learner.target_critic.out.weight.mul_(300.0)
    t = make_batch(rng).transitions
    x, a, r = _t(t.obs), _t(t.action), _t(t.reward)
    x2, d = _t(t.next_obs), _t(t.discount)
    c = losses.ddpg_critic_loss(
        n.critic, learner.target_critic, learner.target_actor, x, a, r, x2, d,
        twin=(n.critic2, learner.target_critic2),
    )  # fmt: skip
    with torch.no_grad():
        a2 = learner.target_actor(x2)
        q1, q2 = learner.target_critic(x2, a2), learner.target_critic2(x2, a2)
    assert (q1 < q2).any() and (q2 < q1).any()
    torch.testing.assert_close(c.target, r + d * torch.minimum(q1, q2))
    single = losses.ddpg_critic_loss(
        n.critic, learner.target_critic, learner.target_actor, x, a, r, x2, d
    )
    assert c.loss > single.loss or not torch.equal(c.target, single.target)


def _t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))


def test_target_noise_is_clipped_and_the_noisy_action_stays_in_bounds():
    cfg = config({"ddpg.target_noise": 0.9, "ddpg.target_noise_clip": 0.5})
    learner = Learner(LASER, cfg, 0)
    noise = learner._target_noise(4096)
    s = cfg.sim
    half = torch.tensor([(s.v_max - s.v_min) / 2, s.w_max])
    assert (noise.abs() <= 0.5 * half + 1e-6).all()
    assert (noise.abs() >= 0.5 * half - 1e-6).float().mean() > 0.3  # std 0.9: clipping bites
    low, high = learner.action_bounds()
    a = losses.target_action(learner.target_actor, torch.zeros(4096, LASER.dim), noise, (low, high))
    assert (a >= low).all() and (a <= high).all()
    assert learner._target_noise(8).shape == (8, 2)
    assert Learner(LASER, paper_config(), 0)._target_noise(8) is None


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_actor_every_delays_the_actor_and_the_targets(impl):
    learner = Learner(LASER, config({"ddpg.actor_every": 2}), 0, impl=impl)
    rng = np.random.default_rng(3)
    learner.update(make_batch(rng))  # step 0: critic, actor and targets
    before = ddpg_state(learner)
    learner.update(make_batch(rng))  # step 1: the critic only
    after = ddpg_state(learner)
    assert not torch.equal(before["critic.fc0.weight"], after["critic.fc0.weight"])
    for k in ("actor.fc0.weight", "target_actor.out.bias", "target_critic.fc0.weight"):
        assert torch.equal(before[k], after[k]), k
    learner.update(make_batch(rng))  # step 2: all again
    assert not torch.equal(after["actor.fc0.weight"], ddpg_state(learner)["actor.fc0.weight"])


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_deployed_policy_is_the_polyak_average_of_the_actor(impl, tmp_path):
    rate = 0.25
    learner = Learner(LASER, config({"ddpg.policy_average": rate}), 0, impl=impl)
    start = learner.policy_weights()
    assert np.array_equal(start["actor.fc0.weight"], learner.nets.actor.fc0.weight.detach().numpy())
    learner.update(make_batch(np.random.default_rng(4)))
    online = learner.nets.actor.fc0.weight.detach().numpy()
    published = learner.policy_weights()["average.actor.fc0.weight"]
    np.testing.assert_allclose(
        published,
        start["actor.fc0.weight"] + rate * (online - start["actor.fc0.weight"]),
        atol=1e-6,
    )
    assert not np.array_equal(published, online)
    for p in learner.average["actor"].parameters():  # no autograd history kept (it leaked)
        assert p.grad_fn is None and not p.requires_grad
    published = learner.policy_weights()
    assert set(published) == set(policy_weight_shapes(LASER, learner.cfg))
    np.testing.assert_array_equal(published["actor.fc0.weight"], online)  # actors explore with it
    acting, deployed = Policy(LASER, learner.cfg), Policy(LASER, learner.cfg, deployed=True)
    acting.load(published), deployed.load(published)
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (16, LASER.dim)).astype(np.float32)
    with torch.no_grad():
        np.testing.assert_allclose(
            acting.act(x), learner.nets.actor(torch.from_numpy(x)), atol=1e-5
        )
    assert not np.allclose(deployed.act(x), acting.act(x), atol=1e-5)
    path = tmp_path / "policy.safetensors"  # a policy file holds the deployed policy
    save_policy_file(path, published, learner.cfg)
    from_file, _ = load_policy_file(path)
    np.testing.assert_array_equal(from_file.act(x), deployed.act(x))


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_td3_averaged_checkpoint_resumes_exactly(tmp_path, impl):
    cfg = config(TD3)
    rng = np.random.default_rng(8)
    a = Learner(LASER, cfg, 0, impl=impl)
    for _ in range(3):
        a.update(make_batch(rng))
    path = save_learner(tmp_path / "learner.safetensors", a, cfg, {"impl": impl})
    b = Learner(LASER, cfg, 99, impl=impl)
    load_learner(path, b)
    batch = make_batch(rng)
    pa, ma = a.update(batch)
    pb, mb = b.update(batch)  # same noise draw, same delay phase, same average
    # (step 3 has no actor step: its actor_loss is the last one logged, not checkpointed)
    assert np.array_equal(pa, pb) and ma.keys() == mb.keys()
    assert all(ma[k] == mb[k] for k in ma if k != "actor_loss")
    assert max_state_diff(a.state_dict(), b.state_dict()) == 0.0
    assert {"critic2.fc0.weight", "average.actor.fc0.weight", "learner.noise_rng"} <= set(
        a.state_dict()
    )


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_td3_critic_step_touches_both_critics_and_not_the_actor(impl):
    learner = Learner(
        LASER, config({"ddpg.twin_critic": True, "ddpg.actor_every": 2}), 0, impl=impl
    )
    rng = np.random.default_rng(9)
    learner.update(make_batch(rng))
    before = {k: v.clone() for k, v in learner.state_dict().items()}
    learner.update(make_batch(rng))  # a critic-only step
    after = learner.state_dict()
    for k in ("critic.fc0.weight", "critic2.fc0.weight", "critic2.out.bias"):
        assert not torch.equal(before[k], after[k]), k
    for k in ("actor.fc0.weight", "target_critic2.fc0.weight", "switch.fc0.weight"):
        assert torch.equal(before[k], after[k]), k


@pytest.mark.parametrize("impl", ["fused", "plain"])
def test_each_transition_bootstraps_with_its_own_discount(impl):
    """The target's discount is the transition's (gamma^m for the m rewards it sums, 0 where
    terminal), not one gamma^n of the learner's config: learners of n_step 3 and 1 make the
    same updates on the same batches; the same batches with other discounts (a window cut
    short by a time-out has a larger one) make others."""
    states = {}
    for name, n, shorter in [("n3", 3, False), ("n1", 1, False), ("cut", 3, True)]:
        learner = Learner(LASER, config({"ddpg.n_step": n, "ddpg.impl": impl}), 0)
        rng = np.random.default_rng(5)
        for _ in range(5):
            batch = make_batch(rng)
            if shorter:  # every live transition summed one reward fewer
                t = batch.transitions
                batch = batch._replace(transitions=t._replace(discount=t.discount / 0.99))
            learner.update(batch)
        states[name] = {k: v.clone() for k, v in learner.state_dict().items()}
    assert max_state_diff(states["n3"], states["n1"]) == 0.0
    assert max_state_diff(states["n3"], states["cut"]) > 1e-6  # n3 and n1: exactly equal
