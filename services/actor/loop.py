"""The actor loop: observation source → controllers → stochastic switch → sink.

One loop serves every deployment: `sguide train` runs it in-process with a local sink and
weight source; `sguide actor` runs it with Zenoh ones; the observation source is the
pybullet env or a real robot behind the same Gymnasium-style `reset`/`step`.

Every `decision_every` env steps (1 Hz) the switch samples a controller from π^s(·|x_t);
the choice is held in between. DDPG's action carries Ornstein–Uhlenbeck noise; OA takes
DDPG's v (ddpg.noise_on = executed: the executed action carries the noise, whichever
controller proposed it; controllers.oa_speed = last_executed: OA takes the v executed on
the step before, as the authors' code does). The executed action, and which controller
produced it, go into the transition (the critic and actor learn from what was executed). Each episode's decisions and the
returns credited to them go out as a SwitchEpisode for REINFORCE.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from sguide.common.config import Config
from sguide.common.controllers import Controllers, clip_action
from sguide.common.interfaces import ObservationSource, TransitionSink, WeightSource
from sguide.common.obs import ObsLayout
from sguide.common.switch import choose
from sguide.common.types import CONTROLLERS, DDPG, SwitchEpisode, TransitionBatch
from sguide.services.actor.guidance import GuidanceSchedule, OrnsteinUhlenbeck


class ActorPolicy(Protocol):
    """What the loop needs of the policy copy (common.policy.Policy)."""

    def load(self, weights: dict[str, np.ndarray]) -> None: ...

    def act(self, obs: np.ndarray) -> np.ndarray: ...

    def switch_probs(self, obs: np.ndarray) -> np.ndarray: ...


class StepObserver(Protocol):
    """Optional per-step hook (the Rerun view): never blocks."""

    def __call__(self, event: str, **data: Any) -> None: ...


@dataclass
class EpisodeSummary:
    """What the loop reports when an episode ends."""

    episode: int
    steps: int
    episode_return: float
    event: str
    usage: np.ndarray  # share of the episode's env steps per controller executed
    env_step: int


@dataclass
class _Episode:
    decision_obs: list = field(default_factory=list)
    decisions: list = field(default_factory=list)
    decision_steps: list = field(default_factory=list)  # env step index within the episode
    rewards: list = field(default_factory=list)
    executed_counts: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.int64))


def credited_returns(
    rewards: np.ndarray, decision_steps: np.ndarray, gamma: float, kind: str
) -> np.ndarray:
    """The return R each switch decision is credited with.

    `episode` (the paper's Eq. 8): every decision gets the episode's discounted return
    Σ_t γ^t r_t. `to_go`: decision k gets Σ_{t ≥ t_k} γ^{t−t_k} r_t (same expectation of the
    gradient, less variance). `reverse_discounted` (the authors' code, DDPG_stochastic.py:
    142-143 with 223): every decision gets Σ_t γ^{T−1−t} r_t, the reach or crash reward at
    the end counting fully and the first step's least.
    """
    if kind == "reverse_discounted":
        total = 0.0
        for r in rewards:
            total = total * gamma + float(r)
        return np.full(len(decision_steps), total, dtype=np.float32)
    discounted = np.zeros(len(rewards) + 1)
    for t in range(len(rewards) - 1, -1, -1):
        discounted[t] = rewards[t] + gamma * discounted[t + 1]
    if kind == "episode":
        return np.full(len(decision_steps), discounted[0], dtype=np.float32)
    return discounted[np.asarray(decision_steps, dtype=np.int64)].astype(np.float32)


class ActorLoop:
    """Steps one observation source; never waits on the learner."""

    def __init__(
        self,
        env: ObservationSource,
        layout: ObsLayout,
        cfg: Config,
        policy: ActorPolicy,
        sink: TransitionSink,
        weights: WeightSource,
        seed: int,
        actor_id: int = 0,
        observer: StepObserver | None = None,
    ) -> None:
        self.env, self.layout, self.cfg = env, layout, cfg
        self.policy, self.sink, self.weights = policy, sink, weights
        self.actor_id = actor_id
        self.observer = observer
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        sim = cfg.sim
        self.controllers = Controllers(layout, cfg.controllers, sim)
        half_range = np.array([sim.v_max - sim.v_min, 2 * sim.w_max]) / 2
        self.noise = OrnsteinUhlenbeck(
            cfg.ddpg.ou_theta,
            cfg.ddpg.ou_sigma,
            half_range if cfg.ddpg.ou_scale == "half_range" else np.ones(2),
            self.rng,
        )
        self.noise_on_ddpg = cfg.ddpg.noise_on == "ddpg"
        self.oa_last_executed = cfg.controllers.oa_speed == "last_executed"
        self.draw_every_step = cfg.switch.turn_off_draw == "step"
        self.guidance = GuidanceSchedule(cfg.switch)
        self.active = np.array([name in cfg.switch.controllers for name in CONTROLLERS])
        self.version = -1
        self.env_step = 0
        self.episodes = 0
        self.poll_every = max(1, cfg.switch.decision_every)
        self._chunk: list[tuple] = []
        # The episode's last steps that are not transitions yet: each becomes one when
        # ddpg.n_step rewards after it are known, or when the episode ends.
        self._window: deque[tuple] = deque()
        self._obs: np.ndarray | None = None
        self._info: dict = {}
        self._ep = _Episode()
        self._decision = DDPG
        self._executed = DDPG
        self._held = 0
        self._last_action = np.zeros(2, dtype=np.float32)  # executed on the step before
        self.poll_weights()

    @property
    def transitions(self) -> int:
        """Transitions made so far: every env step but those still waiting for their n-step
        rewards (the actor paces itself by these, so that a wait never waits on them)."""
        return self.env_step - len(self._window)

    # -- weights ---------------------------------------------------------------------
    def poll_weights(self) -> bool:
        got = self.weights.poll(self.version)
        if got is None:
            return False
        version, weights = got
        self.policy.load(weights)
        self.version = version
        return True

    # -- episodes --------------------------------------------------------------------
    def _reset(self) -> None:
        episode_seed = int(self.rng.integers(2**31 - 1))
        self._obs, self._info = self.env.reset(seed=episode_seed)
        self._ep = _Episode()
        self._held = 0
        self._last_action = np.zeros(2, dtype=np.float32)  # at rest at an episode's start
        if self.cfg.ddpg.ou_reset == "episode":
            self.noise.reset()
        if self.observer:
            self.observer(
                "episode_start", actor=self.actor_id, episode=self.episodes, info=self._info
            )

    def _decide(self, obs: np.ndarray) -> None:
        probs = self.policy.switch_probs(obs) * self.active
        probs = probs / probs.sum()
        self._decision = choose(probs, self.cfg.switch.kind, self.rng)
        if not self.draw_every_step:
            self._executed = self._executable(self._decision)
        self._ep.decision_obs.append(obs)
        self._ep.decisions.append(self._decision)
        self._ep.decision_steps.append(len(self._ep.rewards))

    def _executable(self, decision: int) -> int:
        """`decision`, or DDPG where guidance is being turned off and the draw says so."""
        if decision != DDPG and self.rng.random() >= self.guidance.exec_probability(self.env_step):
            return DDPG  # guidance being turned off: heuristic choice not executed
        return decision

    def step(self) -> EpisodeSummary | None:
        """One env step; returns a summary when an episode ended on this step."""
        if self._obs is None:
            self._reset()
        obs = self._obs
        if self._held % self.cfg.switch.decision_every == 0:
            if self._held:
                self.guidance.record(
                    self._ep.decisions[-1], self.cfg.switch.decision_every, self.env_step
                )
            if self.env_step % self.poll_every == 0:
                self.poll_weights()
            self._decide(obs)
        if self.draw_every_step:
            self._executed = self._executable(self._decision)
        noise = self.noise()
        ddpg = self.policy.act(obs) + noise if self.noise_on_ddpg else self.policy.act(obs)
        # The env's guidance goal where it gives one (sim.goal_observation = path: the
        # controllers keep the straight line while the policy is shown the path).
        candidates = self.controllers.candidates(
            obs,
            ddpg,
            self._info.get("guidance_goal"),
            float(self._last_action[0]) if self.oa_last_executed else None,
        )
        action = candidates[self._executed]
        if not self.noise_on_ddpg:
            action = clip_action(action + noise, self.cfg.sim)
        self._last_action = action
        next_obs, reward, terminated, truncated, info = self.env.step(action)
        self._window.append((obs, action, float(reward), self._executed))
        if terminated or truncated:
            done = terminated or (truncated and self.cfg.sim.timeout_terminal)
            self._complete_window(next_obs, float(done))
        elif len(self._window) == self.cfg.ddpg.n_step:
            self._complete_oldest(next_obs, 0.0)
        self._ep.rewards.append(float(reward))
        self._ep.executed_counts[self._executed] += 1
        self._held += 1
        self.env_step += 1
        if self.observer:
            self.observer(
                "step", actor=self.actor_id, controller=self._executed, info=info, action=action
            )
        if len(self._chunk) >= self.cfg.actor.chunk:
            self.flush()
        self._obs, self._info = next_obs, info
        if terminated or truncated:
            return self._end_episode(info)
        return None

    def _end_episode(self, info: dict) -> EpisodeSummary:
        ep = self._ep
        self.guidance.record(
            ep.decisions[-1], (self._held - 1) % self.cfg.switch.decision_every + 1, self.env_step
        )
        self.flush()
        event = info.get("event") or "timeout"
        rewards = np.asarray(ep.rewards, dtype=np.float64)
        returns = credited_returns(
            rewards, np.asarray(ep.decision_steps), self.cfg.ddpg.gamma, self.cfg.switch.return_kind
        )
        episode = SwitchEpisode(
            obs=np.stack(ep.decision_obs).astype(np.float32),
            decision=np.asarray(ep.decisions, dtype=np.int8),
            ret=returns,
            episode_return=float(rewards.sum()),
            event=event,
        )
        self.sink.add_switch_episode(episode, self.version)
        usage = ep.executed_counts / max(1, ep.executed_counts.sum())
        summary = EpisodeSummary(
            self.episodes, len(rewards), float(rewards.sum()), event, usage, self.env_step
        )
        if self.observer:
            self.observer("episode_end", actor=self.actor_id, summary=summary, info=info)
        self.episodes += 1
        self._obs = None
        return summary

    def _complete_oldest(self, next_obs: np.ndarray, done: float) -> None:
        """The window's oldest step as a transition: its reward is the discounted sum of the
        window's m rewards, its next observation `next_obs` (ddpg.n_step steps on, or the
        episode's last), its discount gamma^m (the bootstrap from `next_obs`), 0 if done."""
        obs, action, _, controller = self._window[0]
        ret, discount = 0.0, 1.0
        for _, _, reward, _ in self._window:
            ret += discount * reward
            discount *= self.cfg.ddpg.gamma
        discount = 0.0 if done else discount
        self._chunk.append((obs, action, ret, next_obs, done, discount, controller))
        self._window.popleft()

    def _complete_window(self, next_obs: np.ndarray, done: float) -> None:
        """Every step still in the window as a transition ending at `next_obs`. A window cut
        short by a time-out sums fewer than n rewards and is bootstrapped with gamma to that
        many: the target of a time-out is exact."""
        while self._window:
            self._complete_oldest(next_obs, done)

    def flush(self, final: bool = False) -> None:
        """Hand the chunk's transitions to the sink. `final` (the actor stops): the steps
        still waiting for their n-step rewards go too, as if the episode timed out there."""
        if final and self._window:  # mid-episode: _obs is the window's last next observation
            self._complete_window(self._obs, 0.0)
        if not self._chunk:
            return
        obs, action, reward, next_obs, done, discount, ctl = zip(*self._chunk, strict=True)
        batch = TransitionBatch(
            obs=np.asarray(obs, dtype=np.float32),
            action=np.asarray(action, dtype=np.float32),
            reward=np.asarray(reward, dtype=np.float32),
            next_obs=np.asarray(next_obs, dtype=np.float32),
            done=np.asarray(done, dtype=np.float32),
            discount=np.asarray(discount, dtype=np.float32),
            controller=np.asarray(ctl, dtype=np.int8),
        )
        self._chunk = []
        self.sink.add_transitions(batch, self.version)
