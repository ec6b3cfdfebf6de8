"""Configuration: one dataclass per section (the method's and each service's), the whole
`Config` of a run, and how a run's config is loaded and checked.

Every constant of the method is a field, never a literal in code. Each field's
``metadata["help"]`` says what it does (``sguide <cmd> --help`` and `describe_config`
print it), ``metadata["check"]`` checks its value, and an optional ``metadata["why"]``
says why it is so (the docs' configuration reference shows it under the help).

By concern:

- `fields`: `config_field` and the value checks (`positive`, `one_of`, ...), `ConfigError`;
- `method`: the method's sections (sim, controllers, ddpg, switch, replay, train) and
  their choice lists;
- `services`: the services' sections (bus, router, replay_service, learner, actor with
  ROS 2, evaluator, up, viz);
- `presets`: `PRESETS` (``--preset``) and `RANDOM_WORLD_DEFAULTS`;
- `load`: `Config`, TOML files and overrides, coercion, `validate` and the cross-field
  checks, what old saved configs meant (`saved_value`), `describe_config`.

The names below are the public ones: import them from `sguide.common.config`.
"""

from sguide.common.config.fields import ConfigError
from sguide.common.config.load import (
    MEANT_BEFORE_THE_FIELD,
    Config,
    _field,
    apply_overrides,
    check_across_fields,
    check_section,
    check_sim,
    check_value,
    choices_of,
    describe_config,
    load_config,
    plain_engine_only,
    read_toml,
    saved_value,
    set_value,
    to_dict,
    validate,
)
from sguide.common.config.method import (
    CLASSIC_WORLD_KINDS,
    FIELD_WORLD_KINDS,
    SWITCH_KINDS,
    WORLD_KINDS,
    ControllerConfig,
    DDPGConfig,
    ReplayConfig,
    SimConfig,
    SwitchConfig,
    TrainConfig,
)
from sguide.common.config.presets import (
    PRESETS,
    RANDOM_WORLD_DEFAULTS,
    describe_presets,
    preset_conflicts,
    preset_overrides,
    with_preset,
)
from sguide.common.config.services import (
    ActorServiceConfig,
    BusConfig,
    EvaluatorConfig,
    LearnerServiceConfig,
    ReplayServiceConfig,
    RouterConfig,
    UpConfig,
    VizConfig,
)

__all__ = [
    "CLASSIC_WORLD_KINDS",
    "FIELD_WORLD_KINDS",
    "MEANT_BEFORE_THE_FIELD",
    "PRESETS",
    "RANDOM_WORLD_DEFAULTS",
    "SWITCH_KINDS",
    "WORLD_KINDS",
    "ActorServiceConfig",
    "BusConfig",
    "Config",
    "ConfigError",
    "ControllerConfig",
    "DDPGConfig",
    "EvaluatorConfig",
    "LearnerServiceConfig",
    "ReplayConfig",
    "ReplayServiceConfig",
    "RouterConfig",
    "SimConfig",
    "SwitchConfig",
    "TrainConfig",
    "UpConfig",
    "VizConfig",
    "_field",
    "apply_overrides",
    "check_across_fields",
    "check_section",
    "check_sim",
    "check_value",
    "choices_of",
    "describe_config",
    "load_config",
    "preset_overrides",
    "preset_conflicts",
    "with_preset",
    "describe_presets",
    "plain_engine_only",
    "read_toml",
    "saved_value",
    "set_value",
    "to_dict",
    "validate",
]
