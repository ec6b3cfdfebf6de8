"""`--preset authors`: each option that reproduces the authors' published code, on a real
short run where it acts (pybullet stage, the real actor loop, the real replay table), and
the preset itself: its overrides listed and applied in order, a later --set winning with a
warning, the defaults and the paper preset left as they were."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sguide.common.config import (
    PRESETS,
    Config,
    ConfigError,
    ControllerConfig,
    SimConfig,
    describe_presets,
    load_config,
    preset_conflicts,
    preset_overrides,
    to_dict,
)
from sguide.common.controllers import Controllers, oa_omega
from sguide.common.policy import Policy
from sguide.common.sim import TurtlebotEnv
from sguide.common.sim.resolve import resolve_world
from sguide.common.types import OA, PID, SwitchEpisode, TransitionBatch
from sguide.services.actor.guidance import OrnsteinUhlenbeck
from sguide.services.actor.loop import ActorLoop, credited_returns
from sguide.services.learner.learner import Learner
from sguide.services.replay.table import make_table
from sguide.services.robot_actor import NoNewWeights

W = math.pi / 3
SGUIDE = [sys.executable, "-m", "sguide.cli"]


class Collected:
    """A TransitionSink that keeps everything it is given."""

    def __init__(self) -> None:
        self.batches: list[TransitionBatch] = []
        self.episodes: list[SwitchEpisode] = []

    def add_transitions(self, batch: TransitionBatch, version: int) -> None:
        self.batches.append(batch)

    def add_switch_episode(self, episode: SwitchEpisode, version: int) -> None:
        self.episodes.append(episode)


class RewardLog:
    """The real env, with every step's reward and end written down."""

    def __init__(self, env: TurtlebotEnv) -> None:
        self.env, self.rewards, self.ends = env, [], []

    def reset(self, *, seed=None, options=None):
        self.rewards.append([])
        return self.env.reset(seed=seed, options=options)

    def step(self, action):
        out = self.env.step(action)
        self.rewards[-1].append(out[1])
        if out[2] or out[3]:
            self.ends.append(out[4]["event"])
        return out


def run_loop(cfg: Config, steps: int, seed: int = 3):
    """`steps` env steps of an untrained policy on stage under `cfg`; the sink, the reward
    log, the loop and each step's (executed controller, action)."""
    env = TurtlebotEnv(resolve_world("stage"), cfg.sim)
    policy = Policy(env.layout, cfg)
    policy.load(Learner(env.layout, cfg, seed=0).policy_weights())
    sink, log, executed = Collected(), RewardLog(env), []

    def observer(event, **data):
        if event == "step":
            executed.append((data["controller"], np.array(data["action"])))

    loop = ActorLoop(env, env.layout, cfg, policy, sink, NoNewWeights(), seed=seed)
    loop.env = log
    loop.observer = observer
    try:
        for _ in range(steps):
            loop.step()
        loop.flush()
    finally:
        env.close()
    return sink, log, loop, executed


# ----------------------------------------------------------------------------- returns


def test_the_reverse_discounted_return_on_a_hand_worked_episode():
    rewards = np.array([1.0, 2.0, 5.0])
    # Their ep_reward = ep_reward * gamma + r: ((1)*0.5 + 2)*0.5 + 5 = 6.25, for every decision.
    got = credited_returns(rewards, np.array([0, 2]), 0.5, "reverse_discounted")
    np.testing.assert_allclose(got, [6.25, 6.25])
    # Eq. 8 weights the first reward most: 1 + 0.5*2 + 0.25*5 = 3.25.
    np.testing.assert_allclose(credited_returns(rewards, np.array([0, 2]), 0.5, "episode"), 3.25)


def test_a_real_run_credits_every_decision_with_its_episode_s_reverse_discounted_sum():
    cfg = load_config(None, ["switch.return_kind=reverse_discounted", "sim.max_steps=30"])
    sink, log, _, _ = run_loop(cfg, 95)
    assert len(sink.episodes) >= 3
    for episode, rewards in zip(sink.episodes, log.rewards, strict=False):
        total = 0.0
        for r in rewards:
            total = total * cfg.ddpg.gamma + r
        assert len(episode.ret) == math.ceil(len(rewards) / cfg.switch.decision_every)
        np.testing.assert_allclose(episode.ret, total, rtol=1e-6)
        eq8 = credited_returns(np.array(rewards), np.array([0]), cfg.ddpg.gamma, "episode")[0]
        assert abs(total - eq8) > 1e-4  # not the paper's sum under another name


# ----------------------------------------------------------------------------- OA


def test_oa_drives_at_the_executed_v_held_across_a_switch_hold():
    # OA against DDPG only, half and half; noise on DDPG's action only, so that OA's v,
    # taken from the step before, stays what it was for as long as OA holds.
    base = [
        "switch.kind=uniform",
        "switch.controllers=ddpg,oa",
        "switch.order=ddpg,oa",
        "sim.max_steps=40",
    ]
    cfg = load_config(None, [*base, "controllers.oa_speed=last_executed"])
    _, log, _, executed = run_loop(cfg, 160)
    v_min = cfg.sim.v_min
    starts = np.cumsum([0] + [len(r) for r in log.rewards])[:-1]
    oa_steps = 0
    for i, (ctl, action) in enumerate(executed):
        if ctl != OA:
            continue
        oa_steps += 1
        before = v_min if i in starts else max(v_min, float(executed[i - 1][1][0]))
        assert action[0] == pytest.approx(before, abs=1e-6)  # 0 at a start, clipped to v_min
    assert oa_steps >= 30
    held = [i for i in range(1, len(executed)) if executed[i][0] == executed[i - 1][0] == OA]
    held = [i for i in held if i not in starts]
    assert len(held) >= 20 and all(executed[i][1][0] == executed[i - 1][1][0] for i in held)
    # The paper's OA takes DDPG's current noisy v: it changes within a hold.
    _, _, _, paper = run_loop(load_config(None, base), 160)
    within = [
        i
        for i in range(1, len(paper))
        if paper[i][0] == paper[i - 1][0] == OA and paper[i][1][0] != paper[i - 1][1][0]
    ]
    assert within


def test_the_authors_oa_omega_against_their_formula_by_hand():
    ranges = np.full(40, 5.6)
    angles = np.linspace(-math.radians(120), math.radians(120), 40)
    ranges[25] = 0.6  # left of centre, inside the central half
    theirs = ControllerConfig(oa_omega="authors_code")
    d = 0.6 - 0.19
    assert oa_omega(ranges, angles, theirs, SimConfig()) == pytest.approx(-W * (1.2 - d / 1.2))
    assert oa_omega(ranges, angles, ControllerConfig(), SimConfig()) == pytest.approx(-W * 0.5)
    ranges[25] = 1.3  # 1.3 - 0.19 = 1.11 < 1.2: theirs turns at 0.275 w_max, Eq. 3 not at all
    assert oa_omega(ranges, angles, theirs, SimConfig()) == pytest.approx(-W * (1.2 - 1.11 / 1.2))
    assert oa_omega(ranges, angles, ControllerConfig(), SimConfig()) == 0.0
    ranges[25] = 0.3  # 1.2 - 0.11/1.2 > 1: clipped to w_max
    assert oa_omega(ranges, angles, theirs, SimConfig()) == pytest.approx(-W)


# ----------------------------------------------------------------------------- noise


def test_their_ou_noise_is_absolute_and_not_reset_between_episodes():
    cfg = load_config(None, preset_overrides("authors"))
    assert cfg.ddpg.ou_theta == pytest.approx(0.2 * 0.1)
    assert cfg.ddpg.ou_sigma == pytest.approx(0.1 * math.sqrt(0.1))
    ou = OrnsteinUhlenbeck(
        cfg.ddpg.ou_theta, cfg.ddpg.ou_sigma, np.ones(2), np.random.default_rng(0)
    )
    x = np.array([ou() for _ in range(60000)])
    stationary = cfg.ddpg.ou_sigma / math.sqrt(1 - (1 - cfg.ddpg.ou_theta) ** 2)  # ~0.159
    np.testing.assert_allclose(x[5000:].std(axis=0), stationary, rtol=0.1)
    # ~50-step correlation: the lag-50 autocorrelation is (1 - theta)^50 ~ 0.36.
    a = x[5000:, 0]
    lag = np.corrcoef(a[:-50], a[50:])[0, 1]
    assert lag == pytest.approx(0.98**50, abs=0.08)

    for reset, kept in (("never", True), ("episode", False)):
        overrides = ["ddpg.ou_scale=absolute", f"ddpg.ou_reset={reset}", "sim.max_steps=12"]
        _, _, loop, _ = run_loop(load_config(None, overrides), 30)
        assert loop.episodes >= 2
        before = loop.noise.x.copy()
        assert np.abs(before).min() > 0
        loop.env = TurtlebotEnv(resolve_world("stage"), loop.cfg.sim)  # the next episode's
        loop._reset()
        loop.env.close()
        np.testing.assert_array_equal(loop.noise.x, before if kept else np.zeros(2))


def test_noise_on_executed_moves_pid_s_action_and_on_ddpg_leaves_it_exact():
    base = ["switch.kind=uniform", "switch.controllers=ddpg,pid", "ddpg.n_step=1"]
    for noise_on, exact in (("ddpg", True), ("executed", False)):
        cfg = load_config(None, [*base, f"ddpg.noise_on={noise_on}", "sim.max_steps=200"])
        sink, _, _, executed = run_loop(cfg, 60)
        env = TurtlebotEnv(resolve_world("stage"), cfg.sim)
        ctl = Controllers(env.layout, cfg.controllers, cfg.sim)
        env.close()
        batch = TransitionBatch.concat(sink.batches)
        pid_rows = [i for i, (c, _) in enumerate(executed) if c == PID]
        assert len(pid_rows) >= 10
        gaps = [np.abs(batch.action[i] - ctl.pid(batch.obs[i])).max() for i in pid_rows]
        assert (max(gaps) < 1e-6) == exact


# ----------------------------------------------------------------------------- turn-off


def test_the_turn_off_ramp_draws_every_step_when_asked():
    base = [
        "switch.kind=uniform",
        "switch.controllers=ddpg,pid",
        "switch.turn_off=fixed",
        "switch.turn_off_step=0",
        "switch.turn_off_span=400",  # heuristics executed with probability 1 -> 1/2
        "sim.max_steps=200",
    ]

    def mixed_holds(draw: str) -> int:
        cfg = load_config(None, [*base, f"switch.turn_off_draw={draw}"])
        _, log, _, executed = run_loop(cfg, 200)
        ctl, holds, at = [c for c, _ in executed], [], 0
        for n in (len(r) for r in log.rewards):  # a hold starts again with each episode
            holds += [ctl[k : min(k + 5, at + n)] for k in range(at, at + n, 5)]
            at += n
        assert at == 200
        return sum(1 for h in holds if len(set(h)) > 1)

    assert mixed_holds("decision") == 0  # the draw is held with the decision
    assert mixed_holds("step") > 0  # theirs: DDPG_stochastic.py:160-165 every step


# ----------------------------------------------------------------------------- episodes


def test_a_time_out_is_stored_as_terminal_when_asked():
    for terminal in (False, True):
        overrides = [f"sim.timeout_terminal={terminal}", "sim.max_steps=10", "ddpg.n_step=1"]
        cfg = load_config(None, overrides)
        cfg.sim.reach_distance = 1e-3  # no reach in 10 steps: every end a time-out or crash
        sink, log, _, _ = run_loop(cfg, 30)
        batch = TransitionBatch.concat(sink.batches)
        ends = np.cumsum([len(r) for r in log.rewards if r]) - 1
        timeouts = [e for e, ev in zip(ends, log.ends, strict=False) if ev == "timeout"]
        assert timeouts
        assert all(batch.done[e] == float(terminal) for e in timeouts)
        assert all(batch.discount[e] == (0.0 if terminal else cfg.ddpg.gamma) for e in timeouts)


def test_a_stall_crash_stops_the_robot_and_ends_after_two_stalled_steps():
    # Straight at the north bar (y in [1.0, 1.5]) from the origin.
    options = {"yaw": math.pi / 2, "goal": (3.0, -3.0)}
    contact = TurtlebotEnv(resolve_world("stage"), SimConfig())
    contact.reset(options=options)
    touched, terminated = 0, False
    while not terminated and touched < 50:
        _, r, terminated, _, info = contact.step([0.5, 0.0])
        touched += 1
    assert info["event"] == "crash"
    contact.close()

    env = TurtlebotEnv(resolve_world("stage"), SimConfig(crash="stall"))
    obs, _ = env.reset(options=options)
    poses, events, speeds = [], [], []
    for _ in range(50):
        obs, r, terminated, _, info = env.step([0.5, 0.0])
        poses.append(info["pose"])
        events.append(info["event"])
        speeds.append(obs[env.layout.sensor_size])
        if terminated:
            break
    # The move that touched under `contact` is refused: the robot stands, speed 0, and the
    # next refused step is the crash, R_crash.
    assert len(poses) == touched + 1 and events[-1] == "crash" and r == -5.0
    assert events[:-1] == [None] * touched
    np.testing.assert_allclose(poses[-1], poses[-2])
    np.testing.assert_allclose(poses[-2], poses[-3])
    assert speeds[-1] == 0.0 and speeds[-2] == 0.0 and speeds[-3] == 0.5
    env.close()


def test_stall_needs_kinematic_motion_and_no_margin():
    with pytest.raises(ValueError, match="sim.crash = stall needs kinematic motion"):
        TurtlebotEnv(resolve_world("stage"), SimConfig(crash="stall", motion="wheels"))
    with pytest.raises(ConfigError, match="takes no training margin"):
        load_config(None, ["sim.crash=stall", "sim.train_margin_per_speed=0.2"])


def test_start_heading_zero_and_the_world_s_random_heading():
    zero = TurtlebotEnv(resolve_world("stage"), SimConfig(start_heading="zero"))
    drawn = TurtlebotEnv(resolve_world("stage"), SimConfig())
    yaws_zero = [zero.reset(seed=s)[1]["pose"][2] for s in range(5)]
    yaws_drawn = [drawn.reset(seed=s)[1]["pose"][2] for s in range(5)]
    assert yaws_zero == [0.0] * 5 and len(set(yaws_drawn)) == 5
    # An evaluation goal set's heading still wins.
    assert zero.reset(seed=0, options={"yaw": 1.0})[1]["pose"][2] == pytest.approx(1.0)
    zero.close()
    drawn.close()


# ----------------------------------------------------------------------------- replay


def test_their_proportional_priorities_clip_and_beta_schedule():
    cfg = load_config(None, preset_overrides("authors"))
    table = make_table(cfg.replay, 4)
    n = 4
    batch = TransitionBatch(
        obs=np.zeros((n, 4), np.float32),
        action=np.zeros((n, 2), np.float32),
        reward=np.zeros(n, np.float32),
        next_obs=np.zeros((n, 4), np.float32),
        done=np.zeros(n, np.float32),
        discount=np.full(n, 0.99, np.float32),
        controller=np.zeros(n, np.int8),
    )
    table.insert(batch)
    td = np.array([0.0, 0.09, 0.5, 3.0])  # |delta|: the last is clipped to 1 with eps
    table.update_priorities(np.arange(n), table.store.keys[:n], td)
    # PrioritizedBuffer.py:108-110: min(|delta| + 0.01, 1) ** 0.6.
    mass = np.minimum(td + 0.01, 1.0) ** 0.6
    expected = mass / mass.sum()
    rng = np.random.default_rng(1)
    counts = np.zeros(n)
    betas = []
    for _ in range(700):
        betas.append(table.beta)
        counts += np.bincount(table.sample(32, rng).indices, minlength=n)
    np.testing.assert_allclose(counts / counts.sum(), expected, atol=0.01)
    # beta 0.4 + 0.001 per sample() call: 1 after 600 batches, then it stays.
    np.testing.assert_allclose(betas[:601], 0.4 + 0.001 * np.arange(601), atol=1e-9)
    assert betas[650] == 1.0
    # Without the clip (the defaults' proportional table) the large error dominates.
    plain = make_table(dataclasses.replace(cfg.replay, priority_clip=0.0), 4)
    plain.insert(batch)
    plain.update_priorities(np.arange(n), plain.store.keys[:n], td)
    p = plain.sample(4000, rng).indices
    assert np.mean(p == 3) > expected[3] + 0.1


# ----------------------------------------------------------------------------- the preset


def test_the_preset_s_overrides_are_listed_and_applied_in_order():
    authors = PRESETS["authors"]
    assert authors[: len(PRESETS["paper"])] == PRESETS["paper"]  # the paper's, then theirs
    text = describe_presets()
    line = next(li for li in text.splitlines() if li.strip().startswith("authors:"))
    assert line.split(":", 1)[1].split() == authors
    cfg = load_config(None, preset_overrides("authors"))
    # Applied in order: a key set twice keeps the later value (the paper's episode return
    # is replaced by their reverse-discounted one).
    assert "switch.return_kind=episode" in authors
    assert cfg.switch.return_kind == "reverse_discounted"
    for item in authors:
        key, value = item.split("=")
        section, field = key.split(".")
        last = [i for i in authors if i.startswith(key + "=")][-1].split("=")[1]
        got = getattr(getattr(cfg, section), field)
        want = load_config(None, [f"{key}={last}"])
        assert got == getattr(getattr(want, section), field), key


def test_a_set_over_a_preset_field_wins_with_one_warning_naming_both_values():
    later = ["replay.kind=rank", "replay.kind=rank", "train.steps=10", "sim.crash=stall"]
    warnings = preset_conflicts("authors", later)
    assert warnings == [
        "warning: --preset authors sets replay.kind=proportional; overridden to replay.kind=rank"
    ]
    cfg = load_config(None, preset_overrides("authors") + later)
    assert cfg.replay.kind == "rank"
    assert preset_conflicts(None, later) == []


def test_an_unknown_preset_lists_the_presets():
    with pytest.raises(ConfigError, match="unknown preset 'author'; presets: paper, authors"):
        preset_overrides("author")
    out = subprocess.run(
        [*SGUIDE, "train", "--preset", "author"], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 2
    assert "invalid choice: 'author'" in out.stderr and "'authors'" in out.stderr


def test_train_help_lists_what_the_preset_sets_and_a_conflict_warns(capsys):
    out = subprocess.run([*SGUIDE, "train", "--help"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0
    assert "authors: " + " ".join(PRESETS["authors"]) in " ".join(out.stdout.split())
    from sguide.services.train import build_parser, config_from_args

    args = build_parser().parse_args(["--preset", "authors", "--turn-off", "never"])
    cfg = config_from_args(args)
    assert cfg.switch.turn_off == "never"
    err = capsys.readouterr().err
    assert err.count("warning") == 1
    assert "--preset authors sets switch.turn_off=fixed; overridden to switch.turn_off=never" in err


def test_the_defaults_and_the_paper_preset_leave_every_new_option_off():
    new = {
        "sim.timeout_terminal": False,
        "sim.crash": "contact",
        "sim.start_heading": "world",
        "controllers.oa_speed": "policy",
        "controllers.oa_omega": "eq3",
        "ddpg.ou_scale": "half_range",
        "ddpg.ou_reset": "episode",
        "ddpg.noise_on": "ddpg",
        "switch.turn_off_draw": "decision",
        "replay.priority_clip": 0.0,
        "switch.arch": "mlp",
        "switch.baseline_activation": "relu",
        "switch.baseline_hidden": 0,
        "sim.laser_spacing": "even",
    }
    for overrides in ([], preset_overrides("paper")):
        sections = to_dict(load_config(None, overrides))
        for key, value in new.items():
            section, field = key.split(".")
            assert sections[section][field] == value, key


def test_the_figures_take_the_preset_and_a_named_experiment_refuses_it():
    from sguide.experiment import parse
    from sguide.runner import ExperimentError

    args, _ = parse(["fig3a", "--preset", "authors"])
    assert args.preset == "authors"
    assert parse(["fig3a"])[0].preset == "paper"
    with pytest.raises(ExperimentError, match="--preset is for the figures"):
        parse(["compare", "--preset", "authors"])


def test_the_defaults_and_the_paper_preset_are_what_they_were_before_it():
    # tests/data/configs-before-authors-preset.json: to_dict of the default and paper
    # configs written by the code before --preset authors (main at 4471139). Every field
    # there keeps its value; fields added since are checked above to be off.
    before = json.loads(
        (Path(__file__).parent / "data/configs-before-authors-preset.json").read_text()
    )
    for name in ("default", "paper"):
        now = to_dict(load_config(None, preset_overrides(name)))
        changed = [
            f"{s}.{k}: {v!r} -> {now[s].get(k)!r}"
            for s, table in before[name].items()
            for k, v in table.items()
            if now[s].get(k, "<gone>") != v
        ]
        assert changed == [], name


# ----------------------------------------------------------------------------- critic head


def _authors_learner(seed: int = 0):
    cfg = load_config(None, preset_overrides("authors"))
    env = TurtlebotEnv(resolve_world("stage"), cfg.sim)
    layout = env.layout
    env.close()
    return cfg, layout, Learner(layout, cfg, seed=seed)


def test_the_critic_head_switch_s_gradients_reach_the_critic_s_first_layer():
    import torch

    cfg, layout, learner = _authors_learner()
    assert learner.impl == "plain"  # auto: the fused update has no critic-head switch
    n = learner.nets
    assert n.switch.trunk is n.critic.fc0  # one layer, trained by both losses
    before = n.critic.fc0.weight.detach().clone()
    heads = {k: v.detach().clone() for k, v in n.switch.named_parameters() if "trunk" not in k}
    # A real episode's decisions and returns, from a short run under the preset.
    cfg_run = load_config(None, preset_overrides("authors") + ["sim.max_steps=30"])
    sink, _, _, _ = run_loop(cfg_run, 40)
    assert sink.episodes
    learner.update_switch(sink.episodes[:1])
    moved = (n.critic.fc0.weight.detach() - before).abs()
    assert moved.max() > 0  # REINFORCE (with b^c, b(x)) stepped the critic's layer
    assert all(
        not torch.equal(p.detach(), heads[k])
        for k, p in n.switch.named_parameters()
        if "trunk" not in k
    )
    # Its own Adam: the switch group's moments of the trunk are not the critic group's.
    state = learner.state_dict()
    assert state["optim.switch.trunk.weight.exp_avg"].abs().max() > 0
    assert state["optim.critic.fc0.weight.exp_avg"].abs().max() == 0  # no TD step yet
    torch.testing.assert_close(state["switch.trunk.weight"], state["critic.fc0.weight"])
    # The baseline is theirs: two sigmoid layers of 500.
    assert n.baseline.fc0.out_features == 500 and n.baseline.act is torch.sigmoid


def test_the_actors_numpy_switch_is_the_learner_s_critic_head_switch():
    import torch

    from sguide.common.switch import log_probs

    cfg, layout, learner = _authors_learner(seed=4)
    policy = Policy(layout, cfg)
    weights = learner.policy_weights()
    assert "switch.trunk.weight" in weights and "switch.fc0.weight" not in weights
    policy.load(weights)
    obs = np.random.default_rng(0).uniform(-0.5, 0.5, (6, layout.dim)).astype(np.float32)
    with torch.no_grad():
        lp = log_probs(learner.nets.switch(torch.from_numpy(obs)), learner.spec)
    np.testing.assert_allclose(policy.switch_probs(obs), lp.exp().numpy(), rtol=1e-5, atol=1e-6)


def test_the_critic_head_switch_refuses_the_fused_update():
    with pytest.raises(ConfigError, match="switch.arch = critic_head.* has no fused update"):
        load_config(None, preset_overrides("authors") + ["ddpg.impl=fused"])


# ----------------------------------------------------------------------------- laser


def test_their_laser_subsampling_leaves_a_gap_dead_ahead(tmp_path):
    from sguide.common.obs import authors_gap_angles

    deg = np.degrees(authors_gap_angles(40, 240.0, 660))
    # StageWorld.py:144-152: samples 0, 16, 33, ..., 313 and 345, ..., 642, 659 of 660.
    right = [int(k * 16.5) for k in range(20)]
    left = sorted(int(659 - k * 16.5) for k in range(20))
    assert right[-1] == 313 and left[0] == 345
    np.testing.assert_allclose(deg, -120 + np.array(right + left) * 240 / 659)
    assert deg[20] - deg[19] == pytest.approx(32 * 240 / 659)  # 11.7 degrees, not 6.2
    # A post 0.14 m wide, 1 m dead ahead: even beams (at +-3.1 degrees) see it, theirs not.
    world = tmp_path / "post.toml"
    world.write_text(
        'name = "post"\n[arena]\nsize = [8.0, 8.0]\n'
        "[[boxes]]\ncenter = [1.07, 0.0]\nsize = [0.14, 0.14]\n"
        "[start]\npose = [0.0, 0.0]\nyaw = 0.0\n[goals]\nexclude_center = 2.0\n"
        'clearance = 0.25\n[sensor]\nkind = "laser"\n'
    )
    seen = {}
    for spacing in ("even", "authors_gap"):
        env = TurtlebotEnv(str(world), SimConfig(laser_spacing=spacing))
        _, info = env.reset(seed=0)
        seen[spacing] = float(np.min(info["ranges"][18:22]))
        if spacing == "authors_gap":
            lay = env.layout
            np.testing.assert_array_equal(lay.beam_sectors(lay.beam_angles()), np.arange(40))
            assert lay.beam_sectors(np.array([0.0]))[0] == 20
        env.close()
    assert seen["even"] == pytest.approx(1.0, abs=0.02)
    assert seen["authors_gap"] > 3.0
    with pytest.raises(ConfigError, match="authors_gap takes an even sim.laser_beams"):
        load_config(None, ["sim.laser_spacing=authors_gap", "sim.laser_beams=41"])
