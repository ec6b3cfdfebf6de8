"""Fused learner engine: the same maths as learner.PlainEngine, without autograd.

For these tiny MLPs (batch 32, 124 -> 100 -> 100) eager autograd and torch.optim cost
more than the arithmetic. Here every parameter of a group lives in one flat buffer (the
nn.Module parameters are re-pointed at views of it, so modules, policy weights and
checkpoints see the same numbers), the forward passes write into preallocated
buffers, the backward passes are written out by hand, Adam is one fused call per group,
and the soft target update is one lerp_ over the flat buffer.

The network shapes, the critic's action columns and the action squashing come from
common/arch.py, as for the torch nets and the actors' numpy Policy. Laser worlds only
(perception = identity), and only the switch kinds it has a hand-written gradient for
(`_LOG_PROB_GRADIENTS`: any other is refused at construction); tests check it against
PlainEngine.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from sguide.common.arch import (
    ACTION_DIM,
    MLP_LAYERS,
    action_squash,
    critic_action_columns,
    critic_state_columns,
)
from sguide.common.switch import log_probs as switch_log_probs
from sguide.services.learner.engine import (
    ADAM_BETAS,
    ADAM_EPS,
    Engine,
    LearnerParts,
    switch_metrics,
)
from sguide.services.learner.losses import noisy_action

_threshold_backward = torch.ops.aten.threshold_backward.grad_input  # grad * (input > 0)
_HAS_FUSED_ADAM = hasattr(torch, "_fused_adam_")


class FlatGroup:
    """One optimiser group: flat parameters, gradients and Adam moments."""

    def __init__(
        self, named: list[tuple[str, torch.nn.Parameter]], lr: float, weight_decay: float = 0.0
    ):
        self.names = [n for n, _ in named]
        total = sum(p.numel() for _, p in named)
        self.theta = torch.zeros(total)
        self.grad = torch.zeros(total)
        self.exp_avg = torch.zeros(total)
        self.exp_avg_sq = torch.zeros(total)
        self.step = torch.zeros(())  # float, as torch.optim keeps it
        self.lr, self.weight_decay = lr, weight_decay
        self.slices: dict[str, tuple[int, int, torch.Size]] = {}
        offset = 0
        for name, p in named:
            n = p.numel()
            view = self.theta[offset : offset + n].view(p.shape)
            view.copy_(p.detach())
            p.data = view  # the module now reads and writes the flat buffer
            self.slices[name] = (offset, n, p.shape)
            offset += n

    def view(self, flat: torch.Tensor, name: str) -> torch.Tensor:
        offset, n, shape = self.slices[name]
        return flat[offset : offset + n].view(shape)

    def adam_step(self) -> None:
        """torch.optim.Adam's update (L2 weight decay, no amsgrad) on the flat buffer."""
        b1, b2 = ADAM_BETAS
        if _HAS_FUSED_ADAM:
            self.step += 1
            torch._fused_adam_(
                [self.theta], [self.grad], [self.exp_avg], [self.exp_avg_sq], [], [self.step],
                lr=self.lr, beta1=b1, beta2=b2, weight_decay=self.weight_decay, eps=ADAM_EPS,
                amsgrad=False, maximize=False,
            )  # fmt: skip
            return
        self.step += 1  # torch without the fused CPU kernel: the same maths, op by op
        g = (
            self.grad
            if not self.weight_decay
            else self.grad.add(self.theta, alpha=self.weight_decay)
        )
        t = float(self.step)
        self.exp_avg.lerp_(g, 1 - b1)
        self.exp_avg_sq.mul_(b2).addcmul_(g, g, value=1 - b2)
        denom = (self.exp_avg_sq.sqrt() / (1 - b2**t) ** 0.5).add_(ADAM_EPS)
        self.theta.addcdiv_(self.exp_avg, denom, value=-self.lr / (1 - b1**t))


class _Head:
    """Views of a 2-hidden-layer MLP (fc0, fc1, out) inside a FlatGroup."""

    def __init__(self, group: FlatGroup, prefix: str, flat: torch.Tensor | None = None):
        src = group.theta if flat is None else flat
        p = {k: group.view(src, f"{prefix}.{k}") for k in _LAYERS}
        g = {k: group.view(group.grad, f"{prefix}.{k}") for k in _LAYERS}
        self.W0, self.b0, self.W1, self.b1, self.Wo, self.bo = (p[k] for k in _LAYERS)
        self.gW0, self.gb0, self.gW1, self.gb1, self.gWo, self.gbo = (g[k] for k in _LAYERS)

    def forward(
        self, x: torch.Tensor, h0: torch.Tensor, h1: torch.Tensor, out: torch.Tensor
    ) -> None:
        torch.addmm(self.b0, x, self.W0.T, out=h0).relu_()
        torch.addmm(self.b1, h0, self.W1.T, out=h1).relu_()
        torch.addmm(self.bo, h1, self.Wo.T, out=out)

    def backward(
        self,
        g_out: torch.Tensor,
        x: torch.Tensor,
        h0: torch.Tensor,
        h1: torch.Tensor,
        g0: torch.Tensor,
        g1: torch.Tensor,
    ) -> None:
        """Parameter gradients (written, not accumulated) for d loss / d out = g_out."""
        torch.mm(g_out.T, h1, out=self.gWo)
        torch.sum(g_out, 0, out=self.gbo)
        _threshold_backward(torch.mm(g_out, self.Wo, out=g1), h1, 0, grad_input=g1)
        torch.mm(g1.T, h0, out=self.gW1)
        torch.sum(g1, 0, out=self.gb1)
        _threshold_backward(torch.mm(g1, self.W1, out=g0), h0, 0, grad_input=g0)
        torch.mm(g0.T, x, out=self.gW0)
        torch.sum(g0, 0, out=self.gb0)


_LAYERS = tuple(f"{layer}.{p}" for layer in MLP_LAYERS for p in ("weight", "bias"))


class FusedEngine(Engine):
    def __init__(self, learner: LearnerParts):
        if learner.layout.kind != "laser":
            raise ValueError(
                "FusedEngine supports laser worlds only (perception must be the identity)"
            )
        kind = learner.spec.kind
        if learner.spec.trainable and kind not in _LOG_PROB_GRADIENTS:
            raise ValueError(
                f"FusedEngine has no switch gradient for switch.kind = {kind!r} (it has "
                f"{', '.join(_LOG_PROB_GRADIENTS)}); use ddpg.impl = plain"
            )
        self.learner = learner
        cfg = learner.cfg
        lrs = learner.learning_rates()
        groups = learner.param_groups()
        # One flat buffer for critic + actor (one lerp_ for all targets); it is only a
        # container: the two _SubGroup slices below carry the Adam state and step counts.
        self.ddpg = FlatGroup(groups["critic"] + groups["actor"], lr=0.0)
        self.n_critic = sum(p.numel() for _, p in groups["critic"])
        self.critic = _SubGroup(
            self.ddpg, 0, self.n_critic, lrs["critic"], cfg.ddpg.critic_weight_decay
        )
        self.actor = _SubGroup(self.ddpg, self.n_critic, self.ddpg.theta.numel(), lrs["actor"], 0.0)
        self.target = torch.zeros_like(self.ddpg.theta)
        for name, tp, _ in learner.target_pairs():
            view = self.ddpg.view(self.target, name.removeprefix("target_"))
            view.copy_(tp.detach())
            tp.data = view
        self.H = cfg.ddpg.hidden
        self.tau = float(cfg.ddpg.tau)
        s = cfg.sim
        self.squash = action_squash(s.v_min, s.v_max, s.w_max).to(torch.from_numpy)
        # Critic fc1 reads [h0, action]: its weight's column blocks, and the action's in cin.
        self.state_cols = critic_state_columns(self.H)
        self.action_cols = critic_action_columns(self.H)
        self.actor_head = _Head(self.ddpg, "actor")
        self.target_actor_head = _Head(self.ddpg, "actor", self.target)
        self._crit = _critic_views(self.ddpg, self.ddpg.theta)
        self._tcrit = _critic_views(self.ddpg, self.target)
        self._gcrit = _critic_views(self.ddpg, self.ddpg.grad)
        self._crit2 = self._tcrit2 = self._gcrit2 = None  # TD3's second critic
        if learner.nets.critic2 is not None:
            self._crit2 = _critic_views(self.ddpg, self.ddpg.theta, "critic2")
            self._tcrit2 = _critic_views(self.ddpg, self.target, "critic2")
            self._gcrit2 = _critic_views(self.ddpg, self.ddpg.grad, "critic2")
        self.action_bounds = learner.action_bounds()
        self.actor_loss = 0.0  # the last actor step's, for the steps without one
        self._buffers: dict[int, dict[str, torch.Tensor]] = {}
        self._dlogp = _LOG_PROB_GRADIENTS.get(kind)
        self.switch = self.baseline = None
        if "switch" in groups:
            self.switch = FlatGroup(groups["switch"], lrs["switch"])
            self.switch_head = _Head(self.switch, "switch")
        if "baseline" in groups:
            self.baseline = FlatGroup(groups["baseline"], lrs["baseline"])
            self.baseline_head = _Head(self.baseline, "baseline")

    # ------------------------------------------------------------------ DDPG

    def _bufs(self, b: int) -> dict[str, torch.Tensor]:
        bufs = self._buffers.get(b)
        if bufs is None:
            H, A = self.H, ACTION_DIM
            shapes = {
                "h0": (b, H), "h1": (b, H), "z": (b, A), "t": (b, A), "cin": (b, self.action_cols.stop),
                "c0": (b, H), "c1": (b, H), "q": (b, 1), "y": (b, 1), "td": (b, 1),
                "wtd": (b, 1), "gq": (b, 1), "g0": (b, H), "g1": (b, H), "ga": (b, A), "gz": (b, A),
            }  # fmt: skip
            if self._crit2 is not None:  # the second critic's activations and gradients
                for k in ("cin", "c0", "c1", "q", "td", "wtd", "gq", "g0", "g1"):
                    shapes[k + "2"] = shapes[k]
            bufs = {k: torch.empty(s) for k, s in shapes.items()}
            self._buffers[b] = bufs
        return bufs

    def _actor_forward(self, head: _Head, x: torch.Tensor, bufs: dict) -> None:
        """mu(x) into the critic's action columns of bufs['cin']; keeps the squash's
        tanh in bufs['t'] for the backward pass."""
        head.forward(x, bufs["h0"], bufs["h1"], bufs["z"])
        self.squash.inner(bufs["z"], torch, out=bufs["t"])
        self.squash.outer(bufs["t"], torch, out=bufs["cin"][:, self.action_cols])

    def _critic_forward(self, c: dict, x: torch.Tensor, bufs: dict, k: str = "") -> torch.Tensor:
        """Q into bufs['q' + k]; expects the action already in bufs['cin' + k][:, action_cols]
        (k = '2': the second critic's buffers)."""
        cin = bufs["cin" + k]
        torch.clamp(
            torch.addmm(c["b0"], x, c["W0"].T, out=bufs["c0" + k]),
            min=0.0,
            out=cin[:, self.state_cols],
        )
        torch.addmm(c["b1"], cin, c["W1"].T, out=bufs["c1" + k]).relu_()
        return torch.addmm(c["bo"], bufs["c1" + k], c["Wo"].T, out=bufs["q" + k])

    def _critic_step_grads(
        self, c: dict, gc: dict, x: torch.Tensor, y: torch.Tensor, weights, bufs, k: str = ""
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Gradients of mean w (y - Q)^2 into gc, for the forward pass in bufs[* + k];
        returns (td [B, 1], loss)."""
        b = x.shape[0]
        td = torch.sub(y, bufs["q" + k], out=bufs["td" + k])
        wtd = torch.mul(td, weights.view(b, 1), out=bufs["wtd" + k])
        loss = torch.dot(wtd.view(-1), td.view(-1)) / b
        gq = torch.mul(wtd, -2.0 / b, out=bufs["gq" + k])
        torch.mm(gq.T, bufs["c1" + k], out=gc["Wo"])
        torch.sum(gq, 0, out=gc["bo"])
        g1 = _threshold_backward(
            torch.mul(gq, c["Wo"], out=bufs["g1" + k]), bufs["c1" + k], 0, grad_input=bufs["g1" + k]
        )
        torch.mm(g1.T, bufs["cin" + k], out=gc["W1"])
        torch.sum(g1, 0, out=gc["b1"])
        g0 = _threshold_backward(
            torch.mm(g1, c["W1"][:, self.state_cols], out=bufs["g0" + k]),
            bufs["c0" + k],
            0,
            grad_input=bufs["g0" + k],
        )
        torch.mm(g0.T, x, out=gc["W0"])
        torch.sum(g0, 0, out=gc["b0"])
        return td, loss

    def ddpg_update(
        self, obs, action, reward, next_obs, discount, weights, target_noise=None, update_actor=True
    ):
        b, H = obs.shape[0], self.H
        bufs = self._bufs(b)
        c, gc, twin = self._crit, self._gcrit, self._crit2 is not None
        acols = self.action_cols
        with torch.no_grad():
            # y = r + d Q'(x', mu'(x')), d the transition's discount (TD3: noisy mu', the
            # smaller Q')
            self._actor_forward(self.target_actor_head, next_obs, bufs)
            if target_noise is not None:
                bufs["cin"][:, acols].copy_(
                    noisy_action(bufs["cin"][:, acols], target_noise, self.action_bounds)
                )
            if twin:
                bufs["cin2"][:, acols].copy_(bufs["cin"][:, acols])
            q_next = self._critic_forward(self._tcrit, next_obs, bufs)
            if twin:
                q_next2 = self._critic_forward(self._tcrit2, next_obs, bufs, "2")
                torch.min(q_next, q_next2, out=q_next)
            y = torch.addcmul(reward.view(b, 1), discount.view(b, 1), q_next, out=bufs["y"])
            # Critic step at the executed action: loss = mean w (y - Q)^2.
            bufs["cin"][:, acols].copy_(action)
            q = self._critic_forward(c, obs, bufs)
            q_mean = q.mean()
            td, critic_loss = self._critic_step_grads(c, gc, obs, y, weights, bufs)
            if twin:
                bufs["cin2"][:, acols].copy_(action)
                self._critic_forward(self._crit2, obs, bufs, "2")
                _, loss2 = self._critic_step_grads(
                    self._crit2, self._gcrit2, obs, y, weights, bufs, "2"
                )
                critic_loss = critic_loss + loss2
            self.critic.adam_step()
            td_out = td.view(-1).clone()
            if update_actor:
                # Actor step with the updated critic: loss = -mean Q(x, mu(x)).
                self._actor_forward(self.actor_head, obs, bufs)
                q_pi = self._critic_forward(c, obs, bufs)
                self.actor_loss = (-q_pi.mean()).item()
                g1 = _threshold_backward(
                    torch.mul(c["Wo"], -1.0 / b).expand(b, H), bufs["c1"], 0, grad_input=bufs["g1"]
                )
                ga = torch.mm(g1, c["W1"][:, acols], out=bufs["ga"])
                gz = self.squash.backward(bufs["t"], ga, torch, out=bufs["gz"])
                self.actor_head.backward(gz, obs, bufs["h0"], bufs["h1"], bufs["g0"], bufs["g1"])
                self.actor.adam_step()
                self.target.lerp_(self.ddpg.theta, self.tau)
        metrics = {
            "critic_loss": critic_loss.item(),
            "actor_loss": self.actor_loss,
            "q_mean": q_mean.item(),
            "td_abs_mean": td_out.abs().mean().item(),
        }
        return td_out, metrics

    # ------------------------------------------------------------------ switch

    def switch_update(self, obs, decision, ret, n_episodes):
        learner, sw, spec = self.learner, self.learner.cfg.switch, self.learner.spec
        m, Hs = obs.shape[0], learner.cfg.switch.hidden
        sh = self.switch_head
        with torch.no_grad():
            h0, h1, g0, g1 = (torch.empty(m, Hs) for _ in range(4))
            logits = torch.empty(m, spec.n_logits)
            sh.forward(obs, h0, h1, logits)
            lp = switch_log_probs(logits, spec)
            pos = torch.from_numpy(spec.position(decision))
            dlogp = self._dlogp(logits, pos)
            taken = lp.gather(1, torch.from_numpy(decision).long().unsqueeze(1)).squeeze(1)
            cv = sw.control_variates  # then the baseline net exists (Learner builds it)
            if cv:
                bh0, bh1, bg0, bg1 = (torch.empty(m, Hs) for _ in range(4))
                baseline = torch.empty(m, 1)
                self.baseline_head.forward(obs, bh0, bh1, baseline)
                baseline = baseline.view(m)
                residual = ret - learner.centring.detach() - baseline  # R - b^c - b(x)
                advantage = residual
            else:
                advantage = ret
            policy_loss = -(taken * advantage).sum() / n_episodes
            g_logits = (dlogp * advantage.unsqueeze(1)).mul_(-1.0 / n_episodes)
            sh.backward(g_logits, obs, h0, h1, g0, g1)
            self.switch.adam_step()
            baseline_loss = torch.zeros(())
            if cv:
                baseline_loss = residual.square().mean()
                g_b = residual.mul(-2.0 / m)  # d mean(e^2) / d b(x)
                self.baseline_head.backward(g_b.unsqueeze(1), obs, bh0, bh1, bg0, bg1)
                if sw.centring == "learned":  # d mean(e^2) / d b^c = sum of g_b
                    self.baseline.view(self.baseline.grad, "centring").copy_(g_b.sum())
                self.baseline.adam_step()
                if sw.centring == "moving-average":
                    learner.centring.mul_(sw.centring_decay).add_(
                        (ret - baseline).mean(), alpha=1.0 - sw.centring_decay
                    )
        return switch_metrics(lp, policy_loss, baseline_loss, advantage, ret, learner.centring)

    # ------------------------------------------------------------------ state

    def _groups(self) -> dict[str, FlatGroup | _SubGroup]:
        out: dict[str, FlatGroup | _SubGroup] = {"critic": self.critic, "actor": self.actor}
        if self.switch is not None:
            out["switch"] = self.switch
        if self.baseline is not None:
            out["baseline"] = self.baseline
        return out

    def optim_state(self):
        out: dict[str, torch.Tensor] = {}
        for g, group in self._groups().items():
            for name in group.names:
                out[f"optim.{name}.exp_avg"] = group.view(group.exp_avg, name).clone()
                out[f"optim.{name}.exp_avg_sq"] = group.view(group.exp_avg_sq, name).clone()
            out[f"optim.{g}.step"] = torch.tensor(int(group.step), dtype=torch.int64)
        return out

    def load_optim_state(self, state):
        for g, group in self._groups().items():
            for name in group.names:
                group.view(group.exp_avg, name).copy_(state[f"optim.{name}.exp_avg"])
                group.view(group.exp_avg_sq, name).copy_(state[f"optim.{name}.exp_avg_sq"])
            group.step.fill_(float(int(state[f"optim.{g}.step"])))


def _softmax_dlogp(logits: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """d log softmax(logits)[pos] / d logits = onehot(pos) - softmax(logits)."""
    cols = torch.arange(logits.shape[1]).unsqueeze(0)
    return (cols == pos.unsqueeze(1)).float() - torch.softmax(logits, dim=1)


def _stick_breaking_dlogp(logits: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """d log xi_pos / d a_k = [k == pos] - sigmoid(a_k) [k <= pos] (the last controller,
    pos = n_logits, has log xi = sum_k log(1 - eta_k))."""
    cols = torch.arange(logits.shape[1]).unsqueeze(0)
    at = (cols == pos.unsqueeze(1)).float()
    return at - torch.sigmoid(logits) * (cols <= pos.unsqueeze(1)).float()


# d log pi(s|x) / d logits for each switch construction this engine can train, by kind
# (common/switch.py); argmax trains exactly like stick-breaking. Any other kind is refused.
_LOG_PROB_GRADIENTS: dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]] = {
    "stick-breaking": _stick_breaking_dlogp,
    "argmax": _stick_breaking_dlogp,
    "softmax": _softmax_dlogp,
}


class _SubGroup(FlatGroup):
    """A contiguous slice [start, stop) of a FlatGroup with its own Adam state."""

    def __init__(self, parent: FlatGroup, start: int, stop: int, lr: float, weight_decay: float):
        self.parent, self.start = parent, start
        self.names = [n for n, (o, _, _) in parent.slices.items() if start <= o < stop]
        self.slices = {
            n: (o - start, k, s) for n, (o, k, s) in parent.slices.items() if start <= o < stop
        }
        self.theta = parent.theta[start:stop]
        self.grad = parent.grad[start:stop]
        self.exp_avg = parent.exp_avg[start:stop]
        self.exp_avg_sq = parent.exp_avg_sq[start:stop]
        self.step = torch.zeros(())
        self.lr, self.weight_decay = lr, weight_decay


def _critic_views(
    group: FlatGroup, flat: torch.Tensor, prefix: str = "critic"
) -> dict[str, torch.Tensor]:
    """W0, b0, W1, b1, Wo, bo of a critic (MLP_LAYERS) inside `flat`."""
    keys = [f"{w}{i}" for i in ("0", "1", "o") for w in ("W", "b")]
    return {k: group.view(flat, f"{prefix}.{v}") for k, v in zip(keys, _LAYERS, strict=True)}
