"""PID (Eq. 2) and OA (Eq. 3) against values worked out by hand."""

import math

import numpy as np
import pytest

from sguide.common.config import ControllerConfig, SimConfig
from sguide.common.controllers import Controllers, clip_action, oa_action, oa_omega, pid_action
from sguide.common.obs import ObsLayout

SIM = SimConfig()
CTL = ControllerConfig()
W = math.pi / 3


def test_pid_is_proportional_inside_bounds():
    # goal 0.3 m ahead, 0.2 m to the left: a = [1·0.3, 1·0.2]
    np.testing.assert_allclose(pid_action(np.array([0.3, 0.2]), CTL, SIM), [0.3, 0.2], atol=1e-6)


def test_pid_gains_apply():
    ctl = ControllerConfig(kp=[0.5, 2.0])
    np.testing.assert_allclose(pid_action(np.array([0.6, -0.1]), ctl, SIM), [0.3, -0.2], atol=1e-6)


def test_pid_clips_to_action_bounds():
    # far goal behind-right: v clips up to v_min, ω to −π/3
    np.testing.assert_allclose(pid_action(np.array([-3.0, -4.0]), CTL, SIM), [0.05, -W], atol=1e-6)
    # far goal ahead-left: v to v_max, ω to +π/3
    np.testing.assert_allclose(pid_action(np.array([5.0, 2.0]), CTL, SIM), [0.5, W], atol=1e-6)


def _scan(n=40, far=5.6):
    return np.full(n, far), np.linspace(-math.radians(120), math.radians(120), n)


def test_oa_no_obstacle_within_beta_gives_zero_turn():
    ranges, angles = _scan()
    ranges[20] = 1.2  # exactly β is not "< β"
    assert oa_omega(ranges, angles, CTL, SIM) == 0.0


def test_oa_obstacle_left_turns_right_by_eq3():
    ranges, angles = _scan()
    ranges[25] = 0.6  # angle > 0 (left), central half covers beams 10..29
    expected = -W * abs(0.6 - 1.2) / 1.2  # = −π/6
    assert oa_omega(ranges, angles, CTL, SIM) == pytest.approx(expected)
    assert expected == pytest.approx(-math.pi / 6)


def test_oa_obstacle_right_turns_left():
    ranges, angles = _scan()
    ranges[12] = 0.9
    assert oa_omega(ranges, angles, CTL, SIM) == pytest.approx(W * 0.3 / 1.2)


def test_oa_ignores_beams_outside_central_half():
    ranges, angles = _scan()
    ranges[3] = 0.2  # far right, outside beams 10..29
    ranges[37] = 0.2
    assert oa_omega(ranges, angles, CTL, SIM) == 0.0


def test_oa_takes_nearest_and_policy_v():
    ranges, angles = _scan()
    ranges[14] = 1.0  # right
    ranges[24] = 0.3  # left, nearer → turn right
    a = oa_action(ranges, angles, 0.37, CTL, SIM)
    np.testing.assert_allclose(a, [0.37, -W * 0.9 / 1.2], atol=1e-6)


def test_clip_action():
    np.testing.assert_allclose(clip_action(np.array([9.0, -9.0]), SIM), [0.5, -W], atol=1e-6)


def test_controllers_decode_observation_layout():
    layout = ObsLayout(kind="laser", stack=3, beams=40)
    obs = np.zeros(layout.dim, dtype=np.float32)
    obs[: layout.sensor_size] = 0.5  # every beam at max range (5.6 m)
    newest = slice(2 * 40, 3 * 40)
    scan = np.full(40, 0.5, dtype=np.float32)
    scan[25] = 0.6 / 5.6 - 0.5  # 0.6 m on the left, in the newest scan only
    obs[newest] = scan
    obs[-2:] = [0.3, -0.2]
    c = Controllers(layout, CTL, SIM)
    cand = c.candidates(obs, np.array([0.25, 0.1]))
    np.testing.assert_allclose(cand[0], [0.25, 0.1], atol=1e-6)
    np.testing.assert_allclose(cand[1], [0.3, -0.2], atol=1e-6)
    np.testing.assert_allclose(cand[2], [0.25, -math.pi / 6], atol=1e-5)
