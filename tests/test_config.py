"""common.config: bad values, unknown keys and sections fail naming the key; overrides parse."""

import re

import pytest

from sguide.common.config import ConfigError, load_config

BAD_VALUES = [
    ("sim.laser_height", "0"),
    ("sim.laser_height", "-0.1"),
    ("sim.camera_height", "0"),
    ("sim.camera_near", "0"),
    ("sim.camera_near", "-1"),
    ("sim.camera_near", "5.0"),  # not below the default depth_range of 5.0
    ("replay.alpha_proportional", "0"),
    ("replay.alpha_proportional", "1.5"),
    ("replay.beta0_proportional", "0"),
    ("replay.beta0_proportional", "nan"),
    ("replay.beta_steps", "0"),
    ("replay.resort_every", "0"),
    ("replay.min_size", "-1"),
    ("replay_service.error_buffer", "0.5"),
    ("replay_service.samples_per_insert", "0"),
    ("replay_service.samples_per_insert", "-1"),
]


@pytest.mark.parametrize(("key", "value"), BAD_VALUES)
def test_a_bad_value_names_its_key(key, value):
    with pytest.raises(ConfigError, match=rf"\b{re.escape(key)}\b"):
        load_config(overrides=[f"{key}={value}"])


def test_camera_near_is_checked_against_depth_range():
    with pytest.raises(ConfigError, match=r"sim\.camera_near"):
        load_config(overrides=["sim.depth_range=0.04"])  # below the default camera_near 0.05
    cfg = load_config(overrides=["sim.depth_range=2.0", "sim.camera_near=1.5"])
    assert cfg.sim.camera_near == 1.5


def test_boundary_values_are_accepted():
    cfg = load_config(
        overrides=[
            "replay.alpha_proportional=1",
            "replay.beta0_proportional=1",
            "replay.beta_steps=1",
            "replay.resort_every=1",
            "replay.min_size=0",
            "replay_service.error_buffer=1",
        ]
    )
    assert cfg.replay.alpha_proportional == 1.0 and cfg.replay.min_size == 0
    assert cfg.replay_service.error_buffer == 1.0


def test_overrides_parse_to_the_field_types():
    cfg = load_config(
        overrides=[
            "replay.beta_steps=2500",
            "sim.laser_height=0.25",
            "replay_service.samples_per_insert=0.5",
            "replay.kind=proportional",
        ]
    )
    assert cfg.replay.beta_steps == 2500 and isinstance(cfg.replay.beta_steps, int)
    assert cfg.sim.laser_height == 0.25 and cfg.replay_service.samples_per_insert == 0.5
    assert cfg.replay.kind == "proportional"


@pytest.mark.parametrize("item", ["replay.beta_steps", "beta_steps=3"])
def test_a_malformed_override_is_an_error(item):
    with pytest.raises(ConfigError, match="section.key=value"):
        load_config(overrides=[item])


def test_a_toml_file_with_an_unknown_key_names_it(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[replay]\nmin_size = 10\nbeta_stepz = 3\n")
    with pytest.raises(ConfigError, match=r"replay\.beta_stepz"):
        load_config(p)


def test_a_toml_file_with_an_unknown_section_names_it(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[replayy]\nmin_size = 10\n")
    with pytest.raises(ConfigError, match=r"\[replayy\]"):
        load_config(p)


def test_a_toml_file_sets_values_and_a_bad_one_names_the_file_and_key(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[replay]\nresort_every = 7\n[sim]\ncamera_height = 0.4\n")
    cfg = load_config(good)
    assert cfg.replay.resort_every == 7 and cfg.sim.camera_height == 0.4
    bad = tmp_path / "bad.toml"
    bad.write_text("[replay]\nresort_every = 0\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*replay\.resort_every"):
        load_config(bad)


def test_the_defaults_validate():
    load_config()


def test_a_missing_binary_or_broken_config_file_is_a_config_error_naming_it(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.toml: config file not found"):
        load_config(tmp_path / "nope.toml")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(ConfigError, match=r"binary\.toml: not a text file"):
        load_config(binary)
    broken = tmp_path / "broken.toml"
    broken.write_text("[sim\nworld = 1\n")
    with pytest.raises(ConfigError, match=r"broken\.toml: not valid TOML"):
        load_config(broken)
