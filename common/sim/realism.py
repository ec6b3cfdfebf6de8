"""Sim-to-real realism (config `sim.realism`; on by default only for `world = random`).

- Laser: Gaussian noise (`laser_noise_std`, m) on every range that hit something, then
  dropouts reported as real drivers do (REP-117): a beam with no return reads `inf`
  (`laser_no_return`), an invalid one `NaN` (`laser_invalid`). The observation reads the
  scan through `sensors.scan_fractions`, as a robot-side actor reads a real LaserScan.
- Latency: each episode draws a delay uniform in [0, `action_latency`] control steps; for
  that long into each step the previous command still drives the base.
- Velocity tracking error and wheel slip: the command is split into wheel speeds; each wheel
  turns at its speed × (1 + gain error) × (1 + slip), the gain error drawn per episode
  (`wheel_gain_std`), the slip per step (`wheel_slip_std`), both clipped to ±3 std.

All draws come from the env's `np_random`, after the episode's goal and heading, so a
seeded reset gives the same noise.
"""

from __future__ import annotations

import numpy as np

from sguide.common.config import SimConfig
from sguide.common.sim.motion import body_velocity, wheel_speeds


def realism_on(cfg: SimConfig, random_worlds: bool) -> bool:
    """`cfg.realism` (checked by `check_sim`) resolved: "auto" is on exactly for generated
    (`random`) worlds."""
    return cfg.realism == "on" or (cfg.realism == "auto" and random_worlds)


def _clipped_normal(rng: np.random.Generator, std: float, size: int | None = None):
    return np.clip(rng.normal(0.0, std, size), -3 * std, 3 * std)


class Realism:
    """The realism model of one env: episode draws (`new_episode`), then per step."""

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        self.latency_s = 0.0  # this episode's command delay, seconds
        self.wheel_gains = np.ones(2)  # this episode's (left, right) tracking gains

    def new_episode(self, rng: np.random.Generator) -> None:
        c = self.cfg
        self.latency_s = float(rng.uniform(0.0, c.action_latency)) * c.control_dt
        self.wheel_gains = 1.0 + _clipped_normal(rng, c.wheel_gain_std, 2)

    def scan(self, scan: np.ndarray, max_range: float, rng: np.random.Generator) -> np.ndarray:
        """`scan` (REP-117 ranges, m; inf where nothing was hit) with noise and dropouts."""
        c = self.cfg
        out = scan.copy()
        hit = np.isfinite(out)
        out[hit] = np.clip(out[hit] + rng.normal(0.0, c.laser_noise_std, hit.sum()), 0, max_range)
        draw = rng.random(out.shape)
        out[draw < c.laser_no_return] = np.inf
        out[(draw >= c.laser_no_return) & (draw < c.laser_no_return + c.laser_invalid)] = np.nan
        return out

    def command(self, v: float, w: float, rng: np.random.Generator) -> tuple[float, float]:
        """The (v, w) the base actually follows for command (v, w): wheel gains and slip."""
        wheels = np.array(wheel_speeds(v, w))
        wheels *= self.wheel_gains * (1.0 + _clipped_normal(rng, self.cfg.wheel_slip_std, 2))
        return body_velocity(float(wheels[0]), float(wheels[1]))
