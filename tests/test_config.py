"""common.config: bad values, unknown keys and sections fail naming the key; overrides parse;
each field's value check (its metadata) and each cross-field check fires with a clear message."""

import dataclasses
import re

import pytest

from sguide.common.config import (
    RANDOM_WORLD_DEFAULTS,
    Config,
    ConfigError,
    DDPGConfig,
    VizConfig,
    choices_of,
    load_config,
    preset_overrides,
    validate,
)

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


# ----------------------------------------------------------------------------- field checks
# Every single-value check lives in its field's metadata (common/config/). One bad value
# per checked field, with what the message must say: moved here from validate, the
# services' check_config, Learner.__init__, Viz and switch_spec.
FIELD_CHECKS = [
    ("sim.motion", "teleport", "must be one of auto, kinematic, wheels"),
    ("sim.control_dt", "0", "must be > 0"),
    ("sim.physics_hz", "-50", "must be > 0"),
    ("sim.max_steps", "0", "must be > 0"),
    ("sim.v_min", "-0.1", "must be >= 0"),
    ("sim.v_max", "0", "must be > 0"),
    ("sim.w_max", "0", "must be > 0"),
    ("sim.reach_distance", "0", "must be > 0"),
    ("sim.laser_beams", "1", "must be >= 2"),
    ("sim.laser_fov_deg", "0", "must be > 0"),
    ("sim.laser_range", "0", "must be > 0"),
    ("sim.stack", "0", "must be > 0"),
    ("sim.depth_width", "0", "must be > 0"),
    ("sim.depth_height", "-1", "must be > 0"),
    ("sim.depth_range", "0", "must be > 0"),
    ("sim.laser_height", "0", "must be > 0"),
    ("sim.camera_height", "0", "must be > 0"),
    ("sim.camera_near", "0", "must be > 0"),
    ("controllers.kp", "1.0", "must have 2 values"),
    ("controllers.oa_beta", "0", "must be > 0"),
    ("controllers.oa_beam_fraction", "1.5", r"must be in \(0.0, 1.0\]"),
    ("ddpg.hidden", "0", "must be > 0"),
    ("ddpg.gamma", "0", r"must be in \(0.0, 1.0\]"),
    ("ddpg.tau", "1.5", r"must be in \(0.0, 1.0\]"),
    ("ddpg.batch_size", "0", "must be > 0"),
    ("ddpg.impl", "jit", "must be one of auto, fused, plain"),
    ("ddpg.target_noise", "1.5", r"must be in \[0.0, 1.0\]"),
    ("ddpg.target_noise_clip", "0", r"must be in \(0.0, 1.0\]"),
    ("ddpg.actor_every", "0", "must be > 0"),
    ("ddpg.n_step", "0", r"must be in \[1, 50\]"),
    ("ddpg.policy_average", "-0.1", r"must be in \[0.0, 1.0\]"),
    ("switch.kind", "gumbel", "must be one of stick-breaking, softmax, uniform, argmax, fixed"),
    ("switch.shares", "0.5,-0.5", r"must be numbers in \(0, 1\]"),
    ("switch.order", "ddpg,pid,pid", "names must be distinct, from ddpg, pid, oa"),
    ("switch.controllers", "pid,oa", "must include ddpg"),
    ("switch.decision_every", "0", "must be > 0"),
    ("switch.hidden", "0", "must be > 0"),
    ("switch.centring", "median", "must be one of learned, moving-average"),
    ("switch.centring_decay", "1.0", r"must be in \[0.0, 1.0\)"),
    ("switch.episodes_per_update", "0", "must be > 0"),
    ("switch.return_kind", "sum", "must be one of to_go, episode, reverse_discounted"),
    ("switch.turn_off_draw", "hourly", "must be one of decision, step"),
    ("switch.arch", "lstm", "must be one of mlp, critic_head"),
    ("switch.baseline_activation", "tanh", "must be one of relu, sigmoid"),
    ("switch.baseline_hidden", "-1", "must be >= 0"),
    ("controllers.oa_speed", "fast", "must be one of policy, last_executed"),
    ("controllers.oa_omega", "eq4", "must be one of eq3, authors_code"),
    ("controllers.oa_range_offset", "-0.1", "must be >= 0"),
    ("ddpg.ou_scale", "metres", "must be one of half_range, absolute"),
    ("ddpg.ou_reset", "daily", "must be one of episode, never"),
    ("ddpg.noise_on", "pid", "must be one of ddpg, executed"),
    ("replay.priority_clip", "-1", "must be >= 0"),
    ("sim.crash", "bump", "must be one of contact, stall"),
    ("sim.stall_steps", "0", "must be > 0"),
    ("sim.stall_range", "0", "must be > 0"),
    ("sim.start_heading", "north", "must be one of world, zero"),
    ("sim.laser_spacing", "random", "must be one of even, authors_gap"),
    ("sim.laser_raw_samples", "1", "must be >= 2"),
    ("switch.turn_off", "sometimes", "must be one of usage, fixed, never"),
    ("replay.kind", "fifo", "must be one of rank, proportional, uniform"),
    ("replay.capacity", "0", "must be > 0"),
    ("replay.alpha_proportional", "0", r"must be in \(0.0, 1.0\]"),
    ("replay.beta0_proportional", "1.01", r"must be in \(0.0, 1.0\]"),
    ("replay.beta_steps", "0", "must be >= 1"),
    ("replay.resort_every", "0", "must be >= 1"),
    ("replay.min_size", "-1", "must be >= 0"),
    ("replay.obs_dtype", "bfloat16", "must be one of auto, float32, float16"),
    ("train.eval_episodes", "0", "must be > 0"),
    ("train.threads", "0", "must be > 0"),
    ("bus.mode", "mesh", "must be one of client, peer, router"),
    ("router.connect_timeout_ms", "0", "must be > 0"),
    ("replay_service.samples_per_insert", "0", "must be > 0"),
    ("replay_service.error_buffer", "0.5", "must be >= 1"),
    ("replay_service.limiter_every_s", "0", "must be > 0"),
    ("replay_service.checkpoint_every_s", "-1", "must be >= 0"),
    ("replay_service.stats_every_s", "0", "must be > 0"),
    ("replay_service.log_every_s", "0", "must be > 0"),
    ("replay_service.inbox", "0", "must be > 0"),
    ("learner.broadcast_every", "0", "must be > 0"),
    ("learner.prefetch", "0", "must be > 0"),
    ("learner.batches_per_request", "0", "must be > 0"),
    ("learner.priority_batches", "0", "must be > 0"),
    ("learner.checkpoint_every", "0", "must be > 0"),
    ("learner.policy_every", "0", "must be > 0"),
    ("learner.sample_timeout_s", "0", "must be > 0"),
    ("learner.backoff_s", "0", "must be > 0"),
    ("learner.recent_episodes", "0", "must be > 0"),
    ("learner.stats_every_s", "0", "must be > 0"),
    ("learner.log_every_s", "0", "must be > 0"),
    ("learner.device", "gpu", "must be auto, cpu, cuda or cuda:N"),
    ("actor.id", "-1", "must be >= 0"),
    ("actor.chunk", "0", "must be > 0"),
    ("actor.stats_every_s", "0", "must be > 0"),
    ("actor.log_every_s", "0", "must be > 0"),
    ("actor.source", "carrier-pigeon", "must be one of sim, ros2"),
    ("actor.ros_keys", "dds", "must be one of bridge, rmw-zenoh"),
    ("actor.ros_domain_id", "-1", "must be >= 0"),
    ("actor.ros_watchdog_s", "0", "must be > 0"),
    ("actor.ros_estop_m", "-0.1", "must be >= 0"),
    ("actor.ros_contact_margin_m", "0.5", r"must be in \[0.0, 0.2\]"),
    ("actor.ros_laser_mount", "0.1 0", r'must be "x y yaw \[roll\]" \(.*expected 3 or 4.*\)'),
    ("actor.ros_frames_wait_s", "-1", "must be >= 0"),
    ("actor.ros_bump_margin_m", "-1", "must be >= 0"),
    ("actor.weights_wait_s", "-1", "must be >= 0"),
    ("actor.replay_wait_s", "-1", "must be >= 0"),
    ("actor.recent_episodes", "0", "must be > 0"),
    ("actor.limiter_stale_s", "-0.5", "must be >= 0"),
    ("evaluator.eval_every", "0", "must be > 0"),
    ("evaluator.nice", "20", r"must be in \[0, 19\]"),
    ("evaluator.stats_every_s", "0", "must be > 0"),
    ("evaluator.log_every_s", "0", "must be > 0"),
    ("viz.sink", "printer", "must be one of save, spawn, connect, off"),
    ("viz.max_hz", "0", "must be > 0"),
    ("viz.keep_episodes", "-1", "must be >= 0"),
    ("viz.success_window", "0", "must be >= 1"),
    ("viz.trajectory_hz", "0", "must be > 0"),
    ("viz.file_mb", "-1", "must be >= 0"),
    ("viz.scalar_period_s", "0", "must be > 0"),
    ("viz.flush_tick_s", "0", "must be > 0"),
    ("actor.drain_s", "-1", "must be >= 0"),
    ("actor.deliver_s", "-1", "must be >= 0"),
    ("actor.outbox_chunks", "0", "must be > 0"),
    ("actor.resend_after_s", "0", "must be > 0"),
    ("replay_service.log_sync_s", "0", "must be > 0"),
    ("sim.action_latency", "2", re.escape("must be in [0.0, 1.0]")),
    ("sim.laser_invalid", "-0.1", re.escape("must be in [0.0, 1.0]")),
    ("sim.laser_no_return", "1.5", re.escape("must be in [0.0, 1.0]")),
    ("sim.laser_noise_std", "-0.1", "must be >= 0"),
    ("sim.realism", "sometimes", "must be one of auto, on, off"),
    ("sim.progress_distance", "manhattan", "must be one of euclidean, geodesic"),
    ("sim.goal_observation", "map", "must be one of straight, path"),
    ("sim.progress_gamma", "1.5", re.escape("must be in [0.0, 1.0]")),
    ("sim.train_crash_margin", "-0.05", re.escape("must be in [0.0, 1.0)")),
    ("sim.train_margin_per_speed", "3", re.escape("must be in [0.0, 2.0]")),
    ("up.stuck_s", "-1", "must be >= 0"),
    ("sim.trail", "-1", re.escape("must be in [0, 32]")),
    ("sim.trail_every", "0", "must be > 0"),
    ("sim.laser_scale", "sqrt", "must be one of linear, log"),
    ("sim.laser_rays", "0", r"must be in \[1, 64\]"),
    (
        "sim.world_kinds",
        "field,maze",
        re.escape("must be one or more distinct of boxes, rooms, corridor, aisles, field,")
        + " field-rooms, field-aisles",
    ),
    ("sim.wheel_gain_std", "0.6", re.escape("must be in [0.0, 0.5]")),
    ("sim.wheel_slip_std", "-0.1", re.escape("must be in [0.0, 0.5]")),
    ("sim.world_every", "0", "must be > 0"),
]


@pytest.mark.parametrize(("key", "value", "problem"), FIELD_CHECKS)
def test_each_field_check_fires_naming_the_key_the_problem_and_the_value(key, value, problem):
    with pytest.raises(ConfigError, match=rf"^override: {re.escape(key)} {problem}, got "):
        load_config(overrides=[f"{key}={value}"])


def test_every_checked_field_has_a_bad_value_above():
    checked = {
        f"{sec.name}.{f.name}"
        for sec in dataclasses.fields(Config)
        for f in dataclasses.fields(sec.default_factory())
        if f.metadata.get("check") is not None
    }
    listed = [key for key, _, _ in FIELD_CHECKS]
    assert len(listed) == len(set(listed))
    assert checked == set(listed)


def test_a_file_value_is_checked_naming_the_file(tmp_path):
    p = tmp_path / "run.toml"
    p.write_text('[viz]\nsink = "printer"\n')
    with pytest.raises(ConfigError, match=r"run\.toml: viz\.sink must be one of .*'printer'"):
        load_config(p)


def test_validate_checks_values_set_in_python():
    cfg = Config()
    cfg.learner.prefetch = 0
    with pytest.raises(ConfigError, match=r"^here: learner\.prefetch must be > 0, got 0$"):
        validate(cfg, "here")
    cfg = Config()
    cfg.sim.v_max = "fast"
    with pytest.raises(ConfigError, match=r"sim\.v_max has the wrong type str"):
        validate(cfg)


CROSS_FIELD_CHECKS = [
    (["sim.v_min=0.6"], r"sim\.v_min must be <= sim\.v_max \(0\.5\), got 0\.6"),
    (["sim.depth_range=0.04"], r"sim\.camera_near must be < sim\.depth_range"),
    (["switch.order=ddpg,pid"], r"switch\.order = \['ddpg', 'pid'\] lacks .*\['oa'\]"),
    (["replay.capacity=16"], r"replay\.capacity must be at least ddpg\.batch_size \(32\)"),
    (
        ["sim.crash=stall", "sim.train_crash_margin=0.05"],
        r"sim\.crash = stall stops the robot at contact; it takes no training margin",
    ),
    (
        ["switch.baseline_activation=sigmoid", "ddpg.impl=fused"],
        r"switch\.baseline_activation = sigmoid has no fused update; ddpg\.impl must be",
    ),
]


@pytest.mark.parametrize(("overrides", "message"), CROSS_FIELD_CHECKS)
def test_each_cross_field_check_fires(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config(overrides=overrides)


def test_the_switch_order_needs_only_the_controllers_in_play():
    cfg = load_config(overrides=["switch.controllers=ddpg,oa", "switch.order=oa,ddpg"])
    assert cfg.switch.order == ["oa", "ddpg"]


def test_the_callers_use_the_field_checks():
    # Viz, the Learner and the actor's --id (set after load_config) run the same checks.
    from sguide.common.obs import ObsLayout
    from sguide.common.viz import Viz
    from sguide.services.actor.service import check_config as check_actor
    from sguide.services.learner.learner import Learner

    with pytest.raises(ConfigError, match=r"Viz: viz\.max_hz must be > 0, got 0"):
        Viz.open(dataclasses.replace(VizConfig(), max_hz=0), "run", "test")
    with pytest.raises(ConfigError, match=r"Learner\(impl=\.\.\.\): ddpg\.impl must be one of"):
        Learner(ObsLayout("laser", 3), Config(), 0, impl="jit")
    cfg = Config()
    cfg.switch.centring_decay = 1.0
    with pytest.raises(ConfigError, match=r"switch\.centring_decay must be in \[0\.0, 1\.0\)"):
        Learner(ObsLayout("laser", 3), cfg, 0)
    cfg = Config()
    cfg.actor.id = -2
    with pytest.raises(ConfigError, match=r"^--id: actor\.id must be >= 0, got -2$"):
        check_actor(cfg, None)


def test_choices_of_reads_a_fields_choices():
    assert choices_of(DDPGConfig, "impl") == ("auto", "fused", "plain")


def test_random_worlds_get_their_defaults_unless_a_file_or_override_sets_them(tmp_path):
    base = load_config(None, [])
    generated = load_config(None, ["sim.world=random"])
    for name, value in RANDOM_WORLD_DEFAULTS.items():
        section, _, key = name.partition(".")
        assert getattr(getattr(generated, section), key) == value
        assert getattr(getattr(base, section), key) != value  # named worlds keep the others
    assert load_config(None, ["sim.world=random", "ddpg.hidden=64"]).ddpg.hidden == 64
    path = tmp_path / "run.toml"
    path.write_text('[sim]\nworld = "random"\n[replay]\ncapacity = 5000\n')
    from_file = load_config(path)
    assert from_file.replay.capacity == 5000
    assert from_file.ddpg.hidden == RANDOM_WORLD_DEFAULTS["ddpg.hidden"]
    # The paper's preset keeps the paper's network size on generated worlds too.
    paper = load_config(None, preset_overrides("paper") + ["sim.world=random"])
    assert paper.ddpg.hidden == 100 and paper.sim.laser_scale == "linear"
    assert paper.ddpg.gamma == 0.99 and paper.sim.train_crash_margin == 0.0
