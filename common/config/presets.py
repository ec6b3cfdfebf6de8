"""Named configurations (`--preset NAME`) and the defaults of generated worlds.

Both are lists of `section.key` settings over the fields' defaults; `load_config`
(common/config/load.py) applies them. The reasons for each value are in the fields' `why`.
"""

from __future__ import annotations

import sys
from typing import Any

from sguide.common.config.fields import ConfigError, split_override

# Named configurations, as the overrides they apply in order (after a config file, before
# --set). `paper`: the paper's method exactly (plain DDPG critic and actor, Eq. 8's episode
# return), where the defaults differ from it because measurements said so (RESULTS.md).
# `authors`: the paper preset, then what the authors' published code
# (github.com/xie9187/Stochastic-Guidance) runs where it differs from the text; each line
# cites their file (EXPERIMENTS.md, "The paper, its code and this project").
_PAPER_PRESET = [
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
]
_AUTHORS_CODE = [
    "switch.return_kind=reverse_discounted",  # DDPG_stochastic.py:142-143, 223
    "controllers.oa_speed=last_executed",  # DDPG_stochastic.py:174, StageWorld.py:418
    "controllers.oa_omega=authors_code",  # StageWorld.py:414-428
    "controllers.oa_range_offset=0.19",  # StageWorld.py:414
    "ddpg.ou_scale=absolute",  # noise.py:23-33, DDPG_stochastic.py:24-26
    "ddpg.ou_theta=0.02",  # OU_A 0.2 x DELTA 0.1
    "ddpg.ou_sigma=0.0316227766",  # SIGMA 0.1 x sqrt(DELTA 0.1)
    "ddpg.ou_reset=never",  # DDPG_stochastic.py:99
    "ddpg.noise_on=executed",  # DDPG_stochastic.py:177-180
    "switch.turn_off=fixed",  # DDPG_stochastic.py:46-47, 160-165: a ramp 70k -> 80k
    "switch.turn_off_step=70000",
    "switch.turn_off_span=10000",
    "switch.turn_off_draw=step",
    "replay.kind=proportional",  # PrioritizedBuffer.py:75-116
    "replay.alpha_proportional=0.6",
    "replay.beta0_proportional=0.4",
    "replay.beta_steps=600",  # beta += 0.001 per sample() call: 1 after 600 batches
    "replay.eps=0.01",
    "replay.priority_clip=1.0",
    "sim.max_steps=201",  # StageWorld.py:239,247: time-out once t > 200
    "sim.timeout_terminal=true",  # DDPG_stochastic.py:147, 216
    "sim.crash=stall",  # StageWorld.py:225-246
    "sim.stall_steps=2",
    "sim.stall_range=0.4",
    "sim.start_heading=zero",  # worlds/Obstacles.world:70
    "sim.laser_spacing=authors_gap",  # StageWorld.py:135-153
    "sim.laser_raw_samples=660",  # worlds/Obstacles.world:12
    "switch.arch=critic_head",  # critic.py:249-268, 162-169
    "switch.baseline_activation=sigmoid",  # critic.py:22-32
    "switch.baseline_hidden=500",
]
PRESETS: dict[str, list[str]] = {
    "paper": list(_PAPER_PRESET),
    "authors": _PAPER_PRESET + _AUTHORS_CODE,
    "default": [],
}


def preset_overrides(name: str | None) -> list[str]:
    """The overrides of preset `name` (None: none); ConfigError naming the known ones."""
    if name is None:
        return []
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return list(PRESETS[name])


def _assignments(overrides: list[str]) -> dict[str, str]:
    """`section.key` -> the value text of each well-formed override (the last one wins)."""
    out = {}
    for item in overrides:
        parsed = split_override(item)
        if parsed is not None:
            section, key, value = parsed
            out[f"{section}.{key}"] = value.strip()
    return out


def preset_conflicts(name: str | None, later: list[str]) -> list[str]:
    """One warning per field that preset `name` fixes and a later override (a sub-command
    flag or --set) sets to another value: allowed, and said, naming both values."""
    fixed = _assignments(preset_overrides(name))
    warnings = []
    for key, value in _assignments(later).items():
        if key in fixed and fixed[key] != value:
            warnings.append(
                f"warning: --preset {name} sets {key}={fixed[key]}; overridden to {key}={value}"
            )
    return warnings


def with_preset(name: str | None, later: list[str], command: str) -> list[str]:
    """The overrides preset `name` applies, then `later` (sub-command flags, --set), in
    that order; each preset_conflicts warning printed on stderr as `command: warning`."""
    for warning in preset_conflicts(name, later):
        print(f"{command}: {warning}", file=sys.stderr)
    return preset_overrides(name) + list(later)


def describe_presets() -> str:
    """Each preset and the overrides it applies, in order, for --help epilogs."""
    lines = ["Presets (--preset NAME: these overrides, in this order, after --config):"]
    for name, overrides in PRESETS.items():
        lines.append(f"  {name}: " + (" ".join(overrides) if overrides else "(none)"))
    return "\n".join(lines)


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
