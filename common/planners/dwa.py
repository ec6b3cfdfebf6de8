"""The local planner: a dynamic window approach (Fox, Burgard & Thrun 1997) on laser points.

Every command (v, ω) of a grid over the action bounds is rolled out as a constant arc for
`horizon` seconds. An arc is admissible when the robot's disc keeps `safety` m from every
obstacle point all along it; among those, the chosen one ends nearest the carrot (a point
ahead on the global path), facing it, far from obstacles. The robot cannot stop
(v ≥ v_min > 0 in this project), so with no admissible arc it takes the one that keeps
the most clearance: the slowest, sharpest turn away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sguide.common.config import SimConfig
from sguide.common.sim.world import ROBOT_RADIUS


@dataclass(frozen=True)
class DWAWeights:
    """How the admissible arcs are scored (lower is better): metres to the carrot, plus
    `heading` per radian of heading error at the arc's end, plus up to `obstacle` as its
    clearance falls from `comfort` m to 0."""

    heading: float = 0.3
    obstacle: float = 1.0
    comfort: float = 0.4


def rollout(
    x: float, y: float, yaw: float, v: np.ndarray, w: np.ndarray, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poses (x, y, yaw), each [K, T], of the unicycle following (v[k], w[k]) for times[t]."""
    v, w, t = v[:, None], w[:, None], times[None, :]
    heading = yaw + w * t
    turning = np.abs(w) > 1e-9
    safe_w = np.where(turning, w, 1.0)
    arc_x = x + np.where(turning, v / safe_w * (np.sin(heading) - math.sin(yaw)), 0.0)
    arc_y = y - np.where(turning, v / safe_w * (np.cos(heading) - math.cos(yaw)), 0.0)
    line_x = x + v * t * math.cos(yaw)
    line_y = y + v * t * math.sin(yaw)
    return np.where(turning, arc_x, line_x), np.where(turning, arc_y, line_y), heading


class DWA:
    """Chooses (v, ω) within the action bounds from the pose, obstacle points and a carrot."""

    def __init__(
        self,
        sim: SimConfig,
        horizon: float,
        safety: float,
        v_samples: int = 6,
        w_samples: int = 15,
        weights: DWAWeights | None = None,
    ) -> None:
        if horizon <= 0 or v_samples < 1 or w_samples < 2:
            raise ValueError(
                f"DWA needs horizon > 0, v_samples >= 1, w_samples >= 2; got "
                f"{horizon}, {v_samples}, {w_samples}"
            )
        v, w = np.meshgrid(
            np.linspace(sim.v_min, sim.v_max, v_samples),
            np.linspace(-sim.w_max, sim.w_max, w_samples),
        )
        self.v, self.w = v.ravel(), w.ravel()
        steps = max(1, round(horizon / (sim.control_dt / 2)))
        self.times = np.linspace(horizon / steps, horizon, steps)
        self.safety = safety
        self.weights = weights or DWAWeights()
        self.reach = sim.v_max * horizon + ROBOT_RADIUS + self.weights.comfort

    def clearances(self, xs: np.ndarray, ys: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Per arc, the least gap (m) between the robot's disc and any point along it."""
        if len(points) == 0:
            return np.full(xs.shape[0], np.inf)
        dx = xs[..., None] - points[:, 0]
        dy = ys[..., None] - points[:, 1]
        return np.sqrt((dx * dx + dy * dy).min(axis=(1, 2))) - ROBOT_RADIUS

    def command(
        self, pose: tuple[float, float, float], points: np.ndarray, carrot: np.ndarray
    ) -> np.ndarray:
        """(v, ω) for this control step. `points` [N, 2] are obstacle points, world frame."""
        x, y, yaw = pose
        if len(points):
            near = np.hypot(points[:, 0] - x, points[:, 1] - y) < self.reach
            points = points[near]
        xs, ys, headings = rollout(x, y, yaw, self.v, self.w, self.times)
        clear = self.clearances(xs, ys, points)
        admissible = clear > self.safety
        if not admissible.any():
            best = int(np.argmax(clear - 1e-3 * self.v))  # ties: the slowest
            return np.array([self.v[best], self.w[best]], dtype=np.float32)
        to_carrot = np.hypot(xs - carrot[0], ys - carrot[1])
        nearest = to_carrot.argmin(axis=1)  # the arc's pose closest to the carrot
        rows = np.arange(len(self.v))
        end_x, end_y = xs[rows, nearest], ys[rows, nearest]
        bearing = np.arctan2(carrot[1] - end_y, carrot[0] - end_x)
        heading_error = np.abs(np.angle(np.exp(1j * (bearing - headings[rows, nearest]))))
        close = to_carrot[rows, nearest] < 0.05
        heading_error = np.where(close, 0.0, heading_error)
        wt = self.weights
        crowding = np.clip(1.0 - clear / wt.comfort, 0.0, 1.0)
        score = to_carrot[rows, nearest] + wt.heading * heading_error + wt.obstacle * crowding
        best = int(np.argmin(np.where(admissible, score, np.inf)))
        return np.array([self.v[best], self.w[best]], dtype=np.float32)
