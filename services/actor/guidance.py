"""Turning off guidance (paper §3.2, "Turning off independent controllers").

The switch's decisions are counted over a sliding window of env steps. Once the heuristic
share (PID + OA) falls below a threshold, a heuristic action the switch picked is executed
only with a probability that falls linearly and monotonically from 1 to 0 over `span`
steps; otherwise DDPG's action is executed. After that DDPG acts alone. The `fixed`
schedule starts the same ramp at a given step; `never` keeps guidance on.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from sguide.common.config import SwitchConfig
from sguide.common.types import DDPG


class GuidanceSchedule:
    """Per-actor usage window and the execution probability of heuristic choices."""

    def __init__(self, cfg: SwitchConfig) -> None:
        self.mode = cfg.turn_off
        self.threshold = cfg.turn_off_threshold
        self.window = cfg.turn_off_window
        self.span = max(1, cfg.turn_off_span)
        self.fixed_step = cfg.turn_off_step
        self._decisions: deque[tuple[int, int]] = deque()  # (decision, steps it was held)
        self._counts = np.zeros(3, dtype=np.int64)  # env steps per controller in the window
        self._held = 0
        self.started_at: int | None = None  # env step at which the ramp began

    def record(self, decision: int, steps: int, step: int) -> None:
        """Count `steps` env steps driven under `decision`; `step` is the current env step."""
        self._decisions.append((decision, steps))
        self._counts[decision] += steps
        self._held += steps
        while self._held - self._decisions[0][1] >= self.window:
            d, s = self._decisions.popleft()
            self._counts[d] -= s
            self._held -= s
        if self.started_at is None:
            if (
                self.mode == "usage"
                and self._held >= self.window
                and self.heuristic_share() < self.threshold
            ):
                self.started_at = step
            elif self.mode == "fixed" and step >= self.fixed_step:
                self.started_at = self.fixed_step

    def usage(self) -> np.ndarray:
        """Share of the window's env steps per controller (sums to 1 once anything is counted)."""
        total = self._counts.sum()
        return self._counts / total if total else np.zeros(3)

    def heuristic_share(self) -> float:
        u = self.usage()
        return float(u.sum() - u[DDPG])

    def exec_probability(self, step: int) -> float:
        """Probability that a heuristic choice is executed at env step `step`."""
        if self.started_at is None:
            return 1.0
        return float(min(1.0, max(0.0, 1.0 - (step - self.started_at) / self.span)))

    def state(self) -> dict:
        """JSON-able state: the ramp start and the usage window."""
        return {
            "started_at": -1 if self.started_at is None else int(self.started_at),
            "window": [[int(d), int(s)] for d, s in self._decisions],
        }

    def load_state(self, state: dict) -> None:
        s = int(state.get("started_at", -1))
        self.started_at = None if s < 0 else s
        self._decisions.clear()
        self._counts[:] = 0
        self._held = 0
        for d, steps in state.get("window", []):
            self._decisions.append((int(d), int(steps)))
            self._counts[int(d)] += int(steps)
            self._held += int(steps)


class OrnsteinUhlenbeck:
    """OU exploration noise on the DDPG action, one process per action dimension."""

    def __init__(
        self, theta: float, sigma: float, scale: np.ndarray, rng: np.random.Generator
    ) -> None:
        self.theta, self.sigma, self.scale, self.rng = (
            theta,
            sigma,
            np.asarray(scale, np.float64),
            rng,
        )
        self.x = np.zeros(len(scale))

    def reset(self) -> None:
        self.x[:] = 0.0

    def __call__(self) -> np.ndarray:
        self.x += -self.theta * self.x + self.sigma * self.rng.standard_normal(len(self.x))
        return self.x * self.scale
