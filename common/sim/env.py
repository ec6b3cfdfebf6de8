"""The Gymnasium navigation env: a Turtlebot 2 in a world file, reward of Eq. 1 (the paper)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet as p

from sguide.common.config import SimConfig, check_sim
from sguide.common.obs import N_STATE, ObsLayout, Trail, goal_in_robot_frame, path_goal_vector
from sguide.common.reward import step_reward
from sguide.common.sim.geodesic import GeodesicField
from sguide.common.sim.goals import sample_goal, start_yaw
from sguide.common.sim.motion import CrashMargin, KinematicDrive, WheelDrive
from sguide.common.sim.occupancy import Occupancy, occupancy
from sguide.common.sim.realism import Realism, realism_on
from sguide.common.sim.resolve import resolve_world
from sguide.common.sim.scene import build_scene
from sguide.common.sim.sensors import DepthCamera, Laser, scan_and_ranges, scan_fractions
from sguide.common.sim.world import RANDOM_WORLD, World
from sguide.common.sim.worldgen import draw_training_world, params_for

RESET_OPTIONS = ("goal", "yaw", "start")
WORLD_STREAM = 0x3017  # mixed into a reset's seed for the world draw, apart from goal draws


def layout_for(cfg: SimConfig, world: World | str) -> ObsLayout:
    """The observation layout of `world`'s sensor under `cfg`."""
    w = resolve_world(world)
    if w.sensor == "laser":
        return ObsLayout(
            kind="laser",
            stack=cfg.stack,
            beams=cfg.laser_beams,
            fov_deg=cfg.laser_fov_deg,
            max_range=cfg.laser_range,
            laser_scale=cfg.laser_scale,
            trail=cfg.trail,
            trail_every=cfg.trail_every,
            beam_spacing=cfg.laser_spacing,
            raw_samples=cfg.laser_raw_samples,
        )
    if cfg.trail:
        raise ValueError(
            f"sim.trail = {cfg.trail}: a trail is for laser worlds; {w.name} has depth"
        )
    return ObsLayout(
        kind="depth",
        stack=cfg.stack,
        fov_deg=cfg.depth_fov_deg,
        max_range=cfg.depth_range,
        height=cfg.depth_height,
        width=cfg.depth_width,
    )


def motion_for(cfg: SimConfig, world: World) -> str:
    """`cfg.motion` (checked by `check_sim`), with "auto" resolved: kinematic for laser
    worlds, wheels for depth."""
    if cfg.motion != "auto":
        return cfg.motion
    return "kinematic" if world.sensor == "laser" else "wheels"


def _pair(value: Any, name: str) -> tuple[float, float]:
    try:
        x, y = (float(c) for c in value)
    except (TypeError, ValueError):
        raise ValueError(f"reset option {name!r}: expected (x, y), got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"reset option {name!r}: expected finite numbers, got {value!r}")
    return x, y


class TurtlebotEnv(gym.Env):
    """Navigate a Turtlebot 2 to a goal in a world file (laser or depth observations).

    Action: (v, ω) in m/s and rad/s, clipped to [v_min, v_max] × [−ω_max, ω_max].
    Observation: the flat float32 vector of `self.layout` (common/obs.py).
    """

    metadata = {"render_modes": [], "render_fps": 5}

    def __init__(
        self,
        world: str | Path | World | None = None,
        config: SimConfig | None = None,
        render_mode: str | None = None,
        training: bool = False,
    ) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r} not supported (use common.viz)")
        cfg = dataclasses.replace(config) if config is not None else SimConfig()
        check_sim(cfg, "TurtlebotEnv")
        # An actor's env (training): a step ending within the margin of an obstacle is a crash.
        self.crash_margin = CrashMargin()
        if training:
            self.crash_margin = CrashMargin(cfg.train_crash_margin, cfg.train_margin_per_speed)
        self.config = cfg
        self.world: World = resolve_world(world if world is not None else cfg.world)
        if world is not None:  # keep config.world saying which world this env runs
            cfg.world = world.source if isinstance(world, World) else str(world)
        # world = random: a generated world, a new one every `world_every` episodes (reset).
        self.random_worlds = cfg.world == RANDOM_WORLD
        self._episodes_on_world = cfg.world_every  # the first reset draws the first world
        self._world_rng = np.random.default_rng()
        self.realism: Realism | None = Realism(cfg) if realism_on(cfg, self.random_worlds) else None
        self._last_command = (0.0, 0.0)  # what the base followed last step (latency)
        self.layout: ObsLayout = layout_for(cfg, self.world)
        self.motion = motion_for(cfg, self.world)
        if cfg.crash == "stall" and self.motion != "kinematic":
            raise ValueError(
                f"sim.crash = stall needs kinematic motion (Stage's), not {self.motion!r}"
            )
        self._stalls = cfg.crash == "stall"
        self._stalled_steps = 0  # sim.crash = stall: refused moves in a row near an obstacle
        self.client = p.connect(p.DIRECT)
        self._closed = False
        self._build()
        lay = self.layout
        if lay.kind == "laser":
            sensor_low, sensor_high = -0.5, 0.5
        else:
            centre = lay.height // 2 * lay.width
            self._centre_row = slice(centre, centre + lay.width)
            self._row_to_range = lay.max_range / np.cos(lay.beam_angles())
            sensor_low, sensor_high = 0.0, 1.0

        self.action_space = gym.spaces.Box(
            low=np.array([cfg.v_min, -cfg.w_max], dtype=np.float32),
            high=np.array([cfg.v_max, cfg.w_max], dtype=np.float32),
            dtype=np.float32,
        )
        low = np.full(lay.dim, sensor_low, dtype=np.float32)
        high = np.full(lay.dim, sensor_high, dtype=np.float32)
        s = lay.sensor_size
        low[s:] = [min(0.0, cfg.v_min), -cfg.w_max] + [-np.inf] * (lay.dim - s - 2)
        high[s:] = [cfg.v_max, cfg.w_max] + [np.inf] * (lay.dim - s - 2)
        self.observation_space = gym.spaces.Box(low=low, high=high, dtype=np.float32)

        self._obs = np.zeros(lay.dim, dtype=np.float32)
        s, f = lay.sensor_size, lay.frame_size
        # Views into the observation, so a step writes in place: frames shift by one slot.
        self._older, self._newer = self._obs[: s - f], self._obs[f:s]
        self._newest, self._state = self._obs[s - f : s], self._obs[s : s + N_STATE]
        self._trail_out = self._obs[s + N_STATE :]
        self._trail = Trail.of(lay)
        self._max_range = lay.max_range
        self._ranges = np.full(lay.frame_size if lay.kind == "laser" else lay.width, lay.max_range)
        self._scan = np.full(lay.beams, np.inf)  # the latest REP-117 scan (laser worlds)
        self.goal: tuple[float, float] = (0.0, 0.0)
        self.distance = 0.0
        self.to_go_distance = 0.0  # the distance Eq. 1's progress term reads (to_go)
        self._shows_path = cfg.goal_observation == "path"
        self._guidance_goal = np.zeros(2)
        self.steps = 0
        self.velocity: tuple[float, float] = (0.0, 0.0)
        self.event: str | None = None
        self._needs_reset = True

    def _build(self) -> None:
        """Scene, drive and sensor of `self.world` in this env's (empty) physics client."""
        cfg, lay = self.config, self.layout
        self.scene = build_scene(self.client, self.world)
        self._grid: Occupancy | None = None  # the world's occupancy grid, made when needed
        self._field: GeodesicField | None = None
        drive_cls = KinematicDrive if self.motion == "kinematic" else WheelDrive
        self._drive = drive_cls(self.scene, cfg, self.crash_margin)
        self._laser: Laser | None = None
        if lay.kind == "laser":
            self._laser = Laser(self.world, lay, cfg.laser_height, cfg.laser_rays)
        else:
            self._camera = DepthCamera(self.client, lay, cfg.camera_height, cfg.camera_near)

    def set_world(self, world: str | Path | World) -> None:
        """Move this env to another world of the same observation layout (same sensor).

        pybullet's resetSimulation frees every body and shape of the old world, so switching
        leaks nothing; the next step needs a reset()."""
        new = resolve_world(world)
        if (
            layout_for(self.config, new) != self.layout
            or motion_for(self.config, new) != self.motion
        ):
            raise ValueError(
                f"set_world: world {new.name!r} ({new.source}) has a {new.sensor} sensor; this "
                f"env observes with {self.layout.kind} and drives {self.motion}"
            )
        p.resetSimulation(physicsClientId=self.client)
        self.world = new
        self._build()
        self._needs_reset = True

    # ------------------------------------------------------------------ gym API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(
                f"reset: unknown option(s) {unknown}; known: {', '.join(RESET_OPTIONS)}"
            )
        if seed is not None:
            self._world_rng = np.random.default_rng([seed, WORLD_STREAM])
        # A reset given a goal keeps the world: the goal belongs to it (fixed evaluation sets).
        if self.random_worlds and "goal" not in options:
            if self._episodes_on_world >= self.config.world_every:
                kinds = params_for(self.config.world_kinds)
                self.set_world(draw_training_world(self._world_rng, kinds).world)
                self._episodes_on_world = 0
            self._episodes_on_world += 1
        w = self.world
        start = _pair(options["start"], "start") if "start" in options else w.start
        # Same draw order as goals.sample_goal_set: goal, then heading.
        goal = (
            _pair(options["goal"], "goal") if "goal" in options else sample_goal(w, self.np_random)
        )
        if "yaw" in options:
            try:
                yaw = float(options["yaw"])
            except (TypeError, ValueError):
                yaw = math.nan
            if not math.isfinite(yaw):
                raise ValueError(
                    f"reset option 'yaw': expected a finite number, got {options['yaw']!r}"
                )
        else:
            yaw = start_yaw(w, self.np_random)  # drawn either way: the same stream after it
            if self.config.start_heading == "zero":
                yaw = 0.0
        if self._drive.reset(start[0], start[1], yaw):
            raise ValueError(f"reset: the robot at start {start} collides with an obstacle")
        if self.realism is not None:  # drawn after goal and heading: sample_goal_set's order
            self.realism.new_episode(self.np_random)
        self._last_command = (0.0, 0.0)
        self.goal = goal
        self.steps = 0
        self._stalled_steps = 0
        self.velocity = (0.0, 0.0)
        self.event = None
        self._needs_reset = False
        self._sense()
        sensor = self._obs[: self.layout.sensor_size].reshape(self.layout.stack, -1)
        sensor[:] = self._newest  # every stacked slot starts as the first frame
        if self.config.progress_distance == "geodesic" or self._shows_path:
            if self._grid is None:
                self._grid = occupancy(self.world)
            self._field = GeodesicField(self._grid, goal)
        if self._trail is not None:
            self._trail.reset(start[0], start[1])
        self.distance = self._write_state(0.0, 0.0)
        # to_go falls back on the last value: at a reset that is this episode's straight
        # line, not the previous episode's distance.
        self.to_go_distance = self.distance
        self.to_go_distance = self.to_go(self.distance)
        return self._obs.copy(), self._info()

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("step() called before reset() or after the episode ended")
        v, w = float(action[0]), float(action[1])
        if not (math.isfinite(v) and math.isfinite(w)):
            raise ValueError(f"action must be finite, got {action!r}")
        cfg = self.config
        v = min(max(v, cfg.v_min), cfg.v_max)
        w = min(max(w, -cfg.w_max), cfg.w_max)
        if self.realism is None:
            collided = self._drive.step(v, w)
        else:
            followed = self.realism.command(v, w, self.np_random)
            held = (*self._last_command, self.realism.latency_s)
            collided = self._drive.step(*followed, held=held)
            self._last_command = followed
        stalled = self._stalls and self._drive.stalled
        if stalled:  # the base stood still: its odometry reads 0
            v = w = 0.0
        self.steps += 1
        self.velocity = (v, w)

        self._older[:] = self._newer  # drop the oldest frame (numpy handles the overlap)
        self._sense()
        if self._stalls:
            # StageWorld.py:225-246: stalled (speed 0) beside an obstacle, steps in a row.
            near = float(np.min(self._ranges)) < cfg.stall_range
            self._stalled_steps = self._stalled_steps + 1 if stalled and near else 0
            collided = self._stalled_steps >= cfg.stall_steps
        d = self.distance = self._write_state(v, w)
        d_prev, self.to_go_distance = self.to_go_distance, self.to_go(d)

        reward, self.event = step_reward(cfg, collided, d, d_prev, self.to_go_distance, w)
        terminated = self.event is not None
        truncated = not terminated and self.steps >= cfg.max_steps
        if truncated:
            self.event = "timeout"
        self._needs_reset = terminated or truncated
        return self._obs.copy(), float(reward), terminated, truncated, self._info()

    def close(self) -> None:
        if not getattr(self, "_closed", True):
            self._closed = True
            p.disconnect(physicsClientId=self.client)

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: pybullet may already be gone
            pass

    # ------------------------------------------------------------------ helpers

    @property
    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the base, metres and radians."""
        d = self._drive
        return d.x, d.y, d.yaw

    def _sense(self) -> None:
        """Write the newest frame into the observation's last slot; update the metric ranges."""
        if self._laser is not None:
            fractions = self._laser.fractions(self.pose)
            self._scan, self._ranges = scan_and_ranges(fractions, self._max_range)
            if self.realism is not None:
                self._scan = self.realism.scan(self._scan, self._max_range, self.np_random)
                fractions = scan_fractions(self._scan, self._max_range)
                self._ranges = fractions * self._max_range
            self.layout.laser_frame(fractions, out=self._newest)
        else:
            d = self._drive
            frame = self._camera.frame(d.x, d.y, d.yaw)
            self._ranges = frame[self._centre_row] * self._row_to_range
            self._newest[:] = frame

    def to_go(self, straight: float) -> float:
        """The distance to the goal that Eq. 1's progress term reads: `straight` (the
        straight line, the paper's), or with sim.progress_distance = geodesic the shortest
        free path (common/sim/geodesic.py). Where the path is unknown for a step (no free
        cell around the robot) it keeps the last value: that step earns no progress."""
        if self._field is None or self.config.progress_distance != "geodesic":
            return straight
        d = self._field.distance(*self.pose[:2])
        return d if d < math.inf else self.to_go_distance

    def _write_state(self, v: float, w: float) -> float:
        """Write (v, w, goal vector in robot frame) into the observation; return the
        straight-line goal distance. With sim.goal_observation = path the vector points at
        the path's waypoint (GeodesicField.waypoint) and is as long as the path (where the path is unknown
        for a step, no free cell around the robot, it is the straight line)."""
        d = self._drive
        gx, gy, distance = goal_in_robot_frame(d.x, d.y, d.yaw, *self.goal)
        if self._shows_path:
            self._guidance_goal = np.array([gx, gy])
            if self._field is not None:
                point = self._field.waypoint(d.x, d.y)
                if point is not None:
                    px, py, _ = goal_in_robot_frame(d.x, d.y, d.yaw, *point)
                    length = self._field.distance(d.x, d.y)
                    gx, gy = path_goal_vector((px, py), length, (gx, gy))
        state = self._state  # element by element: cheaper than a slice from a tuple
        state[0], state[1], state[2], state[3] = v, w, gx, gy
        if self._trail is not None:
            self._trail.step((d.x, d.y, d.yaw), self._trail_out)
        return distance

    def _info(self) -> dict[str, Any]:
        info = {
            "distance": self.distance,
            "pose": self.pose,
            "goal": self.goal,
            "event": self.event,
            "ranges": self._ranges,
            "velocity": self.velocity,
            "steps": self.steps,
        }
        if self._laser is not None:
            info["scan"] = self._scan
        if self._shows_path:
            # The observation shows the path (sim.goal_observation): the goal in the robot's
            # frame for the guiding controllers, the straight line.
            info["guidance_goal"] = self._guidance_goal
        return info


def training_env(cfg: SimConfig) -> TurtlebotEnv:
    """The env an actor learns in: `cfg`'s, with sim.train_crash_margin (and
    train_margin_per_speed) as its crash margin (evaluations build a plain TurtlebotEnv,
    which counts only contact)."""
    return TurtlebotEnv(config=cfg, training=True)
