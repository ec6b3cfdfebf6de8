"""The heuristic controllers of the paper, as pure functions.

PID (Eq. 2): a = K_p · [x_local, y_local], clipped to the action bounds: the goal's forward
offset drives v, its lateral offset drives ω.

OA (Eq. 3): over the central `beam_fraction` of the beams, d_o is the nearest range; when
d_o < β the robot turns away from the side the obstacle is on with
|ω| = ω_max·|d_o − β|/β, else ω = 0. OA proposes only ω: its v is the DDPG policy's v
(controllers.oa_speed = last_executed: the v executed on the step before, as the authors'
code). controllers.oa_omega = authors_code is their StageWorld.py:414-428 instead:
ω = ±ω_max·(β − d/β), d = d_o − oa_range_offset, clipped to ±ω_max.
"""

from __future__ import annotations

import numpy as np

from sguide.common.config import ControllerConfig, SimConfig
from sguide.common.obs import ObsLayout


def clip_action(action: np.ndarray, sim: SimConfig) -> np.ndarray:
    """(v, ω) clipped to [v_min, v_max] × [−ω_max, ω_max]."""
    return np.array(
        [
            min(max(float(action[0]), sim.v_min), sim.v_max),
            min(max(float(action[1]), -sim.w_max), sim.w_max),
        ],
        dtype=np.float32,
    )


def pid_action(goal_local: np.ndarray, ctl: ControllerConfig, sim: SimConfig) -> np.ndarray:
    """Eq. 2: a = K_p · [x_local, y_local], clipped to the action bounds."""
    return clip_action(np.array([ctl.kp[0] * goal_local[0], ctl.kp[1] * goal_local[1]]), sim)


def oa_omega(
    ranges: np.ndarray, angles: np.ndarray, ctl: ControllerConfig, sim: SimConfig
) -> float:
    """Eq. 3's ω from one scan (metres) and its beam bearings (radians, left positive)."""
    n = len(ranges)
    keep = max(1, int(round(n * ctl.oa_beam_fraction)))
    lo = (n - keep) // 2
    central = ranges[lo : lo + keep]
    i = int(np.argmin(central))
    d_o = float(central[i])
    beta = ctl.oa_beta
    if ctl.oa_omega == "authors_code":
        d_o -= ctl.oa_range_offset
    if not d_o < beta:
        return 0.0
    if ctl.oa_omega == "authors_code":
        # Their `threshold - np.amin(mid_scan) / threshold`: β − d/β, not (β − d)/β.
        magnitude = min(sim.w_max, max(-sim.w_max, sim.w_max * (beta - d_o / beta)))
    else:
        magnitude = sim.w_max * abs(d_o - beta) / beta
    # Obstacle on the left (positive bearing) → turn right (negative ω), and vice versa.
    # Dead ahead counts as left, so the choice is deterministic (their code's too: the
    # left half of the central beams turns right).
    return -magnitude if angles[lo + i] >= 0.0 else magnitude


def oa_action(
    ranges: np.ndarray, angles: np.ndarray, v_policy: float, ctl: ControllerConfig, sim: SimConfig
) -> np.ndarray:
    """Eq. 3: OA's ω with the DDPG policy's v."""
    return clip_action(np.array([v_policy, oa_omega(ranges, angles, ctl, sim)]), sim)


class Controllers:
    """The three candidate actions for one observation, in CONTROLLERS order."""

    def __init__(self, layout: ObsLayout, ctl: ControllerConfig, sim: SimConfig) -> None:
        self.layout, self.ctl, self.sim = layout, ctl, sim
        self.angles = layout.beam_angles()

    def pid(self, obs: np.ndarray, goal_local: np.ndarray | None = None) -> np.ndarray:
        """Eq. 2 towards `goal_local` (x forward, y left), by default the observation's goal
        vector."""
        goal = self.layout.goal_local(obs) if goal_local is None else goal_local
        return pid_action(goal, self.ctl, self.sim)

    def oa(self, obs: np.ndarray, v_policy: float) -> np.ndarray:
        return oa_action(self.layout.latest_ranges(obs), self.angles, v_policy, self.ctl, self.sim)

    def candidates(
        self,
        obs: np.ndarray,
        ddpg_action: np.ndarray,
        goal_local: np.ndarray | None = None,
        oa_v: float | None = None,
    ) -> np.ndarray:
        """[3, 2]: DDPG, PID (towards `goal_local` if given), OA actions (OA drives at
        `oa_v` if given, else at DDPG's v)."""
        ddpg = clip_action(ddpg_action, self.sim)
        v = float(ddpg[0]) if oa_v is None else oa_v
        return np.stack([ddpg, self.pid(obs, goal_local), self.oa(obs, v)])
