"""The stochastic switch's constructions (paper Eq. 5-6) and its sampler.

A construction maps the switch network's logits to probabilities over the controllers
in play. Probabilities are always returned over the three `CONTROLLERS` indices of
common/types.py (0 ddpg, 1 pid, 2 oa), zero for the ones not in play.

- stick-breaking: eta = sigmoid(logits) (K-1 of them), xi_k = eta_k * prod_{i<k}(1 - eta_i),
  the last controller in the order gets prod_i (1 - eta_i). The order is configurable
  (default ddpg, pid, oa; the paper's StickBreaking2 is ddpg, oa, pid).
- softmax: K logits.
- uniform: fixed 1/K, no logits.
- fixed: the configured shares (switch.shares), no logits: an experiment's control.
- argmax: the stick-breaking probabilities, but the actor executes the most likely
  controller; it is trained exactly like stick-breaking.

The torch functions (`log_probs`, `probs`) import torch lazily so that the actor-side
numpy Policy can use this module without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from sguide.common.config import SWITCH_KINDS, SwitchConfig
from sguide.common.types import CONTROLLER_INDEX, CONTROLLERS, DDPG

if TYPE_CHECKING:
    import torch

KINDS = SWITCH_KINDS
STICK_BREAKING_KINDS = ("stick-breaking", "argmax")  # argmax acts differently, trains the same


@dataclass(frozen=True)
class SwitchSpec:
    """Which construction, over which controllers, in which order."""

    kind: str
    order: tuple[int, ...]  # CONTROLLERS indices in play, in construction order
    shares: tuple[float, ...] = ()  # kind fixed: the probability of each, in `order`

    @property
    def n_controllers(self) -> int:
        return len(self.order)

    @property
    def n_logits(self) -> int:
        """Outputs of the switch network; 0 means there is nothing to learn."""
        k = len(self.order)
        if k == 1 or self.kind in ("uniform", "fixed"):
            return 0
        if self.kind == "softmax":
            return k
        return k - 1  # stick-breaking, argmax

    @property
    def trainable(self) -> bool:
        return self.n_logits > 0

    def position(self, decisions: np.ndarray) -> np.ndarray:
        """Position in `order` of each CONTROLLERS index in `decisions`; error if not in play."""
        lookup = np.full(len(CONTROLLERS), -1, dtype=np.int64)
        lookup[list(self.order)] = np.arange(len(self.order))
        d = np.asarray(decisions, dtype=np.int64)
        if d.size and (d.min() < 0 or d.max() >= len(CONTROLLERS)):
            raise ValueError(
                f"switch decisions must be CONTROLLERS indices 0..2, got {d.min()}..{d.max()}"
            )
        pos = lookup[d]
        if (pos < 0).any():
            bad = sorted({CONTROLLERS[i] for i in d[pos < 0]})
            raise ValueError(
                f"switch decisions name controllers not in play: {bad} (in play: {self.names})"
            )
        return pos

    @property
    def names(self) -> list[str]:
        return [CONTROLLERS[i] for i in self.order]


def switch_spec(cfg: SwitchConfig) -> SwitchSpec:
    """The spec for a SwitchConfig that common/config validated: `order` filtered to
    `controllers`."""
    order = tuple(CONTROLLER_INDEX[n] for n in cfg.order if n in cfg.controllers)
    shares = ()
    if cfg.kind == "fixed":
        given = dict(zip(cfg.controllers, map(float, cfg.shares), strict=True))
        shares = tuple(given[CONTROLLERS[i]] for i in order)
    return SwitchSpec(kind=cfg.kind, order=order, shares=shares)


def _check_logits(n: int, spec: SwitchSpec) -> None:
    if n != spec.n_logits:
        raise ValueError(
            f"{spec.kind} switch over {spec.names} takes {spec.n_logits} logits, got {n}"
        )


def _check_stick_breaking(spec: SwitchSpec) -> None:
    """The last branch of each construction: refuse a kind it does not know."""
    if spec.kind not in STICK_BREAKING_KINDS:
        raise ValueError(f"unknown switch kind {spec.kind!r} (known: {', '.join(KINDS)})")


# ----------------------------------------------------------------------------- torch


def log_probs(logits: torch.Tensor, spec: SwitchSpec) -> torch.Tensor:
    """Log-probabilities [B, 3] over CONTROLLERS (-inf for controllers not in play).

    `logits` is [B, spec.n_logits]. Differentiable; stick-breaking uses logsigmoid so
    that log(eta) and log(1 - eta) stay finite for large logits.
    """
    import torch
    import torch.nn.functional as F

    _check_logits(logits.shape[-1], spec)
    batch = logits.shape[:-1]
    k = spec.n_controllers
    if k == 1:
        inner = logits.new_zeros(*batch, 1)
    elif spec.kind == "uniform":
        inner = logits.new_full((*batch, k), -float(np.log(k)))
    elif spec.kind == "fixed":
        inner = logits.new_tensor(np.log(spec.shares)).expand(*batch, k)
    elif spec.kind == "softmax":
        inner = F.log_softmax(logits, dim=-1)
    else:
        _check_stick_breaking(spec)
        log_eta = F.logsigmoid(logits)
        log_rest = torch.cumsum(F.logsigmoid(-logits), dim=-1)  # log prod_{i<=k}(1 - eta_i)
        before = torch.cat([logits.new_zeros(*batch, 1), log_rest[..., :-1]], dim=-1)
        inner = torch.cat([log_eta + before, log_rest[..., -1:]], dim=-1)
    out = logits.new_full((*batch, len(CONTROLLERS)), -float("inf"))
    return out.index_copy(
        -1, torch.tensor(spec.order, dtype=torch.long, device=logits.device), inner
    )


def probs(logits: torch.Tensor, spec: SwitchSpec) -> torch.Tensor:
    """Probabilities [B, 3] over CONTROLLERS; differentiable."""
    return log_probs(logits, spec).exp()


# ----------------------------------------------------------------------------- numpy


def _log_sigmoid(x: np.ndarray) -> np.ndarray:
    return -np.logaddexp(0.0, -x)


def probs_numpy(logits: np.ndarray, spec: SwitchSpec) -> np.ndarray:
    """numpy twin of `probs`: logits [..., n_logits] -> probabilities [..., 3] (float64)."""
    x = np.asarray(logits, dtype=np.float64)
    _check_logits(x.shape[-1], spec)
    batch = x.shape[:-1]
    k = spec.n_controllers
    if k == 1:
        inner = np.ones((*batch, 1))
    elif spec.kind == "uniform":
        inner = np.full((*batch, k), 1.0 / k)
    elif spec.kind == "fixed":
        inner = np.broadcast_to(np.asarray(spec.shares, dtype=np.float64), (*batch, k))
    elif spec.kind == "softmax":
        z = np.exp(x - x.max(axis=-1, keepdims=True))
        inner = z / z.sum(axis=-1, keepdims=True)
    else:
        _check_stick_breaking(spec)
        log_rest = np.cumsum(_log_sigmoid(-x), axis=-1)
        before = np.concatenate([np.zeros((*batch, 1)), log_rest[..., :-1]], axis=-1)
        inner = np.exp(np.concatenate([_log_sigmoid(x) + before, log_rest[..., -1:]], axis=-1))
    out = np.zeros((*batch, len(CONTROLLERS)))
    out[..., list(spec.order)] = inner
    return out


def choose(probs: np.ndarray, kind: str, rng: np.random.Generator) -> int:
    """Sample a CONTROLLERS index from `probs` (3,), or take the most likely for `argmax`.

    Entries need not be normalised (the actor may zero some); they must be finite, >= 0,
    and not all zero. A zero-probability controller is never returned.
    """
    p = np.asarray(probs, dtype=np.float64)
    if p.shape != (len(CONTROLLERS),):
        raise ValueError(f"choose: probs must have shape (3,), got {p.shape}")
    if not np.isfinite(p).all() or (p < 0).any():
        raise ValueError(f"choose: probs must be finite and >= 0, got {p}")
    total = float(p.sum())
    if total <= 0.0:
        raise ValueError("choose: all probabilities are zero")
    if kind == "argmax":
        return int(np.argmax(p))  # ties go to the lower index, i.e. towards DDPG
    if kind not in KINDS:
        raise ValueError(f"choose: unknown switch kind {kind!r} (known: {', '.join(KINDS)})")
    u = rng.random() * total
    acc = 0.0
    last = DDPG
    for i in range(len(CONTROLLERS)):
        if p[i] > 0.0:
            acc += p[i]
            last = i
            if u < acc:
                return i
    return last  # u landed on the rounding gap at the top: the last controller in play
