"""sim.laser_scale: how a laser frame encodes ranges (common/obs.py), the same in the sim,
the controllers and the robot-side actor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sguide.common.config import Config, ConfigError, load_config, preset_overrides, to_dict
from sguide.common.controllers import Controllers
from sguide.common.obs import LOG_NEAR, ObsLayout
from sguide.common.policy_file import CONFIG_KEY, config_from_metadata
from sguide.common.sim import TurtlebotEnv
from sguide.services.robot.observe import Resampled, scan_frame


@pytest.mark.parametrize("scale", ["linear", "log"])
def test_frame_and_ranges_are_inverse(scale):
    lay = ObsLayout("laser", 3, laser_scale=scale)
    ranges = np.array([LOG_NEAR, 0.18, 0.3, 1.0, 2.8, 5.6])
    frame = lay.laser_frame(ranges / lay.max_range)
    assert frame.min() >= -0.5 and frame.max() <= 0.5
    assert frame[-1] == pytest.approx(0.5)
    np.testing.assert_allclose(lay.laser_ranges(frame), ranges, rtol=1e-9)


def test_the_compiled_log_frame_is_the_formula_in_place_and_keeps_nan():
    """laser_frame's kernel against the formula in numpy: any shape, written into a float32
    `out` (the env's observation slot) in place, NaN kept NaN (clipping would read it as an
    obstacle at LOG_NEAR)."""
    lay = ObsLayout("laser", 1, laser_scale="log")
    near = LOG_NEAR / lay.max_range
    fractions = np.random.default_rng(0).uniform(-0.1, 1.2, size=(3, 40))
    expected = np.log(np.clip(fractions, near, 1.0) / near) / np.log(1.0 / near) - 0.5
    np.testing.assert_allclose(lay.laser_frame(fractions), expected, rtol=1e-12)
    out = np.zeros(40, dtype=np.float32)
    assert lay.laser_frame(fractions[0], out=out) is out
    np.testing.assert_allclose(out, expected[0], rtol=1e-6)
    frame = lay.laser_frame(np.array([0.5, np.nan, 1.0]))
    assert np.isnan(frame[1]) and np.isfinite(frame[[0, 2]]).all()
    with pytest.raises(ValueError, match="C-contiguous of shape"):
        lay.laser_frame(fractions[0], out=np.zeros(80, dtype=np.float32)[::2])


def test_log_spreads_the_near_ranges():
    lin, log = ObsLayout("laser", 1), ObsLayout("laser", 1, laser_scale="log")
    near = np.array([0.18, 0.30]) / 5.6  # touching an obstacle against a hand's breadth off
    far = np.array([4.0, 5.0]) / 5.6
    assert np.ptp(log.laser_frame(near)) > 5 * np.ptp(lin.laser_frame(near))
    assert np.ptp(log.laser_frame(far)) < np.ptp(lin.laser_frame(far))
    # below LOG_NEAR every range reads the same (a body's radius is 0.18 m)
    assert log.laser_frame(np.array([0.0, 0.01]))[0] == log.laser_frame(np.array([0.01]))[0]
    with pytest.raises(ValueError, match="laser_scale 'cubic'"):
        ObsLayout("laser", 1, laser_scale="cubic")


def test_the_env_encodes_and_the_controllers_decode_the_same_scan():
    """Same episode under both scales: the same motion, each frame the other's re-encoded,
    and OA (which reads metres back from the observation) chooses the same action."""
    envs = {}
    for scale in ("linear", "log"):
        cfg = load_config(None, ["sim.world=stage", f"sim.laser_scale={scale}"])
        envs[scale] = (TurtlebotEnv(config=cfg.sim), cfg)
    try:
        obs, ctls = {}, {}
        for scale, (env, cfg) in envs.items():
            obs[scale], _ = env.reset(seed=5, options={"goal": (3.0, -2.0), "yaw": 0.3})
            ctls[scale] = Controllers(env.layout, cfg.controllers, cfg.sim)
        lin, log = envs["linear"][0].layout, envs["log"][0].layout
        s = lin.sensor_size
        for _ in range(25):
            fractions = (obs["linear"][:s] + 0.5).astype(np.float64)
            np.testing.assert_allclose(obs["log"][:s], log.laser_frame(fractions), atol=1e-5)
            np.testing.assert_allclose(obs["log"][s:], obs["linear"][s:])
            a_lin = ctls["linear"].oa(obs["linear"], 0.3)
            np.testing.assert_allclose(ctls["log"].oa(obs["log"], 0.3), a_lin, atol=1e-4)
            infos = {}
            for scale, (env, _) in envs.items():
                obs[scale], _, term, trunc, infos[scale] = env.step(a_lin)
            assert infos["linear"]["pose"] == pytest.approx(infos["log"]["pose"])
            if term or trunc:
                break
        assert not np.allclose(obs["log"][:s], obs["linear"][:s])  # the scale did change them
    finally:
        for env, _ in envs.values():
            env.close()


def test_the_robot_frames_a_scan_as_the_sim_does():
    lay = ObsLayout("laser", 1, beams=4, laser_scale="log")
    ranges = np.array([0.2, 1.0, np.inf, 5.6])  # inf: no return, read as max range
    frame = scan_frame(Resampled(ranges, 4), lay)
    np.testing.assert_allclose(frame, lay.laser_frame(np.array([0.2, 1.0, 5.6, 5.6]) / 5.6))


def test_bad_scale_is_refused_and_old_policy_files_read_linear():
    with pytest.raises(ConfigError, match="laser_scale"):
        load_config(None, ["sim.laser_scale=sqrt"])
    sections = to_dict(load_config(None, ["sim.laser_scale=log"]))
    assert (
        config_from_metadata({CONFIG_KEY: json.dumps(sections)}, [], "f").sim.laser_scale == "log"
    )
    del sections["sim"]["laser_scale"]  # a policy file written before the field
    old = config_from_metadata({CONFIG_KEY: json.dumps(sections)}, [], "f")
    assert old.sim.laser_scale == "linear" != Config().sim.laser_scale  # log is the default
    assert load_config(None, preset_overrides("paper")).sim.laser_scale == "linear"
