"""n-step transitions (ddpg.n_step): the actor loop's windows against its one-step ones,
on the same real pybullet trajectory, and the discount each carries."""

from __future__ import annotations

import numpy as np
import pytest

from sguide.common.config import Config
from sguide.common.policy import Policy
from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.resolve import resolve_world
from sguide.common.types import TransitionBatch
from sguide.services.actor.loop import ActorLoop
from sguide.services.learner.learner import Learner
from sguide.services.robot_actor import NoNewWeights

GAMMA = 0.9  # far from 1, so that a wrong power of it shows


class Collected:
    """A TransitionSink that keeps everything it is given."""

    def __init__(self) -> None:
        self.batches: list[TransitionBatch] = []

    def add_transitions(self, batch: TransitionBatch, version: int) -> None:
        self.batches.append(batch)

    def add_switch_episode(self, episode, version: int) -> None:
        pass

    def all(self) -> TransitionBatch:
        return TransitionBatch.concat(self.batches)


def run(n_step: int, steps: int) -> tuple[TransitionBatch, list[int], list[str], ActorLoop]:
    """`steps` env steps of an untrained policy on stage; the transitions, the step index
    after which each episode ended and how, and the loop (not flushed finally)."""
    cfg = Config()
    cfg.ddpg.gamma, cfg.ddpg.n_step = GAMMA, n_step
    cfg.sim.max_steps = 15  # short episodes: many ends, time-outs among them
    cfg.sim.reach_distance = 2.0  # and reaches: terminal ends
    cfg.actor.chunk = 7  # windows must carry across chunk boundaries
    env = TurtlebotEnv(resolve_world("stage"), cfg.sim)
    policy = Policy(env.layout, cfg)
    policy.load(Learner(env.layout, cfg, seed=0).policy_weights())
    sink = Collected()
    loop = ActorLoop(env, env.layout, cfg, policy, sink, NoNewWeights(), seed=3)
    ends, events = [], []
    try:
        for i in range(steps):
            summary = loop.step()
            if summary is not None:
                ends.append(i)
                events.append(summary.event)
        loop.flush()
    finally:
        env.close()
    return sink.all(), ends, events, loop


@pytest.mark.parametrize("n", [2, 3])
def test_n_step_transitions_sum_the_next_n_rewards_and_bootstrap_n_steps_on(n):
    steps = 150
    one, ends, events, _ = run(1, steps)
    many, ends_n, _, loop = run(n, steps)
    assert ends == ends_n  # n_step changes what is stored, not how the robot acts
    assert "timeout" in events and len(set(events)) >= 2
    assert one.size == steps
    # Steps of the unfinished last episode wait for their rewards; the rest are out.
    assert many.size == steps - min(n - 1, steps - 1 - ends[-1])
    assert loop.transitions == many.size  # what the actor paces itself by
    end_of = np.searchsorted(ends, np.arange(steps))  # each step's episode, by its end index
    cut = np.zeros(many.size, bool)
    for i in range(many.size):
        last = min(i + n - 1, ends[end_of[i]] if end_of[i] < len(ends) else steps)
        window = np.arange(i, last + 1)
        np.testing.assert_array_equal(many.obs[i], one.obs[i])
        np.testing.assert_array_equal(many.action[i], one.action[i])
        assert many.controller[i] == one.controller[i]
        expected = np.sum(one.reward[window].astype(np.float64) * GAMMA ** (window - i))
        assert many.reward[i] == pytest.approx(expected, rel=1e-5, abs=1e-6)
        np.testing.assert_array_equal(many.next_obs[i], one.next_obs[last])
        assert many.done[i] == one.done[last]  # terminal only where the window reaches it
        # Its own bootstrap: gamma to the rewards it sums (fewer than n where a time-out cut
        # the window: exact, not gamma^n), none past a terminal state.
        discount = 0.0 if many.done[i] else GAMMA ** len(window)
        assert many.discount[i] == pytest.approx(discount, rel=1e-6)
        cut[i] = len(window) < n and not many.done[i]
    assert any(many.done) and not all(many.done)
    assert cut.any()  # time-outs cut windows short: their discounts are gamma^1 .. gamma^(n-1)


def test_a_final_flush_hands_over_the_steps_still_waiting():
    steps = 150
    one, _, _, _ = run(1, steps)
    many, _, _, loop = run(3, steps)
    loop.flush(final=True)
    rest = loop.sink.all()
    assert rest.size == steps
    # The last step's window was cut by the stop: it sums only its own reward.
    assert rest.reward[-1] == pytest.approx(one.reward[-1], abs=1e-6)
    np.testing.assert_array_equal(rest.next_obs[-1], one.next_obs[-1])
    assert rest.done[-1] == 0.0
    assert rest.discount[-1] == pytest.approx(GAMMA)  # bootstrapped one step on
