"""Actor-side inference in numpy: the DDPG action and the switch probabilities.

No torch here: an actor process stays light and one observation is answered in tens of
microseconds. The maths mirrors common/nets.py exactly (same weight names, same
layouts, both read common/arch.py); tests check the two agree.
"""

from __future__ import annotations

import numpy as np

from sguide.common.arch import (
    ACTION_DIM,
    CONV_CHANNELS,
    CONV_KERNEL,
    CONV_STRIDE,
    action_squash,
    conv_out,
    critic_head_shapes,
    feature_dim,
    mlp_shapes,
    perception_shapes,
)
from sguide.common.config import Config
from sguide.common.obs import ObsLayout
from sguide.common.switch import probs_numpy, switch_spec

# With ddpg.policy_average the learner publishes the averaged perception and actor beside
# the online ones, under this prefix: actors explore with the online actor (learning is
# unchanged), the evaluator and the policy files use the average (what is deployed).
AVERAGE_PREFIX = "average."
AVERAGED_MODULES = ("perception", "actor")  # what the average covers


def policy_weight_shapes(layout: ObsLayout, cfg: Config) -> dict[str, tuple[int, ...]]:
    """Every weight the learner publishes for `cfg`, by name, with its shape."""
    shapes = acting_weight_shapes(layout, cfg)
    if cfg.ddpg.policy_average > 0:
        shapes.update(
            {
                AVERAGE_PREFIX + k: v
                for k, v in shapes.items()
                if k.split(".")[0] in AVERAGED_MODULES
            }
        )
    return shapes


def acting_weight_shapes(layout: ObsLayout, cfg: Config) -> dict[str, tuple[int, ...]]:
    """Every weight a Policy runs on (perception, actor, switch), by name, with its shape."""
    feat = feature_dim(layout)
    shapes = perception_shapes(layout)
    shapes.update(mlp_shapes("actor", feat, cfg.ddpg.hidden, ACTION_DIM))
    spec = switch_spec(cfg.switch)
    if spec.trainable and cfg.switch.arch == "critic_head":
        shapes.update(critic_head_shapes("switch", feat, cfg.ddpg.hidden, spec.n_logits))
    elif spec.trainable:
        shapes.update(mlp_shapes("switch", feat, cfg.switch.hidden, spec.n_logits))
    return shapes


def split_average(
    weights: dict[str, np.ndarray],
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(online weights, averaged ones by their online names) of published weights; the
    second is empty when the learner keeps no average."""
    online = {k: v for k, v in weights.items() if not k.startswith(AVERAGE_PREFIX)}
    averaged = {
        k.removeprefix(AVERAGE_PREFIX): v
        for k, v in weights.items()
        if k.startswith(AVERAGE_PREFIX)
    }
    return online, averaged


def acting_weights(weights: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The published weights an actor explores with: the online ones."""
    return split_average(weights)[0]


def deployed_weights(weights: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The published weights as deployed: the average in place of perception and actor
    where the learner keeps one, else the online weights."""
    online, averaged = split_average(weights)
    return online | averaged


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, out=x)


class Policy:
    """The actor's copy of the policy: `load` weights, then `act` and `switch_probs`."""

    def __init__(self, layout: ObsLayout, cfg: Config, deployed: bool = False):
        """`deployed`: run the learner's averaged actor where the weights carry one (the
        evaluator), not the online one (exploring actors)."""
        self.layout = layout
        self.spec = switch_spec(cfg.switch)
        self.critic_head = cfg.switch.arch == "critic_head"
        self.shapes = acting_weight_shapes(layout, cfg)
        self.deployed = deployed
        self.squash = action_squash(cfg.sim.v_min, cfg.sim.v_max, cfg.sim.w_max)
        self._w: dict[str, np.ndarray] | None = None
        self._last_obs: np.ndarray | None = None
        self._last_features: np.ndarray | None = None
        # Uniform switch or DDPG alone: the probabilities do not depend on the observation.
        self._fixed_probs = None if self.spec.trainable else probs_numpy(np.zeros(0), self.spec)

    # ------------------------------------------------------------------ weights

    def load(self, weights: dict[str, np.ndarray]) -> None:
        """Replace the weights; raise ValueError naming any missing, unexpected,
        misshapen or non-finite entry. Extra learner-only names are not accepted; the
        learner's averaged weights (AVERAGE_PREFIX) are used or left as `deployed` says."""
        if not isinstance(weights, dict):
            raise ValueError(
                f"Policy.load: expected a dict of arrays, got {type(weights).__name__}"
            )
        weights = deployed_weights(weights) if self.deployed else acting_weights(weights)
        missing = sorted(set(self.shapes) - set(weights))
        unexpected = sorted(set(weights) - set(self.shapes))
        if missing or unexpected:
            raise ValueError(
                f"Policy.load: missing weights {missing}, unexpected weights {unexpected}"
            )
        loaded: dict[str, np.ndarray] = {}
        for name, shape in self.shapes.items():
            arr = np.asarray(weights[name])
            if arr.shape != shape:
                raise ValueError(f"Policy.load: {name} has shape {arr.shape}, expected {shape}")
            if not np.issubdtype(arr.dtype, np.floating):
                raise ValueError(
                    f"Policy.load: {name} has dtype {arr.dtype}, expected a float type"
                )
            arr = np.ascontiguousarray(arr, dtype=np.float32)
            if not np.isfinite(arr).all():
                raise ValueError(f"Policy.load: {name} has non-finite values")
            loaded[name] = arr
        # Pre-transpose so each layer is one `x @ W^T`-free matmul at act time.
        for name in list(loaded):
            if name.endswith(".weight") and loaded[name].ndim == 2:
                loaded[name + ".T"] = np.ascontiguousarray(loaded[name].T)
            if name.startswith("perception.conv") and name.endswith(".weight"):
                w = loaded[name]
                loaded[name + ".T"] = np.ascontiguousarray(w.reshape(w.shape[0], -1).T)
        self._w = loaded
        self._last_obs = self._last_features = None

    @property
    def loaded(self) -> bool:
        return self._w is not None

    def _weights(self) -> dict[str, np.ndarray]:
        if self._w is None:
            raise RuntimeError("Policy: no weights loaded yet (call load first)")
        return self._w

    # ------------------------------------------------------------------ forward

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        x = np.asarray(obs, dtype=np.float32)
        if x.shape[-1:] != (self.layout.dim,) or x.ndim not in (1, 2):
            raise ValueError(
                f"Policy: observation must be ({self.layout.dim},) or (N, {self.layout.dim}), got {x.shape}"
            )
        return x

    def _conv(self, x: np.ndarray, i: int) -> np.ndarray:
        """One 4x4 stride-2 unpadded conv + ReLU by im2col: x [N, C, H, W] -> [N, C', H', W']."""
        w = self._weights()
        n, c, h, wd = x.shape
        ho, wo = conv_out(h), conv_out(wd)
        win = np.lib.stride_tricks.sliding_window_view(x, (CONV_KERNEL, CONV_KERNEL), axis=(2, 3))
        win = win[
            :, :, : CONV_STRIDE * ho : CONV_STRIDE, : CONV_STRIDE * wo : CONV_STRIDE
        ]  # N,C,Ho,Wo,k,k
        cols = win.transpose(0, 2, 3, 1, 4, 5).reshape(n * ho * wo, c * CONV_KERNEL * CONV_KERNEL)
        y = cols @ w[f"perception.conv{i}.weight.T"] + w[f"perception.conv{i}.bias"]
        return _relu(y).reshape(n, ho, wo, -1).transpose(0, 3, 1, 2)

    def features(self, obs: np.ndarray) -> np.ndarray:
        """Perception output [N, F] for observations [N, D]."""
        lay = self.layout
        if lay.kind == "laser":
            return obs
        if (
            self._last_obs is not None
            and self._last_obs.shape == obs.shape
            and np.array_equal(self._last_obs, obs)
        ):
            return self._last_features  # act() and switch_probs() on the same observation
        x = obs[:, : lay.sensor_size].reshape(-1, lay.stack, lay.height, lay.width)
        for i in range(len(CONV_CHANNELS)):
            x = self._conv(x, i)
        out = np.concatenate([x.reshape(x.shape[0], -1), obs[:, lay.sensor_size :]], axis=1)
        self._last_obs, self._last_features = obs.copy(), out
        return out

    def _mlp(self, prefix: str, f: np.ndarray) -> np.ndarray:
        w = self._weights()
        h = _relu(f @ w[f"{prefix}.fc0.weight.T"] + w[f"{prefix}.fc0.bias"])
        h = _relu(h @ w[f"{prefix}.fc1.weight.T"] + w[f"{prefix}.fc1.bias"])
        return h @ w[f"{prefix}.out.weight.T"] + w[f"{prefix}.out.bias"]

    def _switch_logits(self, f: np.ndarray) -> np.ndarray:
        """The switch network's logits [N, n_logits] (common/nets.py's, in numpy)."""
        if not self.critic_head:
            return self._mlp("switch", f)
        w = self._weights()

        def layer(x: np.ndarray, name: str) -> np.ndarray:
            return x @ w[f"switch.{name}.weight.T"] + w[f"switch.{name}.bias"]

        h = _relu(layer(f, "trunk"))
        adv = layer(_relu(layer(h, "adv0")), "adv_out")
        value = layer(_relu(layer(h, "value0")), "value_out")
        return value + adv - adv.mean(axis=1, keepdims=True)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic DDPG action (v, w): shape (2,) for one observation, (N, 2) for N."""
        x = self._check_obs(obs)
        single = x.ndim == 1
        z = self._mlp("actor", self.features(x.reshape(1, -1) if single else x))
        a = self.squash(z, np).astype(np.float32, copy=False)
        return a[0] if single else a

    def switch_probs(self, obs: np.ndarray) -> np.ndarray:
        """Switch probabilities over CONTROLLERS (ddpg, pid, oa): (3,) or (N, 3), float64."""
        x = self._check_obs(obs)
        single = x.ndim == 1
        if self._fixed_probs is not None:
            p = np.broadcast_to(self._fixed_probs, (1 if single else x.shape[0], 3)).copy()
        else:
            p = probs_numpy(
                self._switch_logits(self.features(x.reshape(1, -1) if single else x)), self.spec
            )
        return p[0] if single else p
