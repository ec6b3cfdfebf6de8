"""Typed containers passed between roles (cf. SB3 common/type_aliases.py).

Arrays are numpy on the actor/replay side; the learner turns them into tensors.
Controller indices are fixed: 0 = DDPG, 1 = PID, 2 = OA (`CONTROLLERS`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

CONTROLLERS = ("ddpg", "pid", "oa")
CONTROLLER_INDEX = {name: i for i, name in enumerate(CONTROLLERS)}
DDPG, PID, OA = 0, 1, 2


class TransitionBatch(NamedTuple):
    """N transitions (x_t, a_t, r_t, x_{t+1}); `action` is what the switch executed."""

    obs: np.ndarray  # [N, D] float32
    action: np.ndarray  # [N, 2] float32, (v, w) in m/s, rad/s
    reward: np.ndarray  # [N] float32
    next_obs: np.ndarray  # [N, D] float32
    done: np.ndarray  # [N] float32: 1 on reach/crash (terminal); 0 on time-out and mid-episode
    # [N] float32: the discount of the transition's bootstrap, gamma^m for the m rewards its
    # reward sums (m = n_step, fewer where the episode was cut short), 0 where it ended
    discount: np.ndarray
    controller: np.ndarray  # [N] int8: which controller the switch chose (CONTROLLERS index)

    # A property, not __len__: namedtuple's _replace and _make check len() against the
    # field count, so overriding __len__ breaks them (len(batch) is the 6 fields).
    @property
    def size(self) -> int:
        """The number of transitions N."""
        return int(self.reward.shape[0])

    @staticmethod
    def concat(batches: list[TransitionBatch]) -> TransitionBatch:
        """One batch of all the transitions of `batches`, in order, field by field."""
        return TransitionBatch(*(np.concatenate(parts) for parts in zip(*batches, strict=True)))


def discount_before_the_field(done: np.ndarray, bootstrap_gamma: float) -> np.ndarray:
    """The discount of a transition stored before transitions carried their own (chunk logs,
    outboxes, replay checkpoints of earlier versions): gamma^n, 0 where terminal, as the
    learner then bootstrapped every transition."""
    return (np.float32(bootstrap_gamma) * (1 - np.asarray(done, np.float32))).astype(np.float32)


class SampledBatch(NamedTuple):
    """What a replay table returns: transitions plus what priority updates need."""

    transitions: TransitionBatch
    indices: np.ndarray  # [B] int64 slot indices in the table
    keys: np.ndarray  # [B] int64 insertion ids: guard against updating a slot since overwritten
    weights: np.ndarray  # [B] float32 importance-sampling weights, max-normalised to 1


class SwitchEpisode(NamedTuple):
    """One episode's switch decisions, for REINFORCE (on-policy; not replayed)."""

    obs: np.ndarray  # [T, D] float32: observation at each decision
    decision: np.ndarray  # [T] int8: CONTROLLERS index chosen
    ret: np.ndarray  # [T] float32: the return R credited to each decision
    episode_return: float  # undiscounted sum of rewards, for logging
    event: str  # "reach" | "crash" | "timeout"
