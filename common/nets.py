"""Actor, critic, switch, baseline and perception networks (torch).

All heads read *features* of the flat observation (common/obs.py), produced by a
perception front:

- laser worlds: the identity (features = the 124-vector);
- depth worlds: a 3-layer CNN (4x4 kernels, stack -> 8 -> 16 -> 32 channels, stride 2,
  ReLU) over the stacked frames, flattened and concatenated with (v, w, gx, gy).

The perception front is shared by the heads, as in the paper ("the policy network and the
critic network share the same input representation"): the critic's TD loss trains it;
the actor, switch and baseline read its features without back-propagating into it.

Parameter names (`state_dict` keys) are the weight names actors receive, e.g.
`actor.fc0.weight`. Initialisation follows DDPG (Lillicrap et al.): hidden layers
uniform(+-1/sqrt(fan_in)), final layers uniform(+-3e-3) (3e-4 behind the CNN).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from sguide.common.arch import (
    ACTION_DIM,
    CONV_CHANNELS,
    CONV_KERNEL,
    CONV_STRIDE,
    FINAL_INIT,
    FINAL_INIT_PIXELS,
    action_squash,
    feature_dim,
)
from sguide.common.config import Config
from sguide.common.obs import ObsLayout
from sguide.common.policy import AVERAGE_PREFIX, AVERAGED_MODULES
from sguide.common.switch import SwitchSpec, switch_spec


class LaserPerception(nn.Module):
    """Identity: the heads read the flat laser observation directly."""

    def __init__(self, layout: ObsLayout):
        super().__init__()
        self.out_dim = layout.dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs


class DepthPerception(nn.Module):
    """3-layer CNN over the stacked depth frames, flattened, then (v, w, gx, gy) appended."""

    def __init__(self, layout: ObsLayout):
        super().__init__()
        self.layout = layout
        c0, c1, c2 = CONV_CHANNELS
        self.conv0 = nn.Conv2d(layout.stack, c0, CONV_KERNEL, stride=CONV_STRIDE)
        self.conv1 = nn.Conv2d(c0, c1, CONV_KERNEL, stride=CONV_STRIDE)
        self.conv2 = nn.Conv2d(c1, c2, CONV_KERNEL, stride=CONV_STRIDE)
        self.out_dim = feature_dim(layout)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lay = self.layout
        img = obs[:, : lay.sensor_size].reshape(-1, lay.stack, lay.height, lay.width)
        x = torch.relu(self.conv0(img))
        x = torch.relu(self.conv1(x))
        x = torch.relu(self.conv2(x))
        return torch.cat([x.flatten(1), obs[:, lay.sensor_size :]], dim=1)


class Actor(nn.Module):
    """mu(x): two ReLU hidden layers, then (v, w) squashed into the action bounds by
    common/arch.py's ActionSquash. Output columns are (v, w), the action layout of
    TransitionBatch."""

    def __init__(self, in_dim: int, hidden: int, v_min: float, v_max: float, w_max: float):
        super().__init__()
        self.fc0 = nn.Linear(in_dim, hidden)
        self.fc1 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, ACTION_DIM)
        # Plain tensors, not buffers: the state dict holds only the weights actors receive.
        self.squash = action_squash(v_min, v_max, w_max).to(torch.from_numpy)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.fc1(torch.relu(self.fc0(features))))
        return self.squash(self.out(h), torch)


class Critic(nn.Module):
    """Q(x, a): a hidden layer on the features, the action (v, w) appended to its output
    (common/arch.py: it enters at layer 2), a second hidden layer, then 1."""

    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.fc0 = nn.Linear(in_dim, hidden)
        self.fc1 = nn.Linear(hidden + ACTION_DIM, hidden)
        self.out = nn.Linear(hidden, 1)

    def forward(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.fc0(features))
        h = torch.relu(self.fc1(torch.cat([h, action], dim=1)))
        return self.out(h).squeeze(1)


class MLPHead(nn.Module):
    """Two ReLU hidden layers then a linear output: the switch logits or the baseline b(x)."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.fc0 = nn.Linear(in_dim, hidden)
        self.fc1 = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, out_dim)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.out(torch.relu(self.fc1(torch.relu(self.fc0(features)))))


class Baseline(MLPHead):
    """Input-dependent control variate b(x) -> [B]; its hidden layers ReLU, or sigmoid
    (switch.baseline_activation, the authors' critic.py:22-32)."""

    def __init__(self, in_dim: int, hidden: int, activation: str = "relu"):
        super().__init__(in_dim, hidden, 1)
        self.act = torch.sigmoid if activation == "sigmoid" else torch.relu

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        h = self.act(self.fc1(self.act(self.fc0(features))))
        return self.out(h).squeeze(1)


class CriticHeadSwitch(nn.Module):
    """switch.arch = critic_head, the authors' critic.py:249-268: the switch logits from the
    critic's first hidden layer (`trunk` IS critic.fc0, so REINFORCE trains it as the TD
    loss does) through a dueling pair of heads: value + advantage - mean(advantage)."""

    def __init__(self, trunk: nn.Linear, n_logits: int):
        super().__init__()
        self.trunk = trunk
        hidden = trunk.out_features
        half = max(1, hidden // 2)
        self.adv0 = nn.Linear(hidden, half)
        self.adv_out = nn.Linear(half, n_logits)
        self.value0 = nn.Linear(hidden, half)
        self.value_out = nn.Linear(half, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.trunk(features))
        adv = self.adv_out(torch.relu(self.adv0(h)))
        value = self.value_out(torch.relu(self.value0(h)))
        return value + adv - adv.mean(dim=1, keepdim=True)


@dataclass
class Nets:
    """Everything the learner trains. `switch`/`baseline` are None when nothing is learned
    (uniform switch, or DDPG the only controller); `baseline` also when control variates are off."""

    perception: nn.Module
    actor: Actor
    critic: Critic
    switch: MLPHead | CriticHeadSwitch | None
    baseline: Baseline | None
    spec: SwitchSpec
    critic2: Critic | None = None  # TD3's second critic (ddpg.twin_critic)

    def to(self, device: torch.device) -> Nets:
        """Every net moved to `device` in place (the actor's squash constants too: they are
        plain tensors, which nn.Module.to leaves where they are); returns self."""
        for module in (
            self.perception, self.actor, self.critic, self.switch, self.baseline, self.critic2
        ):  # fmt: skip
            if module is not None:
                module.to(device)
        self.actor.squash = self.actor.squash.to(lambda t: t.to(device))
        return self


def make_perception(layout: ObsLayout) -> nn.Module:
    if layout.kind == "laser":
        return LaserPerception(layout)
    if layout.kind == "depth":
        return DepthPerception(layout)
    raise ValueError(f"ObsLayout.kind must be laser or depth, got {layout.kind!r}")


def ddpg_init_(
    module: nn.Module, final: nn.Module, final_scale: float, generator: torch.Generator
) -> None:
    """DDPG init in place: fan-in uniform for every layer except `final` (+-final_scale)."""
    with torch.no_grad():
        for sub in module.modules():
            if not isinstance(sub, (nn.Linear, nn.Conv2d)):
                continue
            if sub is final:
                bound = final_scale
            else:
                bound = 1.0 / math.sqrt(sub.weight[0].numel())
            sub.weight.uniform_(-bound, bound, generator=generator)
            sub.bias.uniform_(-bound, bound, generator=generator)


def build_nets(layout: ObsLayout, cfg: Config, generator: torch.Generator) -> Nets:
    """All networks for `layout` and `cfg`, initialised from `generator`."""
    spec = switch_spec(cfg.switch)
    perception = make_perception(layout)
    final_scale = FINAL_INIT if layout.kind == "laser" else FINAL_INIT_PIXELS
    ddpg_init_(perception, final=None, final_scale=final_scale, generator=generator)
    feat = perception.out_dim
    s = cfg.sim
    actor = Actor(feat, cfg.ddpg.hidden, s.v_min, s.v_max, s.w_max)
    critic = Critic(feat, cfg.ddpg.hidden)
    ddpg_init_(actor, actor.out, final_scale, generator)
    ddpg_init_(critic, critic.out, final_scale, generator)
    switch = baseline = None
    sw = cfg.switch
    if spec.trainable and sw.arch == "critic_head":
        switch = CriticHeadSwitch(critic.fc0, spec.n_logits)
        for head, final in ((switch.adv0, switch.adv_out), (switch.value0, switch.value_out)):
            ddpg_init_(nn.Sequential(head, final), final, final_scale, generator)
    elif spec.trainable:
        switch = MLPHead(feat, sw.hidden, spec.n_logits)
        ddpg_init_(switch, switch.out, final_scale, generator)
    if spec.trainable and sw.control_variates:
        baseline = Baseline(feat, sw.baseline_hidden or sw.hidden, sw.baseline_activation)
        ddpg_init_(baseline, baseline.out, final_scale, generator)
    critic2 = None
    if cfg.ddpg.twin_critic:  # drawn last, so the other nets are as without it
        critic2 = Critic(feat, cfg.ddpg.hidden)
        ddpg_init_(critic2, critic2.out, final_scale, generator)
    return Nets(perception, actor, critic, switch, baseline, spec, critic2)


def seeded_nets(layout: ObsLayout, cfg: Config, seed: int) -> Nets:
    """All networks initialised from `seed`: the learner's at step 0."""
    return build_nets(layout, cfg, torch.Generator().manual_seed(int(seed)))


POLICY_MODULES = ("perception", "actor", "switch")  # what actors run


def policy_weights(nets: Nets) -> dict[str, np.ndarray]:
    """What actors need (perception, actor, switch) by state-dict name, float32 copies."""
    out = {}
    for prefix in POLICY_MODULES:
        module = getattr(nets, prefix)
        if module is not None:
            for k, p in module.named_parameters():
                out[f"{prefix}.{k}"] = weight_array(p)
    return out


def weight_array(p: torch.Tensor) -> np.ndarray:
    """A float32 numpy copy of a parameter, wherever it lives (CPU or GPU)."""
    return p.detach().cpu().numpy().astype(np.float32, copy=True)


def initial_policy_weights(layout: ObsLayout, cfg: Config, seed: int) -> dict[str, np.ndarray]:
    """The policy weights a Learner built with `seed` publishes at step 0, without its
    targets and optimisers (with ddpg.policy_average, the average is the start itself)."""
    out = policy_weights(seeded_nets(layout, cfg, seed))
    if cfg.ddpg.policy_average > 0:
        out.update(
            {
                AVERAGE_PREFIX + k: v.copy()
                for k, v in out.items()
                if k.split(".")[0] in AVERAGED_MODULES
            }
        )
    return out
