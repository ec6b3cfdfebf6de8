"""Rerun live view shared by all services.

One recording per run: every process logs into recording id ``sguide-<run-id>``
(`recording_id`), each through its own `rr.RecordingStream` (never the global one), so one
viewer shows all services and several `Viz` objects can coexist in a process.

Sinks (`VizConfig.sink`): ``save`` writes ``<run dir>/viz/<service>-<instance>.rrd``
(a numbered sibling if that exists; open them together with ``rerun runs/<id>/viz/*.rrd``);
``spawn`` starts a local viewer on 127.0.0.1:`spawn_port`; ``connect`` streams to the viewer
at `url`; ``off`` makes every call a cheap no-op. A viewer that is absent never blocks or
crashes a service: setup errors become a `VizSinkWarning` and the file sink is used instead,
and a viewer that goes away later only severs the stream (see `common.viz_sinks`).

API (call from one thread per `Viz`)::

    viz = Viz.open(cfg.viz, run_id, service="actor", instance=0, run_dir=Path("runs/r1"))
    viz.log_world(world)                              # static: arena, walls, obstacles
    viz.episode_start(actor, episode, goal=(x, y), pose=(x, y, yaw))
    viz.set_laser_angles(actor, env.layout.beam_angles())   # once; else 240 degrees spread
    viz.step(actor, pose, controller, ranges=None, angles=None, depth=None, sim_step=None)
    viz.episode_end(actor, event, episode_return, usage=None)   # event: reach|crash|timeout
    viz.scalars({"learner/critic_loss": 0.1}, step, timeline="update")
    viz.log_scalars("replay", {"size": 1e4}, step, timeline="replay_step")
    viz.learner_stats(stats, update); viz.eval_result(result, env_step); viz.usage_overall(p, step)
    viz.observe(event, **data)                        # services.actor.loop StepObserver hook
    viz.close()                                       # flush and finalise the file

`step` gives the pose *after* the step; the segment that led to it is coloured by
`controller` (0 DDPG, 1 PID, 2 OA; `CONTROLLER_COLORS`). Every pose is kept: the trajectory
is re-logged whole at most `max_hz` times a second per actor and at episode end, while
robot, laser, depth and goal are logged at that rate only.
Scalars are buffered and sent in columns (`rr.send_columns`) at most twice a second (or
`max_hz` if lower); every value is kept.

Entity paths::

    world                                     static y-up transform (2D views draw y down)
    world/static/arena, world/static/obstacles  LineStrips2D outlines
    world/actors/<a>/robot                    Points2D (radius 0.176, coloured by controller) + Arrows2D heading
    world/actors/<a>/laser                    LineStrips2D, one segment per beam from the robot
    world/actors/<a>/goal                     Points2D, the current goal
    world/actors/<a>/trajectory/<slot>        LineStrips2D: one two-point strip per step, coloured
                                              by its controller; + Points2D: the episode's goal
                                              (label "goal") and, once ended, a marker at the
                                              last pose labelled and coloured by the event.
                                              slot = episode mod keep_episodes (the episode
                                              itself when 0): the map shows the last
                                              keep_episodes episodes with no clearing and a
                                              bounded entity tree; each row's `episode`
                                              timeline says whose it is, scrubbing back shows
                                              older ones
    actors/<a>/depth                          DepthImage (metres)
    curves/usage/<a>/<ddpg|pid|oa>            share of the episode's steps per controller
    curves/usage/all/<ddpg|pid|oa>            overall shares (`usage_overall`, e.g. from the learner)
    curves/episode_return/<a>, curves/success_rate/<a>   per episode (rolling success window)
    curves/eval/<key>                         DDPG-alone evaluation (success_rate, crash_rate, ...)
    learner/<key>                             critic_loss, actor_loss, mean_q, switch_entropy,
                                              baseline_error, updates_per_s, weight_lag, ...
    replay/<key>                              size, insert_rate, sample_rate, ...

Timelines: ``env_step`` (the actor's env steps), ``episode`` (the actor's episode index),
``update`` (learner updates), and Rerun's ``log_time`` (wall clock, shared by all processes;
the default blueprint shows it).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from common.config import VizConfig
from common.types import CONTROLLERS
from common.viz_blueprint import default_blueprint
from common.viz_scalars import KEY, ScalarBuffer, ScalarLogging
from common.viz_sinks import (
    APPLICATION_ID,
    DEFAULT_URL,
    VizSinkWarning,
    attach_connect,
    attach_save,
    attach_spawn,
    recording_id,
    rrd_path,
    warn_fallback,
)
from common.viz_world import (
    CONTROLLER_COLORS,
    EVENT_COLORS,
    EVENTS,
    OBSTACLE_COLOR,
    PACKED_CONTROLLER_COLORS,
    WALL_COLOR,
    Box,
    Styles,
    WorldGeometry,
    arena_outline,
    batches,
    box_outline,
    default_angles,
    laser_rays,
    segments,
    strips_array,
    usage_shares,
    world_geometry,
)

SCALAR_PERIOD_S = 0.5

__all__ = [
    "CONTROLLER_COLORS", "EVENT_COLORS", "Box", "Viz", "VizSinkWarning", "WorldGeometry", "recording_id",
]


def _check_config(cfg: VizConfig) -> None:
    if cfg.sink not in ("save", "spawn", "connect", "off"):
        raise ValueError(f"viz.sink = {cfg.sink!r} is not one of save, spawn, connect, off")
    if not cfg.max_hz > 0:
        raise ValueError(f"viz.max_hz must be > 0, got {cfg.max_hz!r}")
    if cfg.keep_episodes < 0 or cfg.success_window < 1:
        raise ValueError("viz.keep_episodes must be >= 0 and viz.success_window >= 1")


def _actor_name(actor: int | str) -> str:
    name = str(actor)
    if not KEY.match(name) or "/" in name:
        raise ValueError(f"viz: actor id {actor!r} must be letters, digits, '_', '-' or '.'")
    return name


@dataclass
class _Track:
    """One actor's episode in progress: every pose since the start, and who drove."""

    episode: int
    xy: list = field(default_factory=list)  # [(x, y)]: start pose, then one per step
    controllers: list = field(default_factory=list)  # controllers[i] drove xy[i] -> xy[i+1]
    goal: tuple[float, float] | None = None
    event: str | None = None  # set when the episode has ended


class Viz(ScalarLogging):
    """One process's Rerun logger (see the module docstring)."""

    def __init__(self, rec: rr.RecordingStream | None, cfg: VizConfig, sink: str, path: Path | None = None):
        _check_config(cfg)
        self._rec = rec
        self.cfg = cfg
        self.sink = sink  # the sink in use after any fallback: save | spawn | connect | off
        self.path = path  # the .rrd file for sink=save
        self._period = 1.0 / cfg.max_hz
        self._tracks: dict[str, _Track] = {}
        self._sim_step: dict[str, int] = {}
        self._angles: dict[str, np.ndarray] = {}
        self._next_due: dict[str, float] = {}  # per actor, across episodes: the max_hz slot
        self._goal_shown: dict[str, tuple[float, float]] = {}
        self._last_episode: dict[str, int] = {}
        self._reached: dict[str, deque] = {}
        # Curves need no 10 Hz: at most two sends a second (one send_columns per path each).
        scalar_period = max(self._period, SCALAR_PERIOD_S)
        self._scalars = ScalarBuffer(rec, scalar_period) if rec is not None else None
        self._styles = Styles() if rec is not None else None

    # ------------------------------------------------------------------ opening / closing
    @classmethod
    def open(
        cls,
        cfg: VizConfig,
        run_id: str,
        service: str,
        instance: int | str = 0,
        run_dir: str | Path | None = None,
    ) -> Viz:
        """A Viz for one process of run `run_id`; never raises for an absent viewer."""
        rid = recording_id(run_id)
        _check_config(cfg)
        if cfg.sink == "off":
            return cls(None, cfg, "off")
        directory = Path(cfg.dir) if cfg.dir else Path(run_dir if run_dir is not None else Path("runs") / run_id) / "viz"
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid)
        blueprint = default_blueprint()
        sink, path = cfg.sink, None
        try:
            if sink == "connect":
                attach_connect(rec, cfg.url or DEFAULT_URL, blueprint)
            elif sink == "spawn":
                attach_spawn(rec, cfg.spawn_port, blueprint)
        except Exception as e:  # any setup failure: warn and keep the data in a file
            warn_fallback(f"sink={sink}", e, f"saving to {directory} instead")
            sink = "save"
        if sink == "save":
            try:
                path = attach_save(rec, rrd_path(directory, service, instance), blueprint)
            except Exception as e:
                warn_fallback("sink=save", e, "visualisation is off")
                return cls(None, cfg, "off")
        rec.send_recording_name(run_id)
        return cls(rec, cfg, sink, path)

    @classmethod
    def disabled(cls) -> Viz:
        return cls(None, VizConfig(sink="off"), "off")

    @property
    def enabled(self) -> bool:
        return self._rec is not None

    def flush(self) -> None:
        """Send what is buffered (scalars, open trajectories) and wait briefly for it."""
        if self._rec is None:
            return
        for actor, tr in self._tracks.items():
            self._set_actor_time(actor, tr)
            self._log_trajectory(actor, tr)
        self._scalars.flush()
        try:
            self._rec.flush(timeout_sec=2.0)
        except Exception:  # a severed viewer: data is dropped, the service goes on
            pass

    def close(self) -> None:
        """Flush, finalise the file sink, and turn every later call into a no-op."""
        if self._rec is None:
            return
        self.flush()
        rec, self._rec = self._rec, None
        try:
            rec.disconnect()  # finalises a file sink (footer); a severed gRPC sink returns at once
        except Exception:
            pass

    def __enter__(self) -> Viz:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ world and episodes
    def log_world(self, world: Any) -> None:
        """Arena walls and obstacles, static. `world`: see `common.viz_world.world_geometry`."""
        if self._rec is None:
            return
        geo = world_geometry(world)
        rec = self._rec
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log("world/static/arena", rr.LineStrips2D([arena_outline(geo.arena_size)], colors=WALL_COLOR, radii=0.04), static=True)
        if geo.boxes:
            outlines = [box_outline(b) for b in geo.boxes]
            rec.log("world/static/obstacles", rr.LineStrips2D(outlines, colors=OBSTACLE_COLOR, radii=0.03), static=True)

    def episode_start(
        self,
        actor: int | str,
        episode: int,
        goal: Any = None,
        pose: Any = None,
        sim_step: int | None = None,
    ) -> None:
        """A new episode of `actor` starts at `pose` (x, y, yaw) with `goal` (x, y)."""
        if self._rec is None:
            return
        name = _actor_name(actor)
        if name in self._tracks:  # the previous episode never ended: keep what it drew
            old = self._tracks.pop(name)
            self._set_actor_time(name, old)
            self._log_trajectory(name, old)
        tr = _Track(episode=int(episode))
        self._tracks[name] = tr
        if sim_step is not None:
            self._sim_step[name] = int(sim_step)
        if pose is not None:
            tr.xy.append((float(pose[0]), float(pose[1])))
        if goal is not None:
            tr.goal = (float(goal[0]), float(goal[1]))
        self._last_episode[name] = tr.episode
        self._set_actor_time(name, tr)

    def set_laser_angles(self, actor: int | str, angles: np.ndarray) -> None:
        """Beam bearings (radians, relative to the heading) of `actor`'s ranges, e.g.
        `env.layout.beam_angles()`; without it ranges are spread over 240 degrees."""
        if self._rec is None:
            return
        self._angles[_actor_name(actor)] = np.asarray(angles, dtype=np.float64).reshape(-1)

    def step(
        self,
        actor: int | str,
        pose: Any,
        controller: int,
        ranges: np.ndarray | None = None,
        angles: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        sim_step: int | None = None,
        goal: Any = None,
    ) -> None:
        """One env step of `actor`; cheap unless its `max_hz` slot is due."""
        if self._rec is None:
            return
        if controller not in (0, 1, 2):
            raise ValueError(f"viz.step: controller must be 0 (ddpg), 1 (pid) or 2 (oa), got {controller!r}")
        name = str(actor)
        tr = self._tracks.get(name)
        if tr is None:  # no episode_start: this pose starts an episode, it has no segment yet
            self.episode_start(actor, self._next_episode(name), goal=goal, pose=pose, sim_step=sim_step)
            tr = self._tracks[name]
            if sim_step is None:
                self._sim_step[name] = self._sim_step.get(name, 0) + 1
        else:
            tr.xy.append((float(pose[0]), float(pose[1])))
            tr.controllers.append(int(controller))
            self._sim_step[name] = int(sim_step) if sim_step is not None else self._sim_step.get(name, 0) + 1
        if angles is not None:
            self._angles[name] = np.asarray(angles, dtype=np.float64)
        if goal is not None and tr.goal is None:
            tr.goal = (float(goal[0]), float(goal[1]))
        now = time.monotonic()
        if now < self._next_due.get(name, 0.0):
            return
        self._next_due[name] = now + self._period
        if goal is not None:  # a goal that moved mid-episode is picked up here, at the max_hz rate
            tr.goal = (float(goal[0]), float(goal[1]))
        self._set_actor_time(name, tr)
        if tr.goal is not None and tr.goal != self._goal_shown.get(name):
            self._log_goal(name, tr.goal)
        self._log_robot(name, pose, controller, ranges, depth)
        self._log_trajectory(name, tr)
        self._scalars.maybe_flush(now)

    def episode_end(
        self,
        actor: int | str,
        event: str,
        episode_return: float,
        usage: np.ndarray | None = None,
        sim_step: int | None = None,
    ) -> None:
        """Log the whole trajectory, the end marker, return, usage shares and success rate.

        `usage`: per-controller shares or counts [3] (normalised here); None counts the
        controllers given to `step` this episode."""
        if self._rec is None:
            return
        if event not in EVENT_COLORS:
            raise ValueError(f"viz.episode_end: event must be one of {', '.join(EVENTS)}, got {event!r}")
        name = _actor_name(actor)
        tr = self._tracks.pop(name, None) or _Track(episode=self._next_episode(name))
        if sim_step is not None:
            self._sim_step[name] = int(sim_step)
        shares = usage_shares(usage, tr.controllers)
        tr.event = event
        self._set_actor_time(name, tr)
        self._log_trajectory(name, tr)
        reached = self._reached.setdefault(name, deque(maxlen=self.cfg.success_window))
        reached.append(event == "reach")
        steps = (self._sim_step.get(name, 0), tr.episode)
        timelines = ("env_step", "episode")
        self._scalars.add(f"curves/episode_return/{name}", float(episode_return), timelines, steps)
        self._scalars.add(f"curves/success_rate/{name}", sum(reached) / len(reached), timelines, steps)
        for i, ctl in enumerate(CONTROLLERS):
            self._scalars.add(f"curves/usage/{name}/{ctl}", float(shares[i]), timelines, steps, color=CONTROLLER_COLORS[i])

    # ------------------------------------------------------------------ actor loop hook
    def observe(self, event: str, **data: Any) -> None:
        """`services.actor.loop.StepObserver`: map the loop's events onto this API."""
        if self._rec is None:
            return
        info = data.get("info") or {}
        actor = data.get("actor", 0)
        if event == "episode_start":
            self.episode_start(actor, data.get("episode", self._next_episode(str(actor))), info.get("goal"), info.get("pose"))
        elif event == "step":
            self.step(actor, info["pose"], int(data["controller"]), info.get("ranges"), None, info.get("depth"), goal=info.get("goal"))
        elif event == "episode_end":
            s = data["summary"]
            self.episode_end(actor, s.event, s.episode_return, s.usage)

    # ------------------------------------------------------------------ internals
    def _next_episode(self, name: str) -> int:
        return self._last_episode.get(name, -1) + 1

    def _set_actor_time(self, name: str, tr: _Track) -> None:
        self._rec.set_time("env_step", sequence=self._sim_step.get(name, 0))
        self._rec.set_time("episode", sequence=tr.episode)

    def _log_goal(self, name: str, goal: tuple[float, float]) -> None:
        self._goal_shown[name] = goal
        xy = np.array([goal], dtype=np.float32)
        self._rec.log(f"world/actors/{name}/goal", batches(rr.Points2D.from_fields(positions=xy), self._styles.goal(name)))

    def _log_robot(self, name: str, pose: Any, controller: int, ranges: Any, depth: Any) -> None:
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        xy = np.array([[x, y]], dtype=np.float32)
        heading = np.array([[0.4 * math.cos(yaw), 0.4 * math.sin(yaw)]], dtype=np.float32)
        self._rec.log(
            f"world/actors/{name}/robot",
            batches(
                rr.Points2D.from_fields(positions=xy),
                rr.Arrows2D.from_fields(origins=xy, vectors=heading),
                self._styles.robot(name, controller),
            ),
        )
        if ranges is not None:
            r = np.asarray(ranges, dtype=np.float64).reshape(-1)
            angles = self._angles.get(name)
            if angles is None or len(angles) != len(r):
                angles = self._angles[name] = default_angles(len(r))
            rays = strips_array(laser_rays(x, y, yaw, r, angles))
            self._rec.log(f"world/actors/{name}/laser", batches(rr.LineStrips2D.from_fields(strips=rays), self._styles.laser))
        if depth is not None:
            self._rec.log(f"actors/{name}/depth", rr.DepthImage(np.asarray(depth, dtype=np.float32), meter=1.0))

    def _log_trajectory(self, name: str, tr: _Track) -> None:
        """One row: every segment so far (coloured by controller), plus the episode's goal and,
        once it ended, the end marker, as Points2D. One log call per row keeps it cheap."""
        parts: list = []
        if tr.controllers:
            strips = strips_array(segments(np.asarray(tr.xy, dtype=np.float32)))
            colors = PACKED_CONTROLLER_COLORS[np.asarray(tr.controllers, dtype=np.int64)]
            parts += [rr.LineStrips2D.from_fields(strips=strips, colors=colors), self._styles.trajectory]
        event = tr.event if tr.xy else None
        marks = ([tr.goal] if tr.goal is not None else []) + ([tr.xy[-1]] if event is not None else [])
        if marks:
            parts += [
                rr.Points2D.from_fields(positions=np.array(marks, dtype=np.float32)),
                self._styles.marks(tr.goal is not None, event),
            ]
        if parts:
            keep = self.cfg.keep_episodes
            slot = tr.episode % keep if keep else tr.episode
            self._rec.log(f"world/actors/{name}/trajectory/{slot}", batches(*parts))
