"""Eq. 1, the reward of one step, for the sim env and the real robot alike."""

from __future__ import annotations

import math

from sguide.common.config import SimConfig


def step_reward(
    cfg: SimConfig, crashed: bool, distance: float, to_go_before: float, to_go: float, w: float
) -> tuple[float, str | None]:
    """(reward, event) of one step: R_crash on a collision (even within reach of the goal),
    R_reach once `distance` (the straight line to the goal) is below reach_distance, else
    (to_go_before - to_go) x cos(w) + (1 - progress_gamma) x to_go - C, where to_go is the
    distance the reward reads (sim.progress_distance) after the step.

    With progress_gamma = 1 (the paper's) that is Eq. 1. With the learner's discount it is
    potential-based shaping (Ng et al. 1999, potential -to_go): with cos(w) = 1 the progress
    terms of a discounted return telescope to to_go_0 - gamma^T to_go_T, whatever the path,
    where the plain difference also charges (1 - gamma) x to_go on every step, paying a
    robot to stay where the distance is short (in front of the wall between it and the goal)
    rather than to take the way round."""
    if crashed:
        return cfg.crash_reward, "crash"
    if distance < cfg.reach_distance:
        return cfg.reach_reward, "reach"
    potential = (1.0 - cfg.progress_gamma) * to_go  # 0 with the paper's progress_gamma = 1
    return (to_go_before - to_go) * math.cos(w) + potential - cfg.time_penalty, None
