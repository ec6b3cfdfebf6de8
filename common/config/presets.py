"""Named configurations (`--preset NAME`) and the defaults of generated worlds.

Both are lists of `section.key` settings over the fields' defaults; `load_config`
(common/config/load.py) applies them. The reasons for each value are in the fields' `why`.
"""

from __future__ import annotations

from typing import Any

from sguide.common.config.fields import ConfigError

# Named configurations, as the overrides they apply (after a config file, before --set).
# `paper`: the paper's method exactly (plain DDPG critic and actor, Eq. 8's episode return),
# where the defaults differ from it because measurements said so (RESULTS.md).
PRESETS: dict[str, list[str]] = {
    "paper": [
        "ddpg.twin_critic=false",
        "ddpg.target_noise=0.0",
        "ddpg.actor_every=1",
        "ddpg.policy_average=0.0",
        # The paper's size, discount and crash rule on every world (RANDOM_WORLD_DEFAULTS).
        "ddpg.hidden=100",
        "ddpg.gamma=0.99",
        "sim.train_crash_margin=0.0",
        "sim.train_margin_per_speed=0.0",
        "sim.laser_scale=linear",  # the paper's d/range - 0.5 on every world
        "sim.laser_rays=1",  # one ray per beam, as the paper's subsampled scan
        "ddpg.n_step=1",
        "switch.return_kind=episode",
    ],
    "default": [],
}


def preset_overrides(name: str | None) -> list[str]:
    """The overrides of preset `name` (None: none); ConfigError naming the known ones."""
    if name is None:
        return []
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return list(PRESETS[name])


# Defaults that differ when training on generated worlds (sim.world = random), applied by
# `load_config` to the keys neither the config file nor an override sets: a larger network,
# a longer horizon, a clearance margin that grows with speed and six rays per laser beam
# (each field's `why` gives the measurement; RESULTS.md).
RANDOM_WORLD_DEFAULTS: dict[str, Any] = {
    "ddpg.hidden": 256,
    "ddpg.gamma": 0.995,
    "sim.train_crash_margin": 0.05,
    "sim.train_margin_per_speed": 0.2,
    "sim.laser_rays": 6,
}
