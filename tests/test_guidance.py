"""The guidance turn-off schedule: monotone, reaches zero after the span, triggered by usage."""

import numpy as np

from sguide.common.config import SwitchConfig
from sguide.common.types import DDPG, OA, PID
from sguide.services.actor.guidance import GuidanceSchedule, OrnsteinUhlenbeck


def _feed(s: GuidanceSchedule, decisions, step0=0, hold=5):
    step = step0
    for d in decisions:
        step += hold
        s.record(d, hold, step)
    return step


def test_usage_window_shares_sum_to_one_and_slide():
    s = GuidanceSchedule(SwitchConfig(turn_off_window=100))
    step = _feed(s, [PID] * 20)  # 100 steps of PID
    np.testing.assert_allclose(s.usage(), [0, 1, 0])
    _feed(s, [DDPG] * 20, step0=step)  # window now all DDPG
    np.testing.assert_allclose(s.usage(), [1, 0, 0])
    assert s.usage().sum() == 1.0


def test_turn_off_starts_below_threshold_and_is_monotone_to_zero():
    cfg = SwitchConfig(
        turn_off="usage", turn_off_threshold=0.15, turn_off_window=100, turn_off_span=1000
    )
    s = GuidanceSchedule(cfg)
    step = _feed(s, [PID, OA, DDPG, DDPG] * 50)  # 50 % heuristic: no turn-off
    assert s.started_at is None and s.exec_probability(step) == 1.0
    step0 = step
    step = _feed(s, [DDPG] * 40, step0=step)  # heuristic share falls below 15 % during this
    assert s.started_at > step0 + 50  # not while the window still held the 50 % pattern
    assert s.started_at is not None and step - 200 < s.started_at <= step
    step = s.started_at
    probs = [s.exec_probability(t) for t in range(step, step + 1200, 10)]
    assert all(a >= b for a, b in zip(probs, probs[1:], strict=False))
    assert probs[0] == 1.0 and s.exec_probability(step + 1000) == 0.0 and probs[-1] == 0.0
    # usage rising again does not turn guidance back on
    _feed(s, [PID] * 100, step0=step + 1200)
    assert s.exec_probability(step + 1700) == 0.0


def test_fixed_and_never_schedules():
    s = GuidanceSchedule(SwitchConfig(turn_off="fixed", turn_off_step=500, turn_off_span=100))
    _feed(s, [PID] * 99)
    assert s.exec_probability(495) == 1.0
    _feed(s, [PID] * 2, step0=495)
    assert s.exec_probability(550) == 0.5 and s.exec_probability(600) == 0.0
    n = GuidanceSchedule(SwitchConfig(turn_off="never", turn_off_window=10))
    _feed(n, [DDPG] * 1000)
    assert n.exec_probability(10**6) == 1.0


def test_schedule_state_round_trip():
    s = GuidanceSchedule(SwitchConfig(turn_off="fixed", turn_off_step=10))
    _feed(s, [DDPG, PID, OA, DDPG])
    t = GuidanceSchedule(SwitchConfig(turn_off="fixed", turn_off_step=10))
    t.load_state(s.state())
    assert t.started_at == s.started_at == 10
    np.testing.assert_array_equal(t.usage(), s.usage())
    assert t.heuristic_share() == s.heuristic_share()


def test_ou_noise_is_mean_reverting_with_expected_spread():
    ou = OrnsteinUhlenbeck(0.2, 0.1, np.ones(2), np.random.default_rng(0))
    xs = np.array([ou() for _ in range(20000)])
    # stationary std of x_{t+1} = (1-θ)x_t + σε is σ/sqrt(1-(1-θ)^2) = 0.1/0.6
    np.testing.assert_allclose(xs[1000:].std(axis=0), 0.1 / 0.6, rtol=0.1)
    assert abs(xs[1000:].mean()) < 0.05
