"""The Learner: DDPG on the switch-executed actions, REINFORCE for the switch, baselines.

One `update` = a critic step on the TD loss (importance-weighted), then an actor step on
-Q(x, mu(x)) with the just-updated critic, then soft target updates (tau) of perception,
actor and critic. `update_switch` = one REINFORCE step of the switch with the two
control variates of Eq. 9 and one regression step of b(x) and b^c.

Two engines compute the same maths:
- `plain`: straightforward eager PyTorch (autograd, torch.optim.Adam, losses.py);
- `fused`: hand-written forward/backward and Adam over flat parameter buffers
  (services/learner/fused.py), laser worlds only; several times faster on one core.
`impl="auto"` picks fused for laser worlds on the CPU. Both read and write the same modules
and expose the same `state_dict`, so a checkpoint of one resumes in the other.

Device (learner.device, `resolve_device`): the nets, targets, optimiser state and each
batch live there; the fused engine is CPU-only (its flat buffers and the one-core speed it
exists for), so on cuda the plain engine runs. What the Learner hands out is CPU data on
either device: priorities and policy weights as numpy, `state_dict` as CPU tensors (so a
checkpoint written on one device loads on the other).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from sguide.common.config import (
    Config,
    ConfigError,
    DDPGConfig,
    LearnerServiceConfig,
    check_value,
    plain_engine_only,
    validate,
)
from sguide.common.nets import Nets, policy_weights, seeded_nets, weight_array
from sguide.common.obs import ObsLayout
from sguide.common.policy import AVERAGE_PREFIX
from sguide.common.switch import log_probs as switch_log_probs
from sguide.common.switch import switch_spec
from sguide.common.types import SampledBatch, SwitchEpisode
from sguide.services.learner import losses
from sguide.services.learner.engine import ADAM_BETAS, ADAM_EPS, Engine, switch_metrics
from sguide.services.learner.fused import FusedEngine

# Below this batch size `auto` keeps the fused one-core CPU engine even where a GPU is seen:
# at the paper's batch of 32 a GPU's per-update launch and copy overhead dominates (issue 13:
# "at batch 32 the fused CPU engine stays the default"). Not measured here (no GPU lent):
# scripts/gpu-check.sh measures both sides.
AUTO_CUDA_MIN_BATCH = 256


def resolve_device(name: str, source: str = "config", batch_size: int = 0) -> torch.device:
    """The torch device learner.device names (auto: cuda if torch sees a GPU and the batch
    has at least AUTO_CUDA_MIN_BATCH rows, else cpu). ConfigError naming learner.device for
    a bad name or a GPU torch cannot use, so a learner asked for cuda on a machine without
    one stops at start."""
    check_value(LearnerServiceConfig, "learner", "device", name, source)
    if name == "auto":
        big = batch_size >= AUTO_CUDA_MIN_BATCH
        name = "cuda" if big and torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type != "cuda":
        return device
    if not torch.cuda.is_available():
        why = "torch was built without CUDA" if torch.version.cuda is None else "no GPU visible"
        raise ConfigError(
            f"{source}: learner.device = {name}: CUDA is not available "
            f"(torch {torch.__version__}: {why}); use cpu or auto"
        )
    count = torch.cuda.device_count()
    index = torch.cuda.current_device() if device.index is None else device.index
    if index >= count:
        raise ConfigError(
            f"{source}: learner.device = {name}: torch sees {count} CUDA device(s), "
            f"cuda:0 to cuda:{count - 1}"
        )
    return torch.device("cuda", index)


class Learner:
    """Owns every network, target, optimiser state and counter of the learning core."""

    def __init__(
        self,
        layout: ObsLayout,
        cfg: Config,
        seed: int,
        impl: str | None = None,
        device: str | None = None,
    ):
        """`impl` and `device` override ddpg.impl and learner.device."""
        validate(cfg, "Learner config")  # also for configs built in Python, not loaded
        self.device = resolve_device(
            device or cfg.learner.device,
            "Learner(device=...)" if device else "Learner config",
            cfg.ddpg.batch_size,
        )
        on_cpu = self.device.type == "cpu"
        impl = impl or cfg.ddpg.impl
        check_value(DDPGConfig, "ddpg", "impl", impl, "Learner(impl=...)")
        plain_only = plain_engine_only(cfg)
        if impl == "auto":
            impl = "fused" if layout.kind == "laser" and on_cpu and not plain_only else "plain"
        if impl == "fused" and plain_only:
            raise ConfigError(
                f"ddpg.impl = fused has no update for {', '.join(plain_only)}; use plain or auto"
            )
        if impl == "fused" and layout.kind != "laser":
            raise ConfigError("ddpg.impl = fused supports laser worlds only; use plain or auto")
        if impl == "fused" and not on_cpu:
            raise ConfigError(
                f"ddpg.impl = fused runs on the CPU only, learner.device is {self.device}; "
                "use plain or auto"
            )
        self.layout, self.cfg, self.impl = layout, cfg, impl
        self.spec = switch_spec(cfg.switch)
        # Drawn on the CPU from the seed, then moved: the same start on every device.
        self.nets: Nets = seeded_nets(layout, cfg, seed).to(self.device)
        self.target_perception = _frozen_copy(self.nets.perception)
        self.target_actor = _frozen_copy(self.nets.actor)
        self.target_critic = _frozen_copy(self.nets.critic)
        self.target_critic2 = (
            _frozen_copy(self.nets.critic2) if self.nets.critic2 is not None else None
        )
        # The deployed policy: a Polyak average of perception + actor (ddpg.policy_average).
        self.average: dict[str, nn.Module] = {}
        if cfg.ddpg.policy_average > 0:
            self.average = {
                "perception": _frozen_copy(self.nets.perception),
                "actor": _frozen_copy(self.nets.actor),
            }
        # TD3's target smoothing noise: its own stream, so turning it on changes nothing else
        # (a CPU generator on every device: the same noise on each).
        self.noise_rng = torch.Generator().manual_seed(int(seed) + _NOISE_SEED_OFFSET)
        s, dev = cfg.sim, self.device  # the action bounds, and each action's half-range
        self._action_low = torch.tensor([s.v_min, -s.w_max], dtype=torch.float32, device=dev)
        self._action_high = torch.tensor([s.v_max, s.w_max], dtype=torch.float32, device=dev)
        self._noise_unit = torch.tensor([(s.v_max - s.v_min) / 2, s.w_max], dtype=torch.float32)
        # b^c, the centring control variate (a learned scalar or a moving average).
        self.centring = nn.Parameter(
            torch.zeros((), device=dev), requires_grad=self._learned_centring
        )
        self.step = 0  # DDPG updates done
        self.switch_step = 0  # switch updates done
        if impl == "fused":
            self._engine: Engine = FusedEngine(self)
        else:
            self._engine = PlainEngine(self)
        # (average, online) parameter lists for the Polyak update (the fused engine re-points
        # the parameters' data, not the Parameter objects, so these stay valid).
        self._average_pairs = (
            [p for m in self.average.values() for p in m.parameters()],
            [*self.nets.perception.parameters(), *self.nets.actor.parameters()],
        )

    # ------------------------------------------------------------------ groups

    @property
    def _learned_centring(self) -> bool:
        return (
            self.cfg.switch.control_variates
            and self.cfg.switch.centring == "learned"
            and self.spec.trainable
        )

    def param_groups(self) -> dict[str, list[tuple[str, nn.Parameter]]]:
        """Trained parameters by optimiser group, with their state-dict names."""
        n = self.nets

        def named(prefix: str, module: nn.Module | None) -> list[tuple[str, nn.Parameter]]:
            return (
                []
                if module is None
                else [(f"{prefix}.{k}", p) for k, p in module.named_parameters()]
            )

        groups = {
            "critic": named("perception", n.perception)
            + named("critic", n.critic)
            + named("critic2", n.critic2),
            "actor": named("actor", n.actor),
        }
        if n.switch is not None:
            groups["switch"] = named("switch", n.switch)
        if n.baseline is not None or self._learned_centring:
            groups["baseline"] = named("baseline", n.baseline) + (
                [("centring", self.centring)] if self._learned_centring else []
            )
        return groups

    def learning_rates(self) -> dict[str, float]:
        c = self.cfg
        return {
            "critic": c.ddpg.lr_critic,
            "actor": c.ddpg.lr_actor,
            "switch": c.switch.lr,
            "baseline": c.switch.lr_baseline,
        }

    def target_pairs(self) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
        """(name, target, online) for every soft-updated tensor."""
        out = []
        for name, target, online in (
            ("perception", self.target_perception, self.nets.perception),
            ("actor", self.target_actor, self.nets.actor),
            ("critic", self.target_critic, self.nets.critic),
            ("critic2", self.target_critic2, self.nets.critic2),
        ):
            if target is None:
                continue
            for (k, tp), (_, p) in zip(
                target.named_parameters(), online.named_parameters(), strict=True
            ):
                out.append((f"target_{name}.{k}", tp, p))
        return out

    # ------------------------------------------------------------------ updates

    def update(
        self, batch: SampledBatch, beta: float | None = None
    ) -> tuple[np.ndarray, dict[str, float]]:
        """One DDPG update on a sampled batch; returns (new priorities |td| + eps, metrics).
        `beta` is unused: the batch's importance weights already include it."""
        t = batch.transitions
        b = t.size
        d = self.layout.dim
        _check_shape("obs", t.obs, (b, d))
        _check_shape("next_obs", t.next_obs, (b, d))
        _check_shape("action", t.action, (b, 2))
        for name in ("reward", "discount"):
            _check_shape(name, getattr(t, name), (b,))
        _check_shape("weights", batch.weights, (b,))
        update_actor = self.step % self.cfg.ddpg.actor_every == 0
        td, metrics = self._engine.ddpg_update(
            self._tensor(t.obs),
            self._tensor(t.action),
            self._tensor(t.reward),
            self._tensor(t.next_obs),
            self._tensor(t.discount),
            self._tensor(batch.weights),
            target_noise=self._target_noise(b),
            update_actor=update_actor,
        )
        if update_actor and self.average:
            average, online = self._average_pairs
            with torch.no_grad():  # else autograd chains every update onto the average
                torch._foreach_lerp_(average, online, self.cfg.ddpg.policy_average)
        self.step += 1
        priorities = np.abs(td.cpu().numpy()) + np.float32(self.cfg.replay.eps)
        return priorities.astype(np.float32, copy=False), metrics

    def _target_noise(self, b: int) -> torch.Tensor | None:
        """TD3's clipped Gaussian noise for the target actions [b, 2], in action units."""
        d = self.cfg.ddpg
        if d.target_noise <= 0:
            return None
        z = torch.randn(b, 2, generator=self.noise_rng).mul_(d.target_noise)
        z = z.clamp_(-d.target_noise_clip, d.target_noise_clip).mul_(self._noise_unit)
        return z.to(self.device)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """A float32 batch field on the learner's device."""
        return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32)).to(self.device)

    def action_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(low, high) of (v, w): the target action with noise is clamped to them."""
        return self._action_low, self._action_high

    def update_switch(self, episodes: list[SwitchEpisode]) -> dict[str, float]:
        """One REINFORCE + baseline update on whole episodes; {} when nothing is learned
        (uniform switch, DDPG alone) or the episodes hold no decisions."""
        if not self.spec.trainable:
            return {}
        obs, decision, ret = [], [], []
        for i, ep in enumerate(episodes):
            t = int(np.asarray(ep.decision).shape[0])
            _check_shape(f"episode {i} obs", ep.obs, (t, self.layout.dim))
            _check_shape(f"episode {i} ret", ep.ret, (t,))
            if t:
                self.spec.position(ep.decision)  # raises on a controller not in play
                obs.append(np.asarray(ep.obs, dtype=np.float32))
                decision.append(np.asarray(ep.decision, dtype=np.int64))
                ret.append(np.asarray(ep.ret, dtype=np.float32))
        if not obs:
            return {}
        r = np.concatenate(ret)
        if not np.isfinite(r).all():
            raise ValueError("update_switch: episode returns must be finite")
        n_episodes = len(obs)
        metrics = self._engine.switch_update(
            self._tensor(np.concatenate(obs)),
            np.concatenate(decision),
            self._tensor(r),
            n_episodes,
        )
        self.switch_step += 1
        return metrics

    # ------------------------------------------------------------------ weights and state

    def policy_weights(self) -> dict[str, np.ndarray]:
        """What the learner publishes (perception, actor, switch), float32 numpy copies;
        with ddpg.policy_average also the averaged perception and actor under
        AVERAGE_PREFIX (common/policy.py: actors explore with the online ones, the
        evaluator and policy files take the average)."""
        out = policy_weights(self.nets)
        for prefix, module in self.average.items():
            for k, p in module.named_parameters():
                out[f"{AVERAGE_PREFIX}{prefix}.{k}"] = weight_array(p)
        return out

    def state_dict(self) -> dict[str, torch.Tensor]:
        """All state: nets, targets, b^c, optimiser moments and steps, counters (CPU copies,
        whatever the learner's device)."""
        out: dict[str, torch.Tensor] = {}
        for group in self.param_groups().values():
            for name, p in group:
                out[name] = cpu_copy(p)
        for name, target, _ in self.target_pairs():
            out[name] = cpu_copy(target)
        for prefix, module in self.average.items():
            for k, p in module.named_parameters():
                out[f"{AVERAGE_PREFIX}{prefix}.{k}"] = cpu_copy(p)
        out["centring"] = cpu_copy(self.centring)
        if self.cfg.ddpg.target_noise > 0:
            out["learner.noise_rng"] = self.noise_rng.get_state()
        out.update(self._engine.optim_state())
        out["learner.step"] = torch.tensor(self.step, dtype=torch.int64)
        out["learner.switch_step"] = torch.tensor(self.switch_step, dtype=torch.int64)
        return out

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore everything `state_dict` returned (tensors on any device: they are copied
        to the learner's); ValueError names any mismatch."""
        mine = self.state_dict()
        missing, unexpected = sorted(set(mine) - set(state)), sorted(set(state) - set(mine))
        if missing or unexpected:
            raise ValueError(f"Learner.load_state_dict: missing {missing}, unexpected {unexpected}")
        for k, v in mine.items():
            if tuple(state[k].shape) != tuple(v.shape):
                raise ValueError(
                    f"Learner.load_state_dict: {k} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
                )
        with torch.no_grad():
            for group in self.param_groups().values():
                for name, p in group:
                    p.copy_(state[name])
            for name, target, _ in self.target_pairs():
                target.copy_(state[name])
            for prefix, module in self.average.items():
                for k, p in module.named_parameters():
                    p.copy_(state[f"{AVERAGE_PREFIX}{prefix}.{k}"])
            self.centring.copy_(state["centring"])
        if "learner.noise_rng" in state:
            self.noise_rng.set_state(state["learner.noise_rng"].to(torch.uint8))
        self._engine.load_optim_state(state)
        self.step = int(state["learner.step"])
        self.switch_step = int(state["learner.switch_step"])


class PlainEngine(Engine):
    """Eager PyTorch with autograd and torch.optim.Adam: the reference implementation."""

    def __init__(self, learner: Learner):
        self.learner = learner
        wd = {"critic": learner.cfg.ddpg.critic_weight_decay}
        lrs = learner.learning_rates()
        self.groups = learner.param_groups()
        self.opts = {
            g: torch.optim.Adam(
                [p for _, p in params],
                lr=lrs[g],
                betas=ADAM_BETAS,
                eps=ADAM_EPS,
                weight_decay=wd.get(g, 0.0),
            )
            for g, params in self.groups.items()
        }
        self.pairs = learner.target_pairs()
        self.actor_loss = 0.0

    def ddpg_update(
        self, obs, action, reward, next_obs, discount, weights, target_noise=None, update_actor=True
    ):
        learner = self.learner
        n, cfg = learner.nets, learner.cfg.ddpg
        features = n.perception(obs)
        with torch.no_grad():
            next_features = learner.target_perception(next_obs)
        c = losses.ddpg_critic_loss(
            n.critic,
            learner.target_critic,
            learner.target_actor,
            features,
            action,
            reward,
            next_features,
            discount,
            weights,
            twin=(n.critic2, learner.target_critic2) if n.critic2 is not None else None,
            noise=target_noise,
            bounds=learner.action_bounds() if target_noise is not None else None,
        )
        self.opts["critic"].zero_grad(set_to_none=True)
        c.loss.backward()
        self.opts["critic"].step()
        if update_actor:
            with torch.no_grad():  # features after the critic step; the actor does not train them
                features = n.perception(obs)
            a = losses.actor_loss(n.actor, n.critic, features)
            self.opts["actor"].zero_grad(set_to_none=True)
            a.loss.backward()
            self.opts["actor"].step()
            self.actor_loss = a.loss.item()  # kept for the steps without one (actor_every)
            with torch.no_grad():
                for _, target, online in self.pairs:
                    target.lerp_(online, cfg.tau)
        metrics = {
            "critic_loss": c.loss.item(),
            "actor_loss": self.actor_loss,
            "q_mean": float(c.q.mean()),
            "td_abs_mean": float(c.td_error.abs().mean()),
        }
        return c.td_error, metrics

    def switch_update(self, obs, decision, ret, n_episodes):
        learner, n, sw = self.learner, self.learner.nets, self.learner.cfg.switch
        with torch.no_grad():
            features = n.perception(obs)
        lp = switch_log_probs(n.switch(features), learner.spec)
        taken = losses.taken_log_prob(lp, torch.from_numpy(decision).to(learner.device))
        baseline = n.baseline(features) if n.baseline is not None else None
        centring = None
        if sw.control_variates:
            centring = learner.centring if sw.centring == "learned" else learner.centring.detach()
        s = losses.reinforce_loss(taken, ret, n_episodes, baseline, centring)
        for g in ("switch", "baseline"):
            if g in self.opts:
                self.opts[g].zero_grad(set_to_none=True)
        (s.policy_loss + s.baseline_loss).backward()
        for g in ("switch", "baseline"):
            if g in self.opts:
                self.opts[g].step()
        if sw.control_variates and sw.centring == "moving-average":
            with torch.no_grad():
                fitted = ret - (baseline.detach() if baseline is not None else 0.0)
                learner.centring.mul_(sw.centring_decay).add_(
                    fitted.mean(), alpha=1.0 - sw.centring_decay
                )
        return switch_metrics(
            lp.detach(), s.policy_loss, s.baseline_loss, s.advantage, ret, learner.centring
        )

    def optim_state(self):
        out: dict[str, torch.Tensor] = {}
        for g, params in self.groups.items():
            opt, step = self.opts[g], 0
            for name, p in params:
                st = opt.state.get(p, {})
                for moment in ("exp_avg", "exp_avg_sq"):
                    out[f"optim.{name}.{moment}"] = (
                        cpu_copy(st[moment]) if st else torch.zeros_like(p, device="cpu")
                    )
                step = int(st["step"]) if st else step
            out[f"optim.{g}.step"] = torch.tensor(step, dtype=torch.int64)
        return out

    def load_optim_state(self, state):
        for g, params in self.groups.items():
            opt = self.opts[g]
            step = int(state[f"optim.{g}.step"])
            for name, p in params:
                if step == 0:
                    opt.state.pop(p, None)
                    continue
                opt.state[p] = {
                    "step": torch.tensor(float(step)),
                    "exp_avg": _like(state[f"optim.{name}.exp_avg"], p),
                    "exp_avg_sq": _like(state[f"optim.{name}.exp_avg_sq"], p),
                }


_NOISE_SEED_OFFSET = 7919  # the target noise's generator is seeded seed + this


def _frozen_copy(module: nn.Module) -> nn.Module:
    return copy.deepcopy(module).requires_grad_(False)


def _check_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    got = np.shape(array)
    if tuple(got) != shape:
        raise ValueError(f"Learner: batch {name} has shape {tuple(got)}, expected {shape}")


def cpu_copy(t: torch.Tensor) -> torch.Tensor:
    """A detached CPU copy of `t`, wherever it lives: what the Learner hands out."""
    return t.detach().to("cpu", copy=True)


def _like(saved: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """A copy of `saved` with the dtype and on the device of parameter `p`."""
    return saved.to(device=p.device, dtype=p.dtype, copy=True)
