"""The DDPG policy file: safetensors weights plus the config needed to rebuild the policy.

`DIR/policy.safetensors` holds the actor (and switch) weights as float32 tensors and, in
the safetensors metadata, the run's config as JSON (read with json, never eval'd) and its
experience fingerprint (common/experience.py), so `sguide eval --policy FILE` rebuilds the
same observation layout and network. Overrides that would change what the policy reads
(an experience field: the sensor, its encoding, the action bounds, ...) are refused, naming
the fields; the way out is to leave them as the file has them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sguide.common import tensorfile
from sguide.common.config import (
    MEANT_BEFORE_THE_FIELD,
    Config,
    ConfigError,
    apply_overrides,
    saved_value,
    set_value,
    to_dict,
    validate,
)
from sguide.common.experience import Experience, check_same
from sguide.common.policy import deployed_weights

CONFIG_KEY = "sguide_config"
FINGERPRINT_KEY = "fingerprint"


def save_policy_file(
    path: Path, weights: dict[str, np.ndarray], cfg: Config, extra: dict | None = None
) -> None:
    """A policy file holds the deployed policy: the learner's average where it keeps one."""
    meta = {CONFIG_KEY: json.dumps(to_dict(cfg)), FINGERPRINT_KEY: Experience.of(cfg).fingerprint}
    for k, v in (extra or {}).items():
        meta[k] = str(v)
    tensors = {k: np.asarray(v, dtype=np.float32) for k, v in deployed_weights(weights).items()}
    tensorfile.save(path, "policy", tensors, meta)


def read_policy_file(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """A policy file's weights and metadata; `path` may also name a shipped policy
    (common/policies: e.g. "generalist"), checked against its model card."""
    from sguide.common.policies import resolve_policy, shipped_names

    path = resolve_policy(path)
    if not path.is_file():
        shipped = ", ".join(shipped_names()) or "none"
        raise FileNotFoundError(
            f"{path}: policy file not found (a shipped policy's name also works: {shipped})"
        )
    try:
        weights, meta = tensorfile.loads(path.read_bytes(), str(path))
    except tensorfile.TensorFileError as e:
        raise ValueError(f"not a valid safetensors policy file: {e}") from None
    # Policy files from before the format stamp hold the same layout: accept them.
    stamp = meta.get(tensorfile.FORMAT_KEY)
    if stamp is not None and stamp != f"policy/{tensorfile.FORMATS['policy']}":
        raise ValueError(f"{path}: not a policy file (it is a {stamp!r} file)")
    return weights, meta


def config_from_metadata(meta: dict[str, str], overrides: list[str], source: str) -> Config:
    if CONFIG_KEY not in meta:
        raise ValueError(
            f"{source}: policy file has no {CONFIG_KEY} metadata (not written by sguide train?)"
        )
    try:
        sections = json.loads(meta[CONFIG_KEY])
    except json.JSONDecodeError as e:
        raise ValueError(f"{source}: bad {CONFIG_KEY} metadata: {e}") from None
    # The network shape and observation layout come from the file; the user may still
    # override the rest (e.g. evaluate in another world with the same sensor).
    items = []
    for section in ("sim", "controllers", "ddpg", "switch"):
        for key, value in (sections.get(section) or {}).items():
            items.append((section, key, value))
    for name in MEANT_BEFORE_THE_FIELD:  # a file from before the field: what it meant then
        section, _, key = name.partition(".")
        items.append((section, key, saved_value(sections, name)))
    cfg = Config()
    for section, key, value in items:
        try:
            set_value(cfg, section, key, value, source)
        except ConfigError:
            continue  # a field this version no longer has
    apply_overrides(cfg, overrides)
    cfg = validate(cfg, source)
    try:
        check_same(Experience.saved(sections), Experience.of(cfg), "the policy was trained")
    except ValueError as e:
        raise ConfigError(f"{source}: {e} (or leave out the --set that changes them)") from None
    return cfg


def load_policy_file(path: Path, overrides: list[str] | None = None):
    """(Policy with the file's weights, the Config it was trained with + overrides)."""
    from sguide.common.policy import Policy
    from sguide.common.sim import layout_for, resolve_world

    weights, meta = read_policy_file(path)
    cfg = config_from_metadata(meta, overrides or [], str(path))
    layout = layout_for(cfg.sim, resolve_world(cfg.sim.world))
    policy = Policy(layout, cfg)
    try:
        policy.load(weights)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return policy, cfg
