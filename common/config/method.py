"""The method's sections: the simulated robot and its reward, the guiding controllers, DDPG,
the stochastic switch, the replay table and `sguide train`'s run settings.

Every constant of the method is a field here, never a literal in code. The choice lists
(`SWITCH_KINDS`, `WORLD_KINDS`, ...) are the only copies: code that needs one imports it
or reads a field's with `choices_of`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from sguide.common.config.fields import (
    at_least,
    in_range,
    n_numbers,
    non_negative,
    one_of,
    positive,
)
from sguide.common.config.fields import config_field as _f
from sguide.common.types import CONTROLLERS

LASER_SCALES = ("linear", "log")  # sim.laser_scale (common/obs.py ObsLayout.laser_frame)
BEAM_SPACINGS = ("even", "authors_gap")  # sim.laser_spacing (common/obs.py ObsLayout.beam_angles)
SWITCH_KINDS = ("stick-breaking", "softmax", "uniform", "argmax", "fixed")
# The kinds of generated world (common/sim/worldgen.py): the four room-like ones, and fields
# of small clutter alone or in rooms and aisles.
CLASSIC_WORLD_KINDS = ("boxes", "rooms", "corridor", "aisles")
FIELD_WORLD_KINDS = ("field", "field-rooms", "field-aisles")
WORLD_KINDS = CLASSIC_WORLD_KINDS + FIELD_WORLD_KINDS


def controller_names(value: Any) -> str | None:
    bad = [n for n in value if n not in CONTROLLERS]
    if bad or len(set(value)) != len(value):
        return f"names must be distinct, from {', '.join(CONTROLLERS)}"
    return None


def controllers_in_play(value: Any) -> str | None:
    return controller_names(value) or (None if "ddpg" in value else "must include ddpg")


def shares(value: Any) -> str | None:
    for v in value:
        try:
            if not 0.0 < float(v) <= 1.0:
                return "must be numbers in (0, 1]"
        except (TypeError, ValueError):
            return "must be numbers in (0, 1]"
    return None


def world_kinds(value: Any) -> str | None:
    bad = [k for k in value if k not in WORLD_KINDS]
    if not value or bad or len(set(value)) != len(value):
        return f"must be one or more distinct of {', '.join(WORLD_KINDS)}"
    return None


# ----------------------------------------------------------------------------- simulation


@dataclass
class SimConfig:
    """The simulated Turtlebot 2, its sensors, the episode rules and the reward (Eq. 1)."""

    world: str = _f(
        "stage",
        "Shipped world name (a file of common/sim/worlds/, listed by `sguide train --help`), "
        "path to a world TOML file, or random (generated worlds, a new one every world_every "
        "episodes).",
    )
    motion: str = _f(
        "auto",
        "kinematic | wheels | auto (kinematic for laser worlds, wheels for depth).",
        check=one_of("auto", "kinematic", "wheels"),
    )
    control_dt: float = _f(0.2, "Seconds of sim time per env step (5 Hz control).", check=positive)
    physics_hz: float = _f(
        50.0,
        "pybullet physics rate in wheels mode (substeps = control_dt*physics_hz).",
        check=positive,
    )
    max_steps: int = _f(
        200,
        "Episode time-out in env steps (not terminal for bootstrapping unless "
        "sim.timeout_terminal).",
        check=positive,
    )
    timeout_terminal: bool = _f(
        False,
        "Store a time-out's last transitions as terminal (done, no bootstrap), as the "
        "authors' code does (DDPG_stochastic.py:147,216 with StageWorld.py:247-253). False: "
        "a time-out is bootstrapped (it is not the end of the task).",
    )
    crash: str = _f(
        "contact",
        "What a crash is: contact (a step that ends touching an obstacle: the paper's "
        "'collides') | stall (the authors' code, StageWorld.py:225-246: a move that would "
        "touch is not made, the robot stands with speed 0; sim.stall_steps such steps in a "
        "row with a laser range below sim.stall_range are a crash). Kinematic motion only.",
        check=one_of("contact", "stall"),
    )
    stall_steps: int = _f(
        2, "sim.crash = stall: stalled steps in a row that make a crash.", check=positive
    )
    stall_range: float = _f(
        0.4,
        "sim.crash = stall: a stall counts only while the nearest laser range is below this, m.",
        check=positive,
    )
    start_heading: str = _f(
        "world",
        "Training episodes' start heading: world (the world file's yaw, else uniform: the "
        "paper's 'random heading') | zero (always 0, as the authors' Stage world resets "
        "to: worlds/Obstacles.world:70). Evaluation goal sets keep their own headings.",
        check=one_of("world", "zero"),
    )
    v_min: float = _f(0.05, "Minimum linear velocity command, m/s.", check=non_negative)
    v_max: float = _f(0.5, "Maximum linear velocity command, m/s.", check=positive)
    w_max: float = _f(math.pi / 3, "Maximum |angular velocity| command, rad/s.", check=positive)
    reach_distance: float = _f(
        0.3, "Goal counts as reached when the distance falls below this, m.", check=positive
    )
    reach_reward: float = _f(5.0, "R_reach of Eq. 1.")
    crash_reward: float = _f(-5.0, "R_crash of Eq. 1.")
    time_penalty: float = _f(0.01, "C of Eq. 1: constant per-step penalty.")
    train_crash_margin: float = _f(
        0.0,
        "Train as if the robot were this much wider, m: in the actors' envs a step that ends "
        "within this distance of an obstacle is a crash (R_crash, episode over). Evaluation "
        "and the real robot count only contact. 0.05 by default with sim.world = random "
        "(RANDOM_WORLD_DEFAULTS).",
        check=in_range(0.0, 1.0, hi_open=True),
        why="The policy learns to keep that clearance. On generated worlds a 5 cm margin wins "
        "back what the longer horizon of ddpg.gamma = 0.995 cost in crashes at corners "
        '(RESULTS.md, "A longer horizon with a clearance margin").',
    )
    train_margin_per_speed: float = _f(
        0.0,
        "Train with a crash margin that grows with speed: sim.train_crash_margin plus this many "
        "seconds x the step's forward speed command, m. 0: a fixed margin (0.2 by default with "
        "sim.world = random: RANDOM_WORLD_DEFAULTS). Evaluation and the real robot count only "
        "contact.",
        check=in_range(0.0, 2.0),
        why="The policy learns to slow down where it passes close to obstacles. In fields of "
        "small obstacles the crashes left were side-swipes at full speed: a margin growing by "
        "0.2 s x the forward speed halved them without making the robot timid in open rooms "
        '(RESULTS.md, "Clutter").',
    )
    progress_distance: str = _f(
        "euclidean",
        "The distance to the goal whose decrease Eq. 1 rewards: euclidean (the straight line, "
        "the paper's) or geodesic (the shortest path around the obstacles on the world's "
        "5 cm occupancy grid). The observation's goal vector is the straight line either way.",
        check=one_of("euclidean", "geodesic"),
        why="Geodesic: a detour through a doorway earns reward, driving into the wall in front "
        "of the goal does not.",
    )
    progress_gamma: float = _f(
        1.0,
        "gamma_p of Eq. 1's progress term, to_go_before - gamma_p to_go (common/reward.py): 1 "
        "is the paper's plain difference.",
        check=in_range(0.0, 1.0),
        why="Set to the learner's ddpg.gamma it makes the term potential-based shaping (Ng et "
        "al. 1999), under which a detour that comes back costs only its time (the plain "
        "difference also charges (1 - gamma) x the distance on every step).",
    )
    goal_observation: str = _f(
        "straight",
        "What the observation's goal vector shows: straight (the goal itself, in the robot's "
        "frame: the paper's) or path (the world's map is known: the vector points at the "
        "farthest point of a planned path to the goal that the robot can drive to in a "
        "straight line, and is as long as the shortest path). The guiding controllers keep "
        "the straight line. Simulation only: a real robot has no map.",
        check=one_of("straight", "path"),
        why="path is the carrot a navigation stack's global planner gives its local planner. "
        "The controllers keep the straight line because, shown the path, the P-controller "
        "alone reaches nearly every goal and the switch gives it every decision, so DDPG "
        "never acts (RESULTS.md).",
    )
    laser_beams: int = _f(40, "Laser beams per scan.", check=at_least(2))
    laser_fov_deg: float = _f(
        240.0, "Laser field of view, degrees, centred on the heading.", check=positive
    )
    laser_range: float = _f(5.6, "Laser maximum range, m.", check=positive)
    laser_spacing: str = _f(
        "even",
        "How the laser's beams spread over sim.laser_fov_deg: even | authors_gap (the "
        "authors' StageWorld.py:135-153 subsampling of a sim.laser_raw_samples-sample scan: "
        "half the beams from each end inward, every raw_samples/beams samples, leaving a "
        "wider gap around dead ahead; an even number of beams).",
        check=one_of(*BEAM_SPACINGS),
    )
    laser_raw_samples: int = _f(
        660,
        "sim.laser_spacing = authors_gap: samples of the scan it subsamples (their "
        "worlds/Obstacles.world:12), spread evenly over the field of view.",
        check=at_least(2),
    )
    laser_rays: int = _f(
        1,
        "Rays cast per laser beam, spread over the beam's sector; the beam reads the nearest "
        "return (common/obs.py beam_sectors). 1: one ray at the beam's angle (the paper's); 6 "
        "by default with sim.world = random (RANDOM_WORLD_DEFAULTS). A policy file or "
        "checkpoint written before this field reads as 1.",
        check=in_range(1, 64),
        why="The nearest return per sector is how the robot path reduces a real scan's "
        "samples. One ray misses a post narrower than the beam spacing, and posts and legs "
        "are what generated clutter is made of. On the named worlds one ray stays the "
        "default: on stage six rays left 1 of 8 seeds standing still for good (RESULTS.md, "
        '"Stage with the sector laser").',
    )
    laser_scale: str = _f(
        "log",
        "How the observation encodes each laser range: log (log(d/0.1 m) / log(range/0.1 m) "
        "- 0.5; common/obs.py) | linear (d/range - 0.5, the paper's; --preset paper). A "
        "policy file or checkpoint written before this field reads as linear "
        "(MEANT_BEFORE_THE_FIELD).",
        check=one_of(*LASER_SCALES),
        why="log gives near ranges, where a crash is decided, more of the input.",
    )
    stack: int = _f(
        3, "Number of most recent scans or depth frames stacked in the observation.", check=positive
    )
    trail: int = _f(
        0,
        "Laser worlds: past positions in the observation, after the goal: where the robot was "
        "trail_every, 2 x trail_every, ... env steps ago, in its frame now (odometry; "
        "common/obs.py Trail). 0: none, the paper's.",
        check=in_range(0, 32),
    )
    trail_every: int = _f(10, "Env steps between two positions of sim.trail.", check=positive)
    depth_width: int = _f(80, "Depth image width, pixels.", check=positive)
    depth_height: int = _f(60, "Depth image height, pixels.", check=positive)
    depth_fov_deg: float = _f(58.0, "Depth camera horizontal field of view, degrees (Kinect-like).")
    depth_range: float = _f(
        5.0, "Depth camera far clip, m; depth is scaled d/range.", check=positive
    )
    max_wheel_accel: float = _f(1.0, "Wheels mode: linear acceleration limit of the base, m/s^2.")
    max_wheel_angular_accel: float = _f(3.0, "Wheels mode: angular acceleration limit, rad/s^2.")
    laser_height: float = _f(
        0.2, "Laser scan plane above the floor, m (above the 0.125 m base top).", check=positive
    )
    camera_height: float = _f(
        0.3, "Depth camera height above the floor, m (looks straight ahead).", check=positive
    )
    camera_near: float = _f(0.05, "Depth camera near clip, m.", check=positive)
    world_every: int = _f(
        5,
        "world = random: episodes on one generated world before the actor's env draws the next.",
        check=positive,
    )
    world_kinds: list = _f(
        list(WORLD_KINDS),
        "world = random: the kinds of generated world drawn (each world's kind uniform among "
        "them; common/sim/worldgen.py): boxes, rooms, corridor, aisles, and field (many small "
        "obstacles, mostly crossed from one side to the other), field-rooms, field-aisles "
        "(rooms or aisles cluttered with them). The evaluator's validation worlds are drawn "
        "from the same kinds.",
        check=world_kinds,
    )
    realism: str = _f(
        "auto",
        "Sim-to-real realism (the laser_* noise and the action_latency / wheel_* fields below): "
        "on | off | auto (on for world = random, off for named worlds and files).",
        check=one_of("auto", "on", "off"),
    )
    laser_noise_std: float = _f(
        0.01,
        "Realism: Gaussian noise on each laser range that hit something, std in m.",
        check=non_negative,
    )
    laser_no_return: float = _f(
        0.01,
        "Realism: chance a beam returns nothing (scan reads inf, REP-117; the observation "
        "reads it as max range).",
        check=in_range(0.0, 1.0),
    )
    laser_invalid: float = _f(
        0.005,
        "Realism: chance a beam reads invalid (scan reads NaN, REP-117; the observation "
        "interpolates it from the nearest valid beams).",
        check=in_range(0.0, 1.0),
    )
    action_latency: float = _f(
        1.0,
        "Realism: each episode's command latency is drawn uniform in [0, this] control "
        "steps; until it passes, the previous command drives the base.",
        check=in_range(0.0, 1.0),
    )
    wheel_gain_std: float = _f(
        0.05,
        "Realism: velocity tracking error, per wheel and episode: wheel speed x (1 + N(0, this)).",
        check=in_range(0.0, 0.5),
    )
    wheel_slip_std: float = _f(
        0.03,
        "Realism: wheel slip, per wheel and step: wheel speed x (1 + N(0, this)).",
        check=in_range(0.0, 0.5),
    )


# ----------------------------------------------------------------------------- method


@dataclass
class ControllerConfig:
    """The heuristic controllers: PID (Eq. 2) and OA (Eq. 3)."""

    kp: list = _f(
        [1.0, 1.0], "K_p of the P-controller: gains on [x_local, y_local].", check=n_numbers(2)
    )
    oa_beta: float = _f(1.2, "OA safety distance beta, m.", check=positive)
    oa_beam_fraction: float = _f(
        0.5,
        "OA looks at this central fraction of the beams.",
        check=in_range(0.0, 1.0, lo_open=True),
    )
    oa_alone_v: float = _f(
        0.4,
        "OA proposes only ω (its v is DDPG's); alone (sguide eval --controller oa) it drives at this v, m/s.",
    )
    oa_speed: str = _f(
        "policy",
        "OA's forward speed in training: policy (DDPG's current v, with its noise: the paper's "
        "'a^v is provided by the DDPG controller') | last_executed (the v executed on the "
        "step before, 0 at an episode's start, as the authors' code: DDPG_stochastic.py:174 "
        "passes the last executed action to StageWorld.py:418).",
        check=one_of("policy", "last_executed"),
    )
    oa_omega: str = _f(
        "eq3",
        "OA's ω: eq3 (ω_max·|d_o − β|/β, the paper's Eq. 3) | authors_code (the authors' "
        "StageWorld.py:414-428: ω_max·(β − d/β) with d the nearest range less "
        "controllers.oa_range_offset, clipped to ω_max: an operator-precedence slip that "
        "turns at 0.2·ω_max just inside β and at full ω_max below ~0.43 m).",
        check=one_of("eq3", "authors_code"),
    )
    oa_range_offset: float = _f(
        0.19,
        "controllers.oa_omega = authors_code: metres subtracted from every range before OA "
        "reads it (StageWorld.py:414).",
        check=non_negative,
    )


@dataclass
class DDPGConfig:
    """DDPG networks and optimisation (Lillicrap et al.; paper §3.1). The defaults add TD3's
    twin critics and target smoothing (no policy delay), 3-step critic targets, and deploy a
    Polyak-averaged actor: measured over 5 seeds in RESULTS.md; `--preset paper` turns them
    off."""

    hidden: int = _f(
        100,
        "Units in each hidden layer of actor and critic (256 by default with sim.world = "
        "random: see RANDOM_WORLD_DEFAULTS).",
        check=positive,
        why="Varied worlds need a larger network: 256 units gave 0.90 held-out success over 3 "
        'seeds against 0.86 with 100 (RESULTS.md, "Randomised training worlds").',
    )
    lr_actor: float = _f(1e-4, "Actor learning rate.")
    lr_critic: float = _f(1e-3, "Critic learning rate.")
    gamma: float = _f(
        0.99,
        "Discount factor (0.995 by default with sim.world = random: see RANDOM_WORLD_DEFAULTS).",
        check=in_range(0.0, 1.0, lo_open=True),
        why="On generated worlds goals rooms away take 30-40 s of driving: 0.995 looks twice "
        'as far as 0.99 (RESULTS.md, "A longer horizon with a clearance margin").',
    )
    n_step: int = _f(
        3,
        "Rewards summed into each replayed transition: r_t + gamma r_t+1 + ... over n env "
        "steps, bootstrapped with gamma^n from the observation n steps on (an episode's last "
        "transitions sum what is left of it, m < n rewards: bootstrapped with gamma^m after "
        "a time-out, not at all after a reach or crash; each transition carries its "
        "discount). --preset paper sets 1.",
        check=in_range(1, 50),
        why="3 measured better than the paper's 1 (RESULTS.md).",
    )
    tau: float = _f(0.001, "Soft target update rate.", check=in_range(0.0, 1.0, lo_open=True))
    batch_size: int = _f(32, "Transitions per update.", check=positive)
    ou_theta: float = _f(
        0.2, "Ornstein-Uhlenbeck exploration noise theta (per env step: x -= theta x)."
    )
    ou_sigma: float = _f(
        0.1, "Ornstein-Uhlenbeck exploration noise sigma (per env step, in ddpg.ou_scale units)."
    )
    ou_scale: str = _f(
        "half_range",
        "Units of the OU noise: half_range (x times each action's half-range) | absolute "
        "(m/s and rad/s as they are: the authors' noise.py with DDPG_stochastic.py:24-26, "
        "theta·Δ = 0.02, sigma·√Δ = 0.0316).",
        check=one_of("half_range", "absolute"),
    )
    ou_reset: str = _f(
        "episode",
        "When the OU noise returns to 0: episode (every reset) | never (the authors' code: "
        "DDPG_stochastic.py:99 sets it once).",
        check=one_of("episode", "never"),
    )
    noise_on: str = _f(
        "ddpg",
        "Which action carries the OU noise: ddpg (DDPG's, before the switch picks; OA's v "
        "then is DDPG's noisy v) | executed (whichever controller's action is executed, "
        "PID's and OA's too: the authors' DDPG_stochastic.py:177-180).",
        check=one_of("ddpg", "executed"),
    )
    critic_weight_decay: float = _f(0.0, "L2 weight decay of the critic.")
    twin_critic: bool = _f(
        True,
        "TD3's clipped double-Q: a second critic, and the target is the smaller of the two "
        "target critics' values (Fujimoto et al. 2018). Priorities come from the first critic.",
    )
    target_noise: float = _f(
        0.2,
        "TD3's target policy smoothing: std of the Gaussian noise on the target action, as a "
        "fraction of each action's half-range (0 = off).",
        check=in_range(0.0, 1.0),
    )
    target_noise_clip: float = _f(
        0.5,
        "The target noise is clipped to this many half-ranges of each action.",
        check=in_range(0.0, 1.0, lo_open=True),
    )
    actor_every: int = _f(
        1,
        "Actor and target updates every this many critic updates (TD3's policy delay is 2).",
        check=positive,
        why="1 measured better here with the averaged actor (RESULTS.md).",
    )
    policy_average: float = _f(
        0.0002,
        "Rate (per actor update) of a Polyak average of the actor and perception kept beside "
        "them: the evaluator and the policy files use that average, actors explore with the "
        "online actor (0 = deploy the actor itself, as in the paper).",
        check=in_range(0.0, 1.0),
    )
    impl: str = _f(
        "auto",
        "Learner update: fused (hand-written backward, laser only, CPU only) | plain (autograd) "
        "| auto (fused for laser worlds on the CPU, else plain).",
        check=one_of("auto", "fused", "plain"),
    )

    @property
    def bootstrap_gamma(self) -> float:
        """gamma ** n_step: the bootstrap discount of a whole n-step window, and what a
        transition stored before transitions carried their own discount meant."""
        return self.gamma**self.n_step


@dataclass
class SwitchConfig:
    """The stochastic switch (Eq. 5-6), REINFORCE (Eq. 7-9) and the guidance turn-off."""

    kind: str = _f(
        "stick-breaking",
        "stick-breaking | softmax | uniform | argmax | fixed (switch.shares, nothing learned).",
        check=one_of(*SWITCH_KINDS),
    )
    shares: list = _f(
        [],
        "Switch kind fixed: each controller's probability, in switch.controllers' order "
        "(summing to 1), e.g. 0.75,0.125,0.125.",
        check=shares,
        why="An experiment's control: a controller's share of the decisions held where a "
        "learned switch would move it.",
    )
    order: list = _f(
        ["ddpg", "pid", "oa"],
        "Stick-breaking order of the controllers (first gets eta_1).",
        check=controller_names,
    )
    controllers: list = _f(
        ["ddpg", "pid", "oa"],
        "Controllers the switch chooses among; must include ddpg.",
        check=controllers_in_play,
    )
    decision_every: int = _f(
        5, "Env steps between switch decisions (5 = 1 Hz at 5 Hz control).", check=positive
    )
    hidden: int = _f(100, "Hidden units of the switch and baseline networks.", check=positive)
    arch: str = _f(
        "mlp",
        "The switch network: mlp (its own two-hidden-layer MLP on the features, "
        "switch.hidden units) | critic_head (the authors' critic.py:249-268: dueling heads of "
        "ddpg.hidden/2 units each on the critic's first hidden layer, whose weights REINFORCE "
        "trains too, with the switch's own Adam; ddpg.impl plain).",
        check=one_of("mlp", "critic_head"),
    )
    baseline_activation: str = _f(
        "relu",
        "Hidden activation of b(x): relu | sigmoid (the authors' critic.py:22-32; ddpg.impl "
        "plain).",
        check=one_of("relu", "sigmoid"),
    )
    baseline_hidden: int = _f(
        0,
        "Hidden units of each of b(x)'s two layers (0: switch.hidden; the authors' 500).",
        check=non_negative,
    )
    lr: float = _f(1e-3, "Switch learning rate.")
    lr_baseline: float = _f(1e-3, "Learning rate of b(x) and the centring constant b^c.")
    control_variates: bool = _f(True, "Use b^c and b(x) (Eq. 9); False is the no-CV variant.")
    centring: str = _f(
        "learned",
        "How b^c is fitted: learned (a scalar trained on Eq. 9's square) | moving-average.",
        check=one_of("learned", "moving-average"),
    )
    centring_decay: float = _f(
        0.99,
        "Moving-average b^c: b^c <- decay*b^c + (1-decay)*mean(R - b(x)).",
        check=in_range(0.0, 1.0, hi_open=True),
    )
    episodes_per_update: int = _f(1, "Switch episodes per REINFORCE update.", check=positive)
    return_kind: str = _f(
        "to_go",
        "to_go (decision k is credited with the discounted return from its step on) | episode "
        "(Eq. 8 as written: every decision gets the episode's discounted return) | "
        "reverse_discounted (the authors' code, DDPG_stochastic.py:142-143,223: every decision "
        "gets sum_t gamma^(T-t) r_t, the last rewards counting fully, the first least).",
        check=one_of("to_go", "episode", "reverse_discounted"),
        why="to_go has the same expected gradient as Eq. 8, with less variance.",
    )
    turn_off: str = _f(
        "usage",
        "usage | fixed | never: when guidance is turned off.",
        check=one_of("usage", "fixed", "never"),
    )
    turn_off_threshold: float = _f(0.15, "Heuristic usage share below which turn-off starts.")
    turn_off_window: int = _f(2000, "Env steps in the sliding usage window.")
    turn_off_span: int = _f(
        10000, "Env steps over which heuristic execution probability falls to 0."
    )
    turn_off_step: int = _f(60000, "Env step at which the fixed schedule starts turning off.")
    turn_off_draw: str = _f(
        "decision",
        "While guidance is being turned off, how often the draw 'execute the heuristic?' is "
        "made: decision (once per switch decision, held with it) | step (every env step, "
        "the authors' DDPG_stochastic.py:160-165).",
        check=one_of("decision", "step"),
    )


@dataclass
class ReplayConfig:
    """The prioritized replay table (Schaul et al.)."""

    kind: str = _f(
        "rank", "rank | proportional | uniform.", check=one_of("rank", "proportional", "uniform")
    )
    capacity: int = _f(100_000, "Transitions kept; FIFO eviction beyond.", check=positive)
    alpha: float = _f(0.7, "Rank table: exponent on 1/rank (P(i) = rank^-alpha / sum).")
    beta0: float = _f(0.5, "Rank table: initial importance-sampling exponent, annealed to 1.")
    alpha_proportional: float = _f(
        0.6,
        "Proportional table: exponent on (priority + eps).",
        check=in_range(0.0, 1.0, lo_open=True),
    )
    beta0_proportional: float = _f(
        0.4,
        "Proportional table: initial importance-sampling exponent.",
        check=in_range(0.0, 1.0, lo_open=True),
    )
    beta_steps: int = _f(
        100_000,
        "Table sample() calls (learner updates) over which beta anneals linearly to 1.",
        check=at_least(1),
    )
    resort_every: int = _f(
        1000,
        "Rank table: full exact re-sort after this many insert/update_priorities calls.",
        check=at_least(1),
    )
    eps: float = _f(1e-6, "Proportional table: added to |TD| so nothing has zero priority.")
    priority_clip: float = _f(
        0.0,
        "Proportional table: |TD| + eps is clipped to at most this before the exponent "
        "(the authors' PrioritizedBuffer.py:108-110 clips at 1). 0: no clip.",
        check=non_negative,
    )
    min_size: int = _f(1000, "Transitions stored before learning starts.", check=non_negative)
    obs_dtype: str = _f(
        "auto",
        "Precision the table keeps observations in: float32 | float16 | auto (float16 for "
        "depth worlds, float32 for laser).",
        check=one_of("auto", "float32", "float16"),
        why="A depth world's 100k transitions take 11.5 GB in float32, 5.8 GB in float16, "
        "whose step is ~1 mm of the 5 m depth range.",
    )


@dataclass
class TrainConfig:
    """`sguide train`: all roles in one process."""

    steps: int = _f(100_000, "Env steps of training.")
    seed: int = _f(0, "Seed of everything (env, networks, replay, switch).")
    out: str = _f("runs/train", "Run directory: metrics.csv, checkpoints, policy.safetensors.")
    updates_per_step: float = _f(1.0, "Learner updates per env step once replay is warm.")
    eval_every: int = _f(10_000, "Env steps between DDPG-alone evaluations (0: never).")
    eval_episodes: int = _f(100, "Episodes per evaluation, on fixed seeded goals.", check=positive)
    eval_seed: int = _f(12345, "Seed of the fixed evaluation goal set.")
    checkpoint_every: int = _f(10_000, "Env steps between checkpoints (0: only at the end).")
    log_every: int = _f(1000, "Env steps between progress lines.")
    threads: int = _f(1, "torch intra-op threads.", check=positive)
