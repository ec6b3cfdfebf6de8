"""Sim-to-real realism (common/sim/realism.py) in the real pybullet env: laser noise and
REP-117 dropouts, command latency, velocity tracking error and wheel slip; off by default
for named worlds, on for `--world random`."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sguide.common.config import ConfigError, SimConfig, load_config
from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.motion import WHEEL_SEPARATION
from sguide.common.sim.sensors import rep117_scan, scan_fractions

QUIET = dict(  # realism on, every effect off: each test turns on the one it measures
    realism="on",
    laser_noise_std=0.0,
    laser_no_return=0.0,
    laser_invalid=0.0,
    action_latency=0.0,
    wheel_gain_std=0.0,
    wheel_slip_std=0.0,
)
ACTIONS = [np.array([0.3, 0.4 * math.sin(i / 3)]) for i in range(30)]


def _run(cfg: SimConfig, seed: int = 3, world: str = "stage", actions=ACTIONS):
    """Observations, infos and the env after the given actions from a seeded reset."""
    env = TurtlebotEnv(world=world, config=cfg)
    obs, info = env.reset(seed=seed, options={"goal": (3.0, 3.0), "yaw": 0.3})
    out = [(obs, info)]
    for a in actions:
        obs, _, terminated, truncated, info = env.step(a)
        out.append((obs, info))
        if terminated or truncated:
            break
    env.close()
    return out, env


def test_off_by_default_for_named_worlds_and_on_for_random():
    for name in ("stage", "office", "corridor"):
        env = TurtlebotEnv(world=name, config=SimConfig())
        assert env.realism is None
        env.close()
    env = TurtlebotEnv(config=SimConfig(world="random"))
    assert env.realism is not None
    env.close()
    env = TurtlebotEnv(config=SimConfig(world="random", realism="off"))
    assert env.realism is None
    env.close()
    # Realism off: the observation is exactly the clean scan, and the scan reads inf
    # (REP-117 "no return") where a beam hit nothing within range.
    steps, env = _run(SimConfig())
    for obs, info in steps:
        scan = info["scan"]
        clean = np.where(np.isinf(scan), env.layout.max_range, scan)
        np.testing.assert_allclose(obs[80:120], env.layout.laser_frame(clean / 5.6), atol=1e-6)
        assert not np.isnan(scan).any()


def test_laser_noise_has_the_configured_spread_on_hit_beams_only():
    clean, _ = _run(SimConfig(**QUIET))
    noisy, _ = _run(SimConfig(**(QUIET | {"laser_noise_std": 0.03})))
    diffs = []
    for (_, a), (_, b) in zip(clean, noisy, strict=True):
        hit = np.isfinite(a["scan"])
        assert np.array_equal(np.isinf(a["scan"]), np.isinf(b["scan"]))  # no-hit stays inf
        inside = hit & (a["scan"] > 0.2) & (a["scan"] < 5.4)  # away from the clipping
        diffs.append(b["scan"][inside] - a["scan"][inside])
    diffs = np.concatenate(diffs)
    assert len(diffs) > 500
    assert abs(diffs.mean()) < 0.005 and diffs.std() == pytest.approx(0.03, rel=0.15)


def test_dropouts_read_inf_and_nan_and_the_observation_stays_finite():
    cfg = SimConfig(**(QUIET | {"laser_no_return": 0.2, "laser_invalid": 0.1}))
    noisy, _ = _run(cfg)
    clean, _ = _run(SimConfig(**QUIET))
    inf_share, nan_share = [], []
    for (obs, b), (_, a) in zip(noisy, clean, strict=True):
        hit = np.isfinite(a["scan"])
        inf_share.append(np.isinf(b["scan"][hit]).mean())
        nan_share.append(np.isnan(b["scan"]).mean())
        assert np.isfinite(obs).all() and obs[:120].min() >= -0.5 and obs[:120].max() <= 0.5
        # A lost return reads as max range in the policy input.
        lost = hit & np.isinf(b["scan"])
        assert np.all(obs[80:120][lost] == np.float32(0.5))
        np.testing.assert_allclose(b["ranges"], scan_fractions(b["scan"], 5.6) * 5.6)
    assert np.mean(inf_share) == pytest.approx(0.2, abs=0.05)
    assert np.mean(nan_share) == pytest.approx(0.1, abs=0.04)


def test_scan_fractions_follows_rep117():
    scan = np.array([np.nan, 1.0, np.nan, np.nan, 4.0, np.inf, -np.inf, 9.0, np.nan])
    got = scan_fractions(scan, 5.0) * 5.0
    # NaN: interpolated between the nearest valid beams (edges take the nearest one);
    # inf: max range; -inf: 0; beyond max range: clipped.
    np.testing.assert_allclose(got, [1.0, 1.0, 2.0, 3.0, 4.0, 5.0, 0.0, 5.0, 5.0])
    assert np.all(scan_fractions(np.full(4, np.nan), 5.0) == 1.0)
    np.testing.assert_array_equal(rep117_scan(np.array([0.5, 1.0]), 4.0), [2.0, np.inf])


def test_latency_holds_the_previous_command_for_part_of_each_step():
    straight = [np.array([0.4, 0.0])] * 3
    cfg = SimConfig(**(QUIET | {"action_latency": 1.0}))
    steps, env = _run(cfg, actions=straight)
    delay = env.realism.latency_s
    assert 0.0 < delay <= cfg.control_dt
    x = [info["pose"][0] for _, info in steps]
    y = [info["pose"][1] for _, info in steps]
    travelled = [math.hypot(x[i + 1] - x[i], y[i + 1] - y[i]) for i in range(3)]
    # Step 1: the previous command (standing still) for `delay`, then 0.4 m/s; later steps
    # hold 0.4 m/s throughout.
    assert travelled[0] == pytest.approx(0.4 * (cfg.control_dt - delay), abs=1e-9)
    assert travelled[1] == pytest.approx(0.4 * cfg.control_dt, abs=1e-9)
    no_delay, _ = _run(SimConfig(**QUIET), actions=straight)
    assert no_delay[1][1]["pose"][0] - no_delay[0][1]["pose"][0] > x[1] - x[0]


def test_latency_in_wheels_mode_slows_the_first_step():
    straight = [np.array([0.4, 0.0])] * 2
    cfg = SimConfig(**(QUIET | {"action_latency": 1.0, "motion": "wheels"}))
    late, env = _run(cfg, seed=5, actions=straight)
    assert env.realism.latency_s > 0.05
    prompt, _ = _run(SimConfig(**(QUIET | {"motion": "wheels"})), seed=5, actions=straight)
    moved = [s[1][1]["pose"][0] - s[0][1]["pose"][0] for s in (late, prompt)]
    assert 0 <= moved[0] < moved[1]


def test_wheel_gain_error_turns_a_straight_command_by_the_gain_difference():
    straight = [np.array([0.4, 0.0])] * 5
    steps, env = _run(SimConfig(**(QUIET | {"wheel_gain_std": 0.1})), actions=straight)
    g_left, g_right = env.realism.wheel_gains
    assert g_left != g_right
    yaw = [info["pose"][2] for _, info in steps]
    expect = 0.4 * (g_right - g_left) / WHEEL_SEPARATION * 0.2  # rad per step
    np.testing.assert_allclose(np.diff(yaw), expect, atol=1e-9)
    # The observation keeps the commanded (v, w): the policy is not told about the error.
    assert steps[-1][0][120] == pytest.approx(0.4) and steps[-1][0][121] == 0.0


def test_wheel_slip_varies_step_to_step_and_same_seed_repeats_it():
    straight = [np.array([0.4, 0.0])] * 6
    cfg = SimConfig(**(QUIET | {"wheel_slip_std": 0.05}))
    a, _ = _run(cfg, actions=straight)
    b, _ = _run(cfg, actions=straight)
    poses = [info["pose"] for _, info in a]
    travelled = np.hypot(*np.diff(np.array(poses)[:, :2], axis=0).T)
    assert travelled.std() > 1e-4  # slip changes each step's motion
    assert poses == [info["pose"] for _, info in b]


def test_realism_fields_are_checked_by_name():
    with pytest.raises(ConfigError, match="sim.action_latency"):
        load_config(None, ["sim.action_latency=2"])
    with pytest.raises(ConfigError, match="sim.realism"):
        load_config(None, ["sim.realism=sometimes"])
    with pytest.raises(ConfigError, match="sim.laser_no_return"):
        load_config(None, ["sim.laser_no_return=-0.1"])
