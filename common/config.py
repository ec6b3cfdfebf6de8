"""Configuration: one dataclass per service plus shared run settings.

Every constant of the method is a field here, never a literal in code.
A run is configured by an optional TOML file (``--config run.toml``) whose tables are
named after the dataclasses' section names below, then by CLI overrides
(``--set section.field=value``, or the sub-command's own flags).

Each field's docstring is the string in its ``metadata["help"]``; ``sguide <cmd> --help``
and ``describe_config()`` print them. Each field's value check is its ``metadata["check"]``
(`positive`, `one_of(...)`, ...), run by `check_value` when a file or override sets it and
by `validate` on the whole config; only checks that relate fields live elsewhere, in
`check_across_fields`.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sguide.common.obs import LASER_SCALES

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """A bad configuration value: the message names the source, the key and the problem."""


# ----------------------------------------------------------------------------- value checks
# A field's check takes its value and says what is wrong with it ("must be > 0"), or None.
# `check_value` runs it and names the section.key, the value and where it came from.

Check = Callable[[Any], "str | None"]
CONTROLLER_NAMES = ("ddpg", "pid", "oa")
SWITCH_KINDS = ("stick-breaking", "softmax", "uniform", "argmax")
# The kinds of generated world (common/sim/worldgen.py): the four room-like ones, and fields
# of small clutter alone or in rooms and aisles.
CLASSIC_WORLD_KINDS = ("boxes", "rooms", "corridor", "aisles")
FIELD_WORLD_KINDS = ("field", "field-rooms", "field-aisles")
WORLD_KINDS = CLASSIC_WORLD_KINDS + FIELD_WORLD_KINDS


def positive(value: Any) -> str | None:
    return None if value > 0 else "must be > 0"


def non_negative(value: Any) -> str | None:
    return None if value >= 0 else "must be >= 0"


def at_least(lo: float) -> Check:
    def check(value: Any) -> str | None:
        return None if value >= lo else f"must be >= {lo}"

    return check


def in_range(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> Check:
    text = f"must be in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"

    def check(value: Any) -> str | None:
        above = value > lo if lo_open else value >= lo
        below = value < hi if hi_open else value <= hi
        return None if above and below else text

    return check


def one_of(*choices: str) -> Check:
    def check(value: Any) -> str | None:
        return None if value in choices else f"must be one of {', '.join(choices)}"

    check.choices = choices  # type: ignore[attr-defined]  # read by `choices_of`
    return check


def n_numbers(n: int) -> Check:
    def check(value: Any) -> str | None:
        if len(value) != n:
            return f"must have {n} values"
        for v in value:
            try:
                float(v)
            except (TypeError, ValueError):
                return f"must be {n} numbers"
        return None

    return check


def controller_names(value: Any) -> str | None:
    bad = [n for n in value if n not in CONTROLLER_NAMES]
    if bad or len(set(value)) != len(value):
        return f"names must be distinct, from {', '.join(CONTROLLER_NAMES)}"
    return None


def world_kinds(value: Any) -> str | None:
    bad = [k for k in value if k not in WORLD_KINDS]
    if not value or bad or len(set(value)) != len(value):
        return f"must be one or more distinct of {', '.join(WORLD_KINDS)}"
    return None


def controllers_in_play(value: Any) -> str | None:
    return controller_names(value) or (None if "ddpg" in value else "must include ddpg")


def device_name(value: Any) -> str | None:
    """A torch device name the learner accepts (learner.device); whether it exists is
    checked when the learner starts (services/learner/learner.py `resolve_device`)."""
    if value in ("auto", "cpu", "cuda") or re.fullmatch(r"cuda:[0-9]+", value):
        return None
    return "must be auto, cpu, cuda or cuda:N"


def laser_mount_problem(value: Any) -> str | None:
    """actor.ros_laser_mount: empty, or what common/mount.py `LaserMount.parse` takes."""
    from sguide.common.mount import LaserMount  # numpy only; the config module stays light

    if not isinstance(value, str):
        return 'must be a string "x y yaw [roll]"'
    try:
        LaserMount.parse(value) if value.strip() else None
    except ValueError as e:
        return f'must be "x y yaw [roll]" ({e})'
    return None


def _f(default: Any, help: str, check: Check | None = None) -> Any:
    """A config field: its default, its help text, and the check of its value."""
    metadata = {"help": help, "check": check}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=metadata)
    return field(default=default, metadata=metadata)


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
        "within this distance of an obstacle is a crash (R_crash, episode over), so the policy "
        "learns to keep that clearance. Evaluation (sguide eval, the stack's evaluator) and "
        "the real robot still count only contact. 0.05 by default with sim.world = random "
        "(RANDOM_WORLD_DEFAULTS).",
        check=in_range(0.0, 1.0, hi_open=True),
    )
    train_margin_per_speed: float = _f(
        0.0,
        "Train with a crash margin that grows with speed: sim.train_crash_margin plus this many "
        "seconds x the step's forward speed command, m (the way covered in that time), so the "
        "policy learns to slow down where it passes close to obstacles. 0: a fixed margin (0.2 "
        "by default with sim.world = random: see RANDOM_WORLD_DEFAULTS). "
        "Evaluation and the real robot count only contact.",
        check=in_range(0.0, 2.0),
    )
    progress_distance: str = _f(
        "euclidean",
        "The distance to the goal whose decrease Eq. 1 rewards: euclidean (the straight line, "
        "the paper's) or geodesic (the shortest path around the obstacles on the world's "
        "5 cm occupancy grid: a detour through a doorway earns reward, driving into the wall "
        "in front of the goal does not). The observation's goal vector is the straight line "
        "either way.",
        check=one_of("euclidean", "geodesic"),
    )
    progress_gamma: float = _f(
        1.0,
        "gamma_p of Eq. 1's progress term, to_go_before - gamma_p to_go (common/reward.py): 1 "
        "is the paper's plain difference; the learner's ddpg.gamma makes it potential-based "
        "shaping (Ng et al. 1999), under which a detour that comes back costs only its time "
        "(the plain difference also charges (1 - gamma) x the distance on every step).",
        check=in_range(0.0, 1.0),
    )
    goal_observation: str = _f(
        "straight",
        "What the observation's goal vector shows: straight (the goal itself, in the robot's "
        "frame: the paper's) or path (the world's map is known: the vector points at the "
        "farthest point of a planned path to the goal that the robot can drive to in a "
        "straight line, and is as long as the shortest path, the carrot a navigation stack's "
        "global planner gives its local planner). The guiding controllers keep the straight "
        "line (shown the path, the P-controller alone reaches nearly every goal and the "
        "switch gives it every decision, so DDPG never acts: RESULTS.md). Simulation only: "
        "a real robot has no map.",
        check=one_of("straight", "path"),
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
        check=one_of("even", "authors_gap"),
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
        "return, as the robot path reduces a real scan's samples (common/obs.py "
        "beam_sectors). 1: one ray at the beam's angle (the paper's), which misses a post "
        "narrower than the beam spacing; 6 by default with sim.world = random, where posts "
        "and legs are what clutter is made of (RANDOM_WORLD_DEFAULTS). A policy file or "
        "checkpoint written before this field reads as 1.",
        check=in_range(1, 64),
    )
    laser_scale: str = _f(
        "log",
        "How the observation encodes each laser range: log (log(d/0.1 m) / log(range/0.1 m) "
        "- 0.5: near ranges, where a crash is decided, get more of the input; common/obs.py) | "
        "linear (d/range - 0.5, the paper's; --preset paper). A policy file or checkpoint "
        "written before this field reads as linear (MEANT_BEFORE_THE_FIELD).",
        check=one_of(*LASER_SCALES),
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
    )
    lr_actor: float = _f(1e-4, "Actor learning rate.")
    lr_critic: float = _f(1e-3, "Critic learning rate.")
    gamma: float = _f(
        0.99,
        "Discount factor (0.995 by default with sim.world = random: see RANDOM_WORLD_DEFAULTS).",
        check=in_range(0.0, 1.0, lo_open=True),
    )
    n_step: int = _f(
        3,
        "Rewards summed into each replayed transition: r_t + gamma r_t+1 + ... over n env "
        "steps, bootstrapped with gamma^n from the observation n steps on (an episode's last "
        "transitions sum what is left of it, m < n rewards: bootstrapped with gamma^m after "
        "a time-out, not at all after a reach or crash; each transition carries its "
        "discount). 3 measured better than the paper's 1 (RESULTS.md); --preset paper sets 1.",
        check=in_range(1, 50),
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
        "Actor and target updates every this many critic updates (TD3's policy delay is 2; "
        "1 measured better here with the averaged actor, RESULTS.md).",
        check=positive,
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
        "stick-breaking | softmax | uniform | argmax.",
        check=one_of(*SWITCH_KINDS),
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
        "to_go (default: decision k is credited with the discounted return from its step on; the same expected gradient as Eq. 8, less variance) | episode (Eq. 8 as written: every decision gets the episode's discounted return) | reverse_discounted (the authors' code, DDPG_stochastic.py:142-143,223: every decision gets sum_t gamma^(T-t) r_t, the last rewards counting fully, the first least).",
        check=one_of("to_go", "episode", "reverse_discounted"),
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
        "depth worlds, float32 for laser). A depth world's 100k transitions take 11.5 GB in "
        "float32, 5.8 GB in float16, whose step is ~1 mm of the 5 m depth range.",
        check=one_of("auto", "float32", "float16"),
    )


# ----------------------------------------------------------------------------- run / services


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


@dataclass
class BusConfig:
    """How a service opens its Zenoh session."""

    run_id: str = _f("default", "Run id: every key lives under sg/<run-id>/.")
    mode: str = _f(
        "client",
        "Zenoh mode of services: client | peer | router.",
        check=one_of("client", "peer", "router"),
    )
    connect: list = _f(["tcp/127.0.0.1:7447"], "Endpoints to connect to.")
    listen: list = _f([], "Endpoints to listen on.")
    multicast_scouting: bool = _f(False, "Zenoh multicast scouting (off: explicit endpoints only).")
    connect_timeout_ms: int = _f(-1, "Zenoh connect/timeout_ms (-1 waits for the router).")
    shared_memory: bool = _f(True, "Use Zenoh shared memory on one machine.")
    credentials: str = _f(
        "",
        "Zenoh client config file (JSON5) with this role's user and password, as `sguide up "
        "--secure` writes to runs/<run-id>/secrets/<role>.json5 (empty: none).",
    )


@dataclass
class RouterConfig:
    """`sguide router`."""

    listen: list = _f(["tcp/127.0.0.1:7447"], "Endpoints the router listens on.")
    connect: list = _f([], "Other routers to mesh with (each retried in the background until up).")
    multicast_scouting: bool = _f(False, "Zenoh multicast scouting (off: explicit endpoints only).")
    connect_timeout_ms: int = _f(
        1000,
        "How long start-up waits for the `connect` routers before going on; must be > 0 "
        "(zenoh 1.10 retries in the background only then).",
        check=positive,
    )


@dataclass
class ReplayServiceConfig:
    """`sguide replay`."""

    samples_per_insert: float = _f(
        1.0,
        "Rate limit R, in learner updates (sampled batches of ddpg.batch_size transitions) per "
        "inserted transition; 1.0 = the paper's one update per env step. Sampling is allowed while "
        "updates sampled + request <= R*(inserted - replay.min_size) + error_buffer (Reverb's "
        "SampleToInsertRatio). Inserts are never refused (nothing is lost); instead actors with "
        "actor.throttle pace themselves so that R*(inserted - replay.min_size) - sampled stays "
        "<= error_buffer (the data does not outrun the learner).",
        check=positive,
    )
    error_buffer: float = _f(
        200.0,
        "Slack of the rate limiter, in updates (>= 1), on both sides: the learner may run this far "
        "ahead of the data, and throttled actors keep the data within this far ahead of the learner. "
        "Keep 2*error_buffer >= R * actors * actor.chunk, or the learner keeps waiting on the actors' "
        "partial chunks: 200 suits up to 8 actors of the default chunk of 50.",
        check=at_least(1),
    )
    limiter_every_s: float = _f(
        0.05,
        "Seconds between publications of the limiter state on sg/<run>/replay/limiter (the "
        "actors pace themselves by it).",
        check=positive,
    )
    checkpoint_every_s: float = _f(
        60.0, "Seconds between replay checkpoints (0: only on shutdown).", check=non_negative
    )
    log_sync_s: float = _f(
        0.2,
        "Seconds between fsyncs of the chunk log (<run dir>/replay/log-*.bin, every accepted "
        "chunk since the last checkpoint); a chunk is acknowledged to its actor as durable once "
        "synced, and replayed from the log after a crash.",
        check=positive,
    )
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)
    inbox: int = _f(
        1024,
        "Transition chunks zenoh queues for the replay before back-pressure reaches actors.",
        check=positive,
    )


@dataclass
class LearnerServiceConfig:
    """`sguide learner`."""

    broadcast_every: int = _f(
        100, "Updates between weight broadcasts (version = learner step).", check=positive
    )
    prefetch: int = _f(
        4, "Sample requests kept in flight to the replay (and batches queued).", check=positive
    )
    batches_per_request: int = _f(
        4,
        "Batches asked for in one sample request; the replay sends up to that many in one "
        "reply (fewer if its rate limiter allows fewer now), fed to the updates one by one. "
        "1: one batch per request. At most messages.MAX_SAMPLE_BATCHES (64; checked when the "
        "learner starts); fewer where a reply would pass the message limits (rows, bytes).",
        check=positive,
    )
    priority_batches: int = _f(
        4,
        "Updates whose new priorities go to the replay in one message (always sent before "
        "a checkpoint, while no batch is waiting, and at shutdown). 1: one message per "
        "update. Fewer where a message would pass the message limits (rows, bytes).",
        check=positive,
    )
    checkpoint_every: int = _f(
        5000, "Updates between learner checkpoints (also written on shutdown).", check=positive
    )
    policy_every: int = _f(
        1000, "Updates between writes of <run dir>/policy.safetensors.", check=positive
    )
    sample_timeout_s: float = _f(
        2.0, "Timeout of one sample request to the replay, seconds.", check=positive
    )
    backoff_s: float = _f(
        0.02,
        "Pause before asking again after a not-ready or rate-limited reply "
        "(doubling while refused, up to 16x).",
        check=positive,
    )
    recent_episodes: int = _f(
        100, "Actor episodes in mean_return / success_rate / weight_lag_mean.", check=positive
    )
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)
    device: str = _f(
        "auto",
        "Where the learner's nets, optimiser state and batches live (sguide learner and "
        "sguide train): auto (cuda if torch sees a GPU and ddpg.batch_size >= 256, else cpu: "
        "at small batches the fused one-core engine is faster) | cpu | cuda | cuda:N. The "
        "fused engine is CPU-only, so on cuda ddpg.impl = auto means plain. Weights, "
        "checkpoints and priorities are CPU data on either.",
        check=device_name,
    )


@dataclass
class ActorServiceConfig:
    """`sguide actor`."""

    id: int = _f(0, "Actor id, unique in a run (--id overrides).", check=non_negative)
    chunk: int = _f(50, "Transitions per published chunk.", check=positive)
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)
    source: str = _f(
        "sim", "sim | ros2: where observations come from.", check=one_of("sim", "ros2")
    )
    ros_namespace: str = _f("", "ROS 2 bridge namespace prefix (e.g. bot1).")
    ros_keys: str = _f(
        "bridge",
        "ROS 2 key format: bridge (zenoh-bridge-ros2dds) | rmw-zenoh (ROS 2's Zenoh middleware).",
        check=one_of("bridge", "rmw-zenoh"),
    )
    ros_domain_id: int = _f(0, "ROS_DOMAIN_ID of the robot (rmw-zenoh keys).", check=non_negative)
    ros_watchdog_s: float = _f(
        0.3, "No scan or no odometry for this long: the robot is stopped.", check=positive
    )
    ros_estop_m: float = _f(
        0.05,
        "Emergency stop (the robot-side actor): the gap, metres, kept free ahead of the base's "
        "front edge along its path (a corridor as wide as the base, from the scan in the base "
        "frame). Forward speed is capped at (free way - this) / (2 control periods), so the "
        "base can stop before the gap closes; below sim.v_min it is 0 and the robot turns in "
        "place toward the open side (turning never moves a round base closer) until the way "
        "ahead is free: nearness never stalls the robot and never ends an episode.",
        check=non_negative,
    )
    ros_contact_margin_m: float = _f(
        0.0,
        "Contact (ends an episode as a crash, the robot stops): a scan return within the "
        "base's radius + this, metres, from its centre (0: touching, the sim's crash rule). "
        "Not used when actor.ros_bumper_topic is set: the bumper tells contact then.",
        check=in_range(0.0, 0.2),
    )
    ros_bumper_topic: str = _f(
        "",
        "The base's bumper events (kobuki_ros_interfaces/BumperEvent), e.g. events/bumper "
        "(a Kobuki's kobuki_node; sguide robot-sim publishes it): a press is a contact. Empty: "
        "contact from the scan (actor.ros_contact_margin_m).",
    )
    ros_laser_mount: str = _f(
        "",
        'The laser\'s pose on the base, "x y yaw [roll]" (metres, radians; roll 0 upright, '
        "pi upside down): overrides tf_static. Empty: from tf_static (base_link or "
        "base_footprint -> the scan's frame_id), the identity (one warning) where it has none.",
        check=laser_mount_problem,
    )
    ros_frames_wait_s: float = _f(
        2.0,
        "At start, seconds to wait for tf_static's transform of the scan's frame (and a depth "
        "camera's camera_info) before taking the laser at the centre (the camera at the "
        "policy's field of view), with a warning.",
        check=non_negative,
    )
    ros_bump_margin_m: float = _f(
        0.05,
        "--live only (training on the robot): a range below robot radius + this margin, "
        "metres, is a bump that ends the episode as a crash (the training signal).",
        check=non_negative,
    )
    weights_wait_s: float = _f(
        2.0,
        "At start, seconds to wait for the learner's weights before acting with locally "
        "initialised ones (version 0, seeded like the learner's); never waited for afterwards.",
        check=non_negative,
    )
    replay_wait_s: float = _f(
        10.0,
        "At start, seconds to wait for a subscriber of the actor's transitions (the replay) "
        "before stepping, so the first chunks are not sent to nobody.",
        check=non_negative,
    )
    recent_episodes: int = _f(100, "Episodes in the actor's success_rate.", check=positive)
    throttle: bool = _f(
        True,
        "Pace env steps to the replay's rate limiter (sg/<run>/replay/limiter): wait, before a "
        "step, while this actor's share of the insert allowance is used up (the data does not "
        "outrun the learner; weights are never waited for). Off: step flat out.",
    )
    limiter_stale_s: float = _f(
        2.0,
        "With throttle on: when no limiter message has arrived for this many seconds (no "
        "replay yet, or it is down), step unthrottled; the data can then outrun the learner, "
        "nothing is lost.",
        check=non_negative,
    )
    outbox_chunks: int = _f(
        400,
        "Sent chunks kept until the replay says they are durable (in its log or checkpoint), "
        "to be sent again after a replay or router restart. A full outbox pauses the actor "
        "(nothing is dropped).",
        check=positive,
    )
    resend_after_s: float = _f(
        2.0,
        "Send a chunk again when the replay has not acknowledged it this long after it was sent "
        "(acks come within a log sync: a router outage lost it in flight).",
        check=positive,
    )
    deliver_s: float = _f(
        600.0,
        "With its step budget (--steps) done, at most this many seconds to wait for the replay "
        "to acknowledge every sent chunk before exiting (sending again what was lost: a router "
        "or replay restart, a replay that started late). What is still unacknowledged then "
        "stays in the outbox folder for the next process of this actor id. 0: do not wait.",
        check=non_negative,
    )
    drain_s: float = _f(
        3.0,
        "At exit, seconds to wait for the replay to acknowledge the last chunks as durable.",
        check=non_negative,
    )


@dataclass
class EvaluatorConfig:
    """`sguide evaluator`: DDPG-alone evaluation of the learner's weights beside the stack
    (goals: train.eval_episodes from train.eval_seed, the set `sguide train` uses)."""

    eval_every: int = _f(
        10_000,
        "Learner updates between evaluations: the newest weights are evaluated once their step "
        "passes the next multiple of this (after a slow evaluation, only the newest).",
        check=positive,
    )
    nice: int = _f(
        10,
        "Niceness the evaluator process adds to itself at start (0-19): on a shared machine its "
        "evaluations yield the CPU to the learner and the actors.",
        check=in_range(0, 19),
    )
    stats_every_s: float = _f(1.0, "Seconds between stats messages.", check=positive)
    log_every_s: float = _f(5.0, "Seconds between status lines on stdout.", check=positive)


@dataclass
class UpConfig:
    """`sguide up`: how it keeps the stack it runs alive."""

    stuck_s: float = _f(
        120.0,
        "A service whose main loop has not moved for this many seconds (its heartbeats say "
        "so, or they stopped: a deadlock, a blocked call, SIGSTOP) is restarted through "
        "supervisord (SIGKILL, then supervisord starts it again; nothing is lost: outboxes, "
        "chunk log, checkpoints), logged and counted in the closing books. Above the longest "
        "a healthy loop may pause (a replay checkpoint of a large table). 0: never.",
        check=non_negative,
    )


@dataclass
class VizConfig:
    """Rerun logging shared by all services."""

    sink: str = _f(
        "save",
        "save (an .rrd file per process) | spawn (a local viewer) | connect (viewer at url) | off.",
        check=one_of("save", "spawn", "connect", "off"),
    )
    url: str = _f(
        "", "Viewer gRPC URL for sink=connect (default rerun+http://127.0.0.1:9876/proxy)."
    )
    dir: str = _f("", "Directory for .rrd files (default <run dir>/viz).")
    max_hz: float = _f(
        5.0,
        "Maximum rate (per second, per actor) of robot/laser/depth logging (default: the 5 Hz control rate, i.e. every step of a real-time robot); trajectories stay complete.",
        check=positive,
    )
    spawn_port: int = _f(
        9876, "Port of the local viewer that sink=spawn starts (bound to 127.0.0.1)."
    )
    keep_episodes: int = _f(
        20,
        "Trajectories shown per actor on the map (entity slots reused; older ones stay in the recording). 0: all.",
        check=non_negative,
    )
    success_window: int = _f(
        100, "Episodes in each actor's rolling success rate.", check=at_least(1)
    )
    trajectory_hz: float = _f(
        2.0,
        "Maximum rate (per second, per actor) of re-logging an episode in progress whole; every episode is logged whole at its end.",
        check=positive,
    )
    scalar_period_s: float = _f(
        2.0,
        "Seconds between sends of the buffered curves (every value is kept; larger is cheaper).",
        check=positive,
    )
    flush_tick_s: float = _f(
        1.0,
        "Rerun's batcher flush interval in seconds (larger: fewer, bigger chunks, less CPU, more latency).",
        check=positive,
    )
    file_mb: float = _f(
        8.0,
        "sink=save: once a process's .rrd file reaches this many MB, its next rows go to the "
        "next numbered file (<service>-<instance>.1.rrd, ...; open them together). rerun-sdk "
        "keeps about a file's size in memory until that file ends, so this bounds each "
        "process's memory on long runs. 0: one file, ever growing.",
        check=non_negative,
    )


@dataclass
class Config:
    """Everything, by section. The TOML file's tables use these names."""

    sim: SimConfig = field(default_factory=SimConfig)
    controllers: ControllerConfig = field(default_factory=ControllerConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    switch: SwitchConfig = field(default_factory=SwitchConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    router: RouterConfig = field(default_factory=RouterConfig)
    replay_service: ReplayServiceConfig = field(default_factory=ReplayServiceConfig)
    learner: LearnerServiceConfig = field(default_factory=LearnerServiceConfig)
    actor: ActorServiceConfig = field(default_factory=ActorServiceConfig)
    evaluator: EvaluatorConfig = field(default_factory=EvaluatorConfig)
    up: UpConfig = field(default_factory=UpConfig)
    viz: VizConfig = field(default_factory=VizConfig)


# ----------------------------------------------------------------------------- loading


def _field_type(cls: type, name: str) -> Any:
    hints = typing.get_type_hints(cls)
    return hints[name]


def _coerce(value: Any, typ: Any, where: str) -> Any:
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        return value
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true/false, got {value!r}")
    if typ is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(float(value)) if float(value).is_integer() else int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if typ is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            out = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if not math.isfinite(out):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return out
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if typ is list:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return list(value)
    return value


def set_value(cfg: Config, section: str, key: str, value: Any, source: str) -> None:
    sections = {f.name: f for f in dataclasses.fields(Config)}
    if section not in sections:
        raise ConfigError(f"{source}: unknown section [{section}] (known: {', '.join(sections)})")
    sub = getattr(cfg, section)
    names = {f.name for f in dataclasses.fields(sub)}
    if key not in names:
        raise ConfigError(
            f"{source}: unknown key {section}.{key} (known: {', '.join(sorted(names))})"
        )
    where = f"{source}: {section}.{key}"
    value = _coerce(value, _field_type(type(sub), key), where)
    check_value(type(sub), section, key, value, source)
    setattr(sub, key, value)


def _field(section_cls: type, key: str) -> dataclasses.Field:
    return {f.name: f for f in dataclasses.fields(section_cls)}[key]


def choices_of(section_cls: type, key: str) -> tuple[str, ...]:
    """The allowed values of a one_of field, e.g. choices_of(DDPGConfig, "impl")."""
    return _field(section_cls, key).metadata["check"].choices


def check_value(section_cls: type, section: str, key: str, value: Any, source: str) -> None:
    """Run the check of field `key` of `section_cls` on `value`; ConfigError naming
    `source: section.key`, the problem and the value."""
    check = _field(section_cls, key).metadata.get("check")
    if check is None:
        return
    try:
        problem = check(value)
    except TypeError:  # set directly in Python to the wrong type (files and --set are coerced)
        problem = f"has the wrong type {type(value).__name__}"
    if problem:
        raise ConfigError(f"{source}: {section}.{key} {problem}, got {value!r}")


def check_section(obj: Any, section: str, source: str = "config") -> None:
    """The value check of every field of one section (e.g. cfg.viz, "viz")."""
    for f in dataclasses.fields(obj):
        check_value(type(obj), section, f.name, getattr(obj, f.name), source)


def check_sim(s: SimConfig, source: str = "config") -> None:
    """The sim section alone: its fields' checks and the checks between them (the env runs
    on a SimConfig of its own)."""
    check_section(s, "sim", source)
    _check_sim_pairs(s, source)


def _check_sim_pairs(s: SimConfig, source: str) -> None:
    if not s.v_min <= s.v_max:
        raise ConfigError(
            f"{source}: sim.v_min must be <= sim.v_max ({s.v_max!r}), got {s.v_min!r}"
        )
    if s.crash == "stall" and (s.train_crash_margin > 0 or s.train_margin_per_speed > 0):
        raise ConfigError(
            f"{source}: sim.crash = stall stops the robot at contact; it takes no training "
            f"margin (sim.train_crash_margin = {s.train_crash_margin!r}, "
            f"sim.train_margin_per_speed = {s.train_margin_per_speed!r} must be 0)"
        )
    if s.laser_spacing == "authors_gap" and (
        s.laser_beams % 2 or s.laser_raw_samples < s.laser_beams or s.laser_rays != 1
    ):
        raise ConfigError(
            f"{source}: sim.laser_spacing = authors_gap takes an even sim.laser_beams of at "
            f"most sim.laser_raw_samples ({s.laser_raw_samples!r}) and sim.laser_rays = 1, "
            f"got {s.laser_beams!r} beams and {s.laser_rays!r} rays"
        )
    if not s.camera_near < s.depth_range:
        raise ConfigError(
            f"{source}: sim.camera_near must be < sim.depth_range ({s.depth_range!r}), "
            f"got {s.camera_near!r}"
        )


def plain_engine_only(cfg: Config) -> list[str]:
    """The settings of `cfg` that only the plain (autograd) learner update computes."""
    out = []
    if cfg.switch.arch != "mlp":
        out.append(f"switch.arch = {cfg.switch.arch}")
    if cfg.switch.baseline_activation != "relu":
        out.append(f"switch.baseline_activation = {cfg.switch.baseline_activation}")
    if cfg.switch.baseline_hidden not in (0, cfg.switch.hidden):
        out.append(f"switch.baseline_hidden = {cfg.switch.baseline_hidden}")
    return out


def check_across_fields(cfg: Config, source: str = "config") -> None:
    """The checks that relate two or more fields; single values are checked by their fields."""
    sw = cfg.switch
    _check_sim_pairs(cfg.sim, source)
    missing = [n for n in sw.controllers if n not in sw.order]
    if missing:
        raise ConfigError(
            f"{source}: switch.order = {list(sw.order)!r} lacks controllers in play "
            f"(switch.controllers): {missing}"
        )
    plain_only = plain_engine_only(cfg)
    if plain_only and cfg.ddpg.impl == "fused":
        raise ConfigError(
            f"{source}: {', '.join(plain_only)} has no fused update; ddpg.impl must be plain "
            "or auto, got 'fused'"
        )
    if cfg.replay.capacity < cfg.ddpg.batch_size:
        raise ConfigError(
            f"{source}: replay.capacity must be at least ddpg.batch_size "
            f"({cfg.ddpg.batch_size!r}), got {cfg.replay.capacity!r}"
        )


def validate(cfg: Config, source: str = "config") -> Config:
    """Check every field's value, then the cross-field checks; ConfigError naming the key."""
    for sec in dataclasses.fields(Config):
        check_section(getattr(cfg, sec.name), sec.name, source)
    check_across_fields(cfg, source)
    cfg.controllers.kp = [float(v) for v in cfg.controllers.kp]  # "1" from --set, checked above
    return cfg


def read_toml(path: str | Path, error: type[ValueError], what: str) -> dict[str, Any]:
    """The TOML table in the `what` file at `path`; `error(...)` naming the file if it is
    missing, not text, or not valid TOML. Shared by run configs and world files."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: {what} not found")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise error(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise error(f"{p}: not a text file: {e}") from None


# Named configurations, as the overrides they apply in order (after a config file, before
# --set). `paper`: the paper's method exactly (plain DDPG critic and actor, Eq. 8's episode
# return), where the defaults differ from it because measurements said so (RESULTS.md).
# `authors`: the paper preset, then what the authors' published code
# (github.com/xie9187/Stochastic-Guidance) runs where it differs from the text; each line
# cites their file (EXPERIMENTS.md, "The paper, its code and this project").
_PAPER_PRESET = [
    "ddpg.twin_critic=false",
    "ddpg.target_noise=0.0",
    "ddpg.actor_every=1",
    "ddpg.policy_average=0.0",
    # The paper's size, discount and crash rule on every world (RANDOM_WORLD_DEFAULTS).
    "ddpg.hidden=100",
    "ddpg.gamma=0.99",
    "sim.train_crash_margin=0.0",
    "sim.train_margin_per_speed=0.0",
    "sim.laser_scale=linear",  # the paper's d/range - 0.5 on every world
    "sim.laser_rays=1",  # one ray per beam, as the paper's subsampled scan
    "ddpg.n_step=1",
    "switch.return_kind=episode",
]
_AUTHORS_CODE = [
    "switch.return_kind=reverse_discounted",  # DDPG_stochastic.py:142-143, 223
    "controllers.oa_speed=last_executed",  # DDPG_stochastic.py:174, StageWorld.py:418
    "controllers.oa_omega=authors_code",  # StageWorld.py:414-428
    "controllers.oa_range_offset=0.19",  # StageWorld.py:414
    "ddpg.ou_scale=absolute",  # noise.py:23-33, DDPG_stochastic.py:24-26
    "ddpg.ou_theta=0.02",  # OU_A 0.2 x DELTA 0.1
    "ddpg.ou_sigma=0.0316227766",  # SIGMA 0.1 x sqrt(DELTA 0.1)
    "ddpg.ou_reset=never",  # DDPG_stochastic.py:99
    "ddpg.noise_on=executed",  # DDPG_stochastic.py:177-180
    "switch.turn_off=fixed",  # DDPG_stochastic.py:46-47, 160-165: a ramp 70k -> 80k
    "switch.turn_off_step=70000",
    "switch.turn_off_span=10000",
    "switch.turn_off_draw=step",
    "replay.kind=proportional",  # PrioritizedBuffer.py:75-116
    "replay.alpha_proportional=0.6",
    "replay.beta0_proportional=0.4",
    "replay.beta_steps=600",  # beta += 0.001 per sample() call: 1 after 600 batches
    "replay.eps=0.01",
    "replay.priority_clip=1.0",
    "sim.max_steps=201",  # StageWorld.py:239,247: time-out once t > 200
    "sim.timeout_terminal=true",  # DDPG_stochastic.py:147, 216
    "sim.crash=stall",  # StageWorld.py:225-246
    "sim.stall_steps=2",
    "sim.stall_range=0.4",
    "sim.start_heading=zero",  # worlds/Obstacles.world:70
    "sim.laser_spacing=authors_gap",  # StageWorld.py:135-153
    "sim.laser_raw_samples=660",  # worlds/Obstacles.world:12
    "switch.arch=critic_head",  # critic.py:249-268, 162-169
    "switch.baseline_activation=sigmoid",  # critic.py:22-32
    "switch.baseline_hidden=500",
]
PRESETS: dict[str, list[str]] = {
    "paper": list(_PAPER_PRESET),
    "authors": _PAPER_PRESET + _AUTHORS_CODE,
    "default": [],
}


def preset_overrides(name: str | None) -> list[str]:
    """The overrides of preset `name` (None: none); ConfigError naming the known ones."""
    if name is None:
        return []
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")
    return list(PRESETS[name])


def _assignments(overrides: list[str]) -> dict[str, str]:
    """`section.key` -> the value text of each well-formed override (the last one wins)."""
    out = {}
    for item in overrides:
        lhs, sep, value = item.partition("=")
        if sep and "." in lhs:
            out[lhs.strip()] = value.strip()
    return out


def preset_conflicts(name: str | None, later: list[str]) -> list[str]:
    """One warning per field that preset `name` fixes and a later override (a sub-command
    flag or --set) sets to another value: allowed, and said, naming both values."""
    fixed = _assignments(preset_overrides(name))
    warnings = []
    for key, value in _assignments(later).items():
        if key in fixed and fixed[key] != value:
            warnings.append(
                f"warning: --preset {name} sets {key}={fixed[key]}; overridden to {key}={value}"
            )
    return warnings


def describe_presets() -> str:
    """Each preset and the overrides it applies, in order, for --help epilogs."""
    lines = ["Presets (--preset NAME: these overrides, in this order, after --config):"]
    for name, overrides in PRESETS.items():
        lines.append(f"  {name}: " + (" ".join(overrides) if overrides else "(none)"))
    return "\n".join(lines)


# Defaults that differ when training on generated worlds (sim.world = random), applied by
# `load_config` to the keys neither the config file nor an override sets. Varied worlds
# need a larger network: 256 units gave 0.90 held-out over 3 seeds against 0.86 with 100
# (RESULTS.md, "Randomised training worlds"). Goals rooms away take 30-40 s of driving:
# a discount of 0.995 looks twice as far as 0.99, and a 5 cm clearance margin in training
# wins back what the longer horizon cost in crashes at corners (RESULTS.md, "A longer
# horizon with a clearance margin"). In fields of small obstacles the crashes left were
# side-swipes at full speed: a margin that grows by 0.2 s x the forward speed halved them
# without making the robot timid in open rooms (RESULTS.md, "Clutter"). Six rays per beam
# see the posts and legs between the beams, as a real scan's nearest-per-sector does; on the
# named worlds one ray stays the default: on stage six rays left 1 of 8 seeds standing still
# for good (RESULTS.md, "Stage with the sector laser").
RANDOM_WORLD_DEFAULTS: dict[str, Any] = {
    "ddpg.hidden": 256,
    "ddpg.gamma": 0.995,
    "sim.train_crash_margin": 0.05,
    "sim.train_margin_per_speed": 0.2,
    "sim.laser_rays": 6,
}

# What a config saved before a field existed meant by leaving it out, where that differs
# from the field's default now (on its world: RANDOM_WORLD_DEFAULTS included): a policy
# file or checkpoint from before `sim.laser_scale` was trained on the linear scale, the only
# one there was; one from before `sim.laser_rays` on one ray per beam.
MEANT_BEFORE_THE_FIELD: dict[str, Any] = {"sim.laser_scale": "linear", "sim.laser_rays": 1}


def saved_value(sections: dict[str, Any], name: str) -> Any:
    """`section.key` of a config saved as JSON sections (`to_dict`): its value, else what
    leaving it out meant (MEANT_BEFORE_THE_FIELD), else the default now."""
    section, _, key = name.partition(".")
    table = sections.get(section) or {}
    if key in table:
        return table[key]
    if name in MEANT_BEFORE_THE_FIELD:
        return MEANT_BEFORE_THE_FIELD[name]
    return getattr(getattr(Config(), section), key)


def apply_overrides(cfg: Config, overrides: list[str]) -> set[str]:
    """Set each `section.key=value` on `cfg` (validated per field, not as a whole); the
    `section.key` names set."""
    keys = set()
    for item in overrides:
        lhs, sep, value = item.partition("=")
        section, dot, key = lhs.strip().partition(".")
        if not sep or not dot:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        set_value(cfg, section, key, value, "override")
        keys.add(f"{section}.{key}")
    return keys


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Defaults (RANDOM_WORLD_DEFAULTS where sim.world = random), then the TOML file at
    `path`, then `section.key=value` overrides."""
    cfg = Config()
    source = "defaults"
    given: set[str] = set()
    if path is not None:
        source = str(path)
        for section, table in read_toml(path, ConfigError, "config file").items():
            if not isinstance(table, dict):
                raise ConfigError(f"{path}: top-level key {section!r} must be a table [{section}]")
            for key, value in table.items():
                set_value(cfg, section, key, value, source)
                given.add(f"{section}.{key}")
    given |= apply_overrides(cfg, overrides or [])
    if cfg.sim.world == "random":
        for name, value in RANDOM_WORLD_DEFAULTS.items():
            if name not in given:
                section, _, key = name.partition(".")
                set_value(cfg, section, key, value, "RANDOM_WORLD_DEFAULTS")
    return validate(cfg, source if not overrides else f"{source} + overrides")


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    return dataclasses.asdict(cfg)


def describe_config() -> str:
    """Every field with its default and help, for --help epilogs and the README."""
    lines = []
    for sec in dataclasses.fields(Config):
        sub = sec.default_factory()  # type: ignore[misc]
        lines.append(f"[{sec.name}]  {type(sub).__doc__.splitlines()[0]}")
        for f in dataclasses.fields(sub):
            lines.append(f"  {f.name} = {getattr(sub, f.name)!r}  # {f.metadata.get('help', '')}")
    return "\n".join(lines)
