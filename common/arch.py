"""The network architecture, in one place, without torch.

Read by the torch networks (common/nets.py), the actor's numpy inference
(common/policy.py) and the learner's fused engine (services/learner/fused.py), so the
three cannot drift apart. Hidden widths are config fields (`ddpg.hidden`,
`switch.hidden`); what is fixed is here:

- every head (actor, switch, baseline) is an MLP of `MLP_LAYERS`: two ReLU hidden layers
  then a linear output;
- the critic is the same three layers, with the action (v, w) appended to the input of
  its second layer: fc1 reads [h0 (hidden), action (ACTION_DIM)], in that column order;
- the depth perception is three unpadded `CONV_KERNEL`x`CONV_KERNEL` stride-`CONV_STRIDE`
  ReLU convolutions of `CONV_CHANNELS`, flattened, then (v, w, gx, gy) appended;
- the actor's output is squashed by `ActionSquash`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any, Generic, TypeVar

import numpy as np

from sguide.common.obs import N_STATE, ObsLayout

ACTION_DIM = 2  # (v, w), the action layout of TransitionBatch
MLP_LAYERS = ("fc0", "fc1", "out")
CONV_CHANNELS = (8, 16, 32)
CONV_KERNEL = 4
CONV_STRIDE = 2
# DDPG final-layer init bounds (Lillicrap et al.): +-3e-3, +-3e-4 behind the CNN.
FINAL_INIT = 3e-3
FINAL_INIT_PIXELS = 3e-4


def critic_state_columns(hidden: int) -> slice:
    """Columns of critic.fc1.weight that multiply the first hidden layer's output."""
    return slice(0, hidden)


def critic_action_columns(hidden: int) -> slice:
    """Columns of critic.fc1.weight that multiply the action (it enters at layer 2)."""
    return slice(hidden, hidden + ACTION_DIM)


def conv_out(n: int) -> int:
    """Size along one axis after one unpadded convolution."""
    return (n - CONV_KERNEL) // CONV_STRIDE + 1


def conv_out_hw(height: int, width: int) -> tuple[int, int]:
    """Spatial size after the convolutions; ValueError if the image is too small."""
    h, w = height, width
    for _ in CONV_CHANNELS:
        h, w = conv_out(h), conv_out(w)
    if h < 1 or w < 1:
        raise ValueError(f"depth image {height}x{width} too small for the CNN: ends at {h}x{w}")
    return h, w


def feature_dim(layout: ObsLayout) -> int:
    """Size of the perception output for `layout` (the heads' input)."""
    if layout.kind == "laser":
        return layout.dim
    if layout.kind != "depth":
        raise ValueError(f"ObsLayout.kind must be laser or depth, got {layout.kind!r}")
    h, w = conv_out_hw(layout.height, layout.width)
    return CONV_CHANNELS[-1] * h * w + N_STATE


def perception_shapes(layout: ObsLayout) -> dict[str, tuple[int, ...]]:
    """Weights of the perception front by state-dict name (none for laser worlds)."""
    feature_dim(layout)  # raises on an unknown kind or a too small image
    shapes: dict[str, tuple[int, ...]] = {}
    if layout.kind == "depth":
        c_in = layout.stack
        for i, c_out in enumerate(CONV_CHANNELS):
            shapes[f"perception.conv{i}.weight"] = (c_out, c_in, CONV_KERNEL, CONV_KERNEL)
            shapes[f"perception.conv{i}.bias"] = (c_out,)
            c_in = c_out
    return shapes


def mlp_shapes(prefix: str, in_dim: int, hidden: int, out_dim: int) -> dict[str, tuple[int, ...]]:
    """Weights of one MLP head by state-dict name, e.g. `actor.fc0.weight`."""
    sizes = [(hidden, in_dim), (hidden, hidden), (out_dim, hidden)]
    shapes: dict[str, tuple[int, ...]] = {}
    for layer, (n_out, n_in) in zip(MLP_LAYERS, sizes, strict=True):
        shapes[f"{prefix}.{layer}.weight"] = (n_out, n_in)
        shapes[f"{prefix}.{layer}.bias"] = (n_out,)
    return shapes


# switch.arch = critic_head (the authors' critic.py:249-268): the critic's first layer as
# the switch's trunk (its own name here: the switch's optimiser keeps its own moments of it),
# then an advantage and a value head of critic_hidden // 2 units each; logits = value +
# advantage - mean(advantage).
CRITIC_HEAD_LAYERS = ("trunk", "adv0", "adv_out", "value0", "value_out")


def critic_head_shapes(
    prefix: str, in_dim: int, critic_hidden: int, n_logits: int
) -> dict[str, tuple[int, ...]]:
    """Weights of the critic-head switch by state-dict name, e.g. `switch.trunk.weight`."""
    half = max(1, critic_hidden // 2)
    sizes = [
        (critic_hidden, in_dim),
        (half, critic_hidden),
        (n_logits, half),
        (half, critic_hidden),
        (1, half),
    ]
    shapes: dict[str, tuple[int, ...]] = {}
    for layer, (n_out, n_in) in zip(CRITIC_HEAD_LAYERS, sizes, strict=True):
        shapes[f"{prefix}.{layer}.weight"] = (n_out, n_in)
        shapes[f"{prefix}.{layer}.bias"] = (n_out,)
    return shapes


A = TypeVar("A")  # numpy arrays or torch tensors


@dataclass(frozen=True)
class ActionSquash(Generic[A]):
    """The actor's output squashing, per action column (v, w), with t = tanh(slope * z):

        v = v_min + (v_max - v_min) sigmoid(z0) = v_min + half (1 + t0),   slope0 = 1/2
        w = w_max tanh(z1) = w_max t1,                                       slope1 = 1
        d a / d z = gain (1 - t^2),  gain = scale * slope

    (sigmoid written as a tanh: no exp overflow for very negative z0). Two evaluation orders
    of the same formula, each kept bit for bit as the code had it before the restructure, so
    that a run repeats the runs recorded in RESULTS.md: the actor's numpy inference computes
    ``base + scale * (one + t)`` (base = [v_min, 0], one = [1, 0]); torch (the nets, the fused
    engine) computes ``offset + scale * t`` (offset = [v_min + half, 0]) and the backward as
    ``((t^2 - 1) * grad) * -gain``. Each method takes the array module `xp` (numpy or torch)
    and an optional `out` buffer (the fused engine's preallocated ones).
    """

    slope: A
    scale: A
    base: A
    one: A
    offset: A
    neg_gain: A

    def to(self, convert: Callable[[np.ndarray], Any]) -> ActionSquash:
        """The same squash with each field converted (e.g. by torch.from_numpy)."""
        return ActionSquash(*(convert(getattr(self, f.name)) for f in fields(self)))

    def inner(self, z: A, xp: Any, out: A | None = None) -> A:
        """t = tanh(slope * z), what `outer` and `backward` read."""
        return xp.tanh(xp.multiply(z, self.slope, out=out), out=out)

    def outer(self, t: A, xp: Any, out: A | None = None) -> A:
        """The action from t."""
        if xp is np:
            return xp.add(
                xp.multiply(xp.add(t, self.one, out=out), self.scale, out=out), self.base, out=out
            )
        return xp.addcmul(self.offset, t, self.scale, out=out)

    def __call__(self, z: A, xp: Any) -> A:
        """Actions [N, 2] for pre-squash outputs z [N, 2]."""
        return self.outer(self.inner(z, xp), xp)

    def backward(self, t: A, grad: A, xp: Any, out: A | None = None) -> A:
        """d loss / d z from d loss / d action `grad`, at t = inner(z)."""
        t2 = xp.subtract(xp.multiply(t, t, out=out), 1.0, out=out)
        return xp.multiply(xp.multiply(t2, grad, out=out), self.neg_gain, out=out)


def action_squash(v_min: float, v_max: float, w_max: float) -> ActionSquash[np.ndarray]:
    """The squash onto [v_min, v_max] x [-w_max, w_max], float32 numpy fields."""
    half_range = 0.5 * (v_max - v_min)
    slope = np.array([0.5, 1.0], np.float32)
    scale = np.array([half_range, w_max], np.float32)
    return ActionSquash(
        slope=slope,
        scale=scale,
        base=np.array([v_min, 0.0], np.float32),
        one=np.array([1.0, 0.0], np.float32),
        offset=np.array([v_min + half_range, 0.0], np.float32),
        neg_gain=-(slope * scale),
    )
