"""Eq. 1, the reward of one step, for the sim env and the real robot alike."""

from __future__ import annotations

import math

from sguide.common.config import SimConfig


def step_reward(
    cfg: SimConfig, crashed: bool, distance: float, progress: float, w: float
) -> tuple[float, str | None]:
    """(reward, event) of one step: R_crash on a collision (even within reach of the goal),
    R_reach once `distance` (the straight line to the goal) is below reach_distance, else
    `progress` (how much the distance the reward reads fell this step) x cos(w) - C."""
    if crashed:
        return cfg.crash_reward, "crash"
    if distance < cfg.reach_distance:
        return cfg.reach_reward, "reach"
    return progress * math.cos(w) - cfg.time_penalty, None
