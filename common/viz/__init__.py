"""Rerun live view shared by all services.

One recording per run: every process logs into recording id ``sguide-<run-id>``
(`recording_id`), each through its own `rr.RecordingStream` (never the global one), so one
viewer shows all services and several `Viz` objects can coexist in a process.

Sinks (`VizConfig.sink`): ``save`` writes ``<run dir>/viz/<service>-<instance>.rrd``
(a numbered sibling if that exists, and the next numbered file each time one reaches
`file_mb`; open them together with ``rerun runs/<id>/viz/*.rrd``);
``spawn`` starts a local viewer on 127.0.0.1:`spawn_port`; ``connect`` streams to the viewer
at `url`; ``off`` makes every call a cheap no-op. A viewer that is absent never blocks or
crashes a service: setup errors become a `VizSinkWarning` and the file sink is used instead,
and a viewer that goes away later only severs the stream (see `common.viz.sinks`).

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
`controller` (0 DDPG, 1 PID, 2 OA; `CONTROLLER_COLORS`). Every pose is kept: an episode in
progress is re-logged whole at most `trajectory_hz` (and `max_hz`) times a second per actor,
and every episode is logged whole once when it ends (at its own env_step/episode; ended
episodes are sent together at the next `max_hz` slot or flush, so they appear up to
1/max_hz s later). Robot, laser, depth and goal are logged at the `max_hz` rate only.
What never changes on an entity (radii, labels, the laser's colour) is logged there once,
static; rows carry only what changes. Scalars are buffered and sent in columns
(`rr.send_columns`) every `scalar_period_s` (or 1/max_hz if longer); every value is kept.
Rerun's batcher flushes every `flush_tick_s` (fewer, bigger chunks: less CPU).

Entity paths::

    world                                     static y-up transform (2D views draw y down)
    world/static/arena, world/static/obstacles  LineStrips2D outlines
    world/actors/<a>/robot                    Points2D (radius 0.176 and label static, coloured by controller) + Arrows2D heading
    world/actors/<a>/laser                    LineStrips2D, one segment per beam from the robot
    world/actors/<a>/goal                     Ellipses2D, the current goal: the outline of the
                                              reach circle, under the trajectories (style static)
    world/actors/<a>/trajectory/<slot>        LineStrips2D: one two-point strip per step, coloured
                                              by its controller (width static); + Ellipses2D: the
                                              episode's goal, outlined; + Points2D, once ended: a
                                              marker at the last pose coloured by the event.
                                              Labels ("goal", the event) show on hover only.
                                              slot = episode mod keep_episodes (the episode
                                              itself when 0): the map shows the last
                                              keep_episodes episodes with no clearing and a
                                              bounded entity tree; each row's `episode`
                                              timeline says whose it is, scrubbing back shows
                                              older ones
    legend                                    Points2D, static: a labelled dot per controller,
                                              event and the goal (`world.LEGEND`), in its own view
    actors/<a>/depth                          DepthImage (metres)
    curves/usage/<a>/<ddpg|pid|oa>            share of the episode's steps per controller
    curves/usage/all/<ddpg|pid|oa>            overall shares (`usage_overall`, e.g. from the learner)
    curves/episode_return/<a>                 per episode, the guided return
    curves/success_rate/<a>                   guided success: rolling over success_window episodes
    curves/eval/<key>                         policy (DDPG-alone) evaluation (`eval_result`):
                                              success_rate, crash_rate, timeout_rate, mean_return
    learner/<key>                             critic_loss, actor_loss, switch_loss, baseline_loss,
                                              q_mean, switch_entropy, updates_per_s, weight_lag, ...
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

from sguide.common.config import VizConfig, check_section
from sguide.common.types import CONTROLLERS
from sguide.common.viz.arrow import arrows, ellipse_centers, line_strips, points
from sguide.common.viz.blueprint import default_blueprint
from sguide.common.viz.lazy import rr
from sguide.common.viz.scalars import KEY, ScalarBuffer, ScalarLogging
from sguide.common.viz.sinks import (
    APPLICATION_ID,
    DEFAULT_URL,
    FileBlueprints,
    VizSinkWarning,
    attach_connect,
    attach_save,
    attach_spawn,
    recording_id,
    rrd_path,
    warn_fallback,
)
from sguide.common.viz.world import (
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
    box_outline,
    default_angles,
    laser_rays,
    legend,
    segments,
    usage_shares,
    world_geometry,
)

__all__ = [
    "CONTROLLER_COLORS",
    "EVENT_COLORS",
    "Box",
    "Viz",
    "VizSinkWarning",
    "WorldGeometry",
    "recording_id",
]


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


@dataclass
class _Actor:
    """What a Viz keeps per actor, across episodes."""

    name: str  # the entity path part
    reached: deque  # reach (True) or not, of the last success_window episodes
    track: _Track | None = None  # the episode in progress
    sim_step: int = 0
    next_due: float = 0.0  # monotonic time of the next max_hz logging slot
    trajectory_due: float = 0.0  # ... and of the next trajectory_hz re-log of the open episode
    last_episode: int = -1
    angles: np.ndarray | None = None
    goal_shown: tuple[float, float] | None = None


class Viz(ScalarLogging):
    """One process's Rerun logger (see the module docstring)."""

    def __init__(
        self,
        rec: rr.RecordingStream | None,
        cfg: VizConfig,
        sink: str,
        path: Path | None = None,
        file_stem: tuple[str, int | str] | None = None,
        run_id: str = "",
    ):
        check_section(cfg, "viz", "Viz")
        self._rec = rec
        self.cfg = cfg
        self.sink = sink  # the sink in use after any fallback: save | spawn | connect | off
        self.path = path  # the .rrd file being written, for sink=save
        self.files = [path] if path is not None else []  # every .rrd file written, in order
        self._file_stem = file_stem  # (service, instance): the names of the next files
        self._run_id = run_id
        self._world: Any = None  # the world logged, logged again at the top of each new file
        self._next_file_retry = 0.0  # after a failed new file, when to try again
        self._blueprints: FileBlueprints | None = None  # made at the first new file
        self._period = 1.0 / cfg.max_hz
        self._trajectory_period = max(self._period, 1.0 / cfg.trajectory_hz)
        self._actors: dict[Any, _Actor] = {}  # by the id callers pass (and by its name)
        # Curves need no 10 Hz: one send_columns per path every scalar_period_s.
        scalar_period = max(self._period, cfg.scalar_period_s)
        self._scalars = ScalarBuffer(rec, scalar_period) if rec is not None else None
        self._styles = Styles() if rec is not None else None
        self._static_done: set[str] = set()  # entities whose constant style is logged (static)
        # Ended episodes not yet logged: (actor, env_step at the end, track), sent
        # together at the next max_hz slot (or flush): Rerun's code runs in bursts.
        self._ended: list[tuple[_Actor, int, _Track]] = []
        self._ended_due = 0.0

    def _actor(self, actor: int | str) -> _Actor:
        st = self._actors.get(actor)
        if st is None:
            name = _actor_name(actor)
            st = self._actors.get(name) or _Actor(
                name=name, reached=deque(maxlen=self.cfg.success_window)
            )
            self._actors[actor] = self._actors[name] = st
        return st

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
        check_section(cfg, "viz", "Viz")
        if cfg.sink == "off":
            return cls(None, cfg, "off")
        directory = (
            Path(cfg.dir)
            if cfg.dir
            else Path(run_dir if run_dir is not None else Path("runs") / run_id) / "viz"
        )
        # A long flush tick: fewer, bigger chunks, so Rerun's threads spend less CPU per row.
        batcher = rr.ChunkBatcherConfig(flush_tick=cfg.flush_tick_s)
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=rid, batcher_config=batcher)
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
        viz = cls(rec, cfg, sink, path, (service, instance), run_id)
        viz._log_file_header()
        return viz

    def _log_file_header(self) -> None:
        """What every file starts with, so each one opens on its own: the recording's name,
        the legend and the world (static rows)."""
        self._rec.send_recording_name(self._run_id)
        self._rec.log("legend", legend(), static=True)  # every process: the same static rows
        if self._world is not None:
            self.log_world(self._world)

    def _maybe_next_file(self, now: float) -> None:
        """sink=save: go on in the next numbered file once this one reaches viz.file_mb.
        The same RecordingStream gets a new FileSink, which ends the old file (its footer is
        written and the SDK frees the index it kept for it); a new stream per file would not
        do: rerun-sdk 0.46 keeps ~1.5 MB of every stream it opened (BENCHMARKS.md, soak), and
        so the blueprint of each file comes from one blueprint stream (`FileBlueprints`)."""
        # Called at most at the max_hz rate (and per scalars call): one stat() each time.
        if self.path is None or not self.cfg.file_mb or now < self._next_file_retry:
            return
        try:
            if self.path.stat().st_size < self.cfg.file_mb * 1e6:
                return
        except OSError:
            return
        self._log_ended()
        self._scalars.flush()
        service, instance = self._file_stem
        path = rrd_path(self.path.parent, service, instance)
        try:
            self._rec.flush(timeout_sec=2.0)
            if self._blueprints is None:
                self._blueprints = FileBlueprints(APPLICATION_ID, default_blueprint())
            self._blueprints.attach_file(self._rec, path)
        except Exception as e:  # a full disk, say: keep writing where it was
            warn_fallback(f"viz.file_mb: a new file {path}", e, f"going on in {self.path}")
            self._next_file_retry = now + 60.0
            return
        self.path = path
        self.files.append(path)
        # Static rows are per file: log them again (styles, legend, world, the goals shown).
        self._static_done.clear()
        self._scalars.restyle()
        for st in self._actors.values():
            st.goal_shown = None
        self._log_file_header()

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
        self._log_ended()
        for st in {id(st): st for st in self._actors.values()}.values():
            if st.track is not None:
                self._set_actor_time(st, st.track)
                self._log_trajectory(st, st.track)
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
        """Arena walls and obstacles, static. `world`: see `common.viz.world.world_geometry`."""
        if self._rec is None:
            return
        self._world = world
        geo = world_geometry(world)
        rec = self._rec
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        rec.log(
            "world/static/arena",
            rr.LineStrips2D([arena_outline(geo.arena_size)], colors=WALL_COLOR, radii=0.04),
            static=True,
        )
        if geo.boxes:
            outlines = [box_outline(b) for b in geo.boxes]
            rec.log(
                "world/static/obstacles",
                rr.LineStrips2D(outlines, colors=OBSTACLE_COLOR, radii=0.03),
                static=True,
            )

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
        st = self._actor(actor)
        if st.track is not None:  # the previous episode never ended: keep what it drew
            self._ended.append((st, st.sim_step, st.track))
        tr = st.track = _Track(episode=int(episode))
        if sim_step is not None:
            st.sim_step = int(sim_step)
        if pose is not None:
            tr.xy.append((float(pose[0]), float(pose[1])))
        if goal is not None:
            tr.goal = (float(goal[0]), float(goal[1]))
        st.last_episode = tr.episode

    def set_laser_angles(self, actor: int | str, angles: np.ndarray) -> None:
        """Beam bearings (radians, relative to the heading) of `actor`'s ranges, e.g.
        `env.layout.beam_angles()`; without it ranges are spread over 240 degrees."""
        if self._rec is None:
            return
        self._actor(actor).angles = np.asarray(angles, dtype=np.float64).reshape(-1)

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
            raise ValueError(
                f"viz.step: controller must be 0 (ddpg), 1 (pid) or 2 (oa), got {controller!r}"
            )
        st = self._actors.get(actor) or self._actor(actor)
        tr = st.track
        if tr is None:  # no episode_start: this pose starts an episode, it has no segment yet
            self.episode_start(actor, st.last_episode + 1, goal=goal, pose=pose)
            tr = st.track
        else:
            tr.xy.append((float(pose[0]), float(pose[1])))
            tr.controllers.append(int(controller))
        st.sim_step = int(sim_step) if sim_step is not None else st.sim_step + 1
        if angles is not None:
            st.angles = np.asarray(angles, dtype=np.float64).reshape(-1)
        if goal is not None and tr.goal is None:
            tr.goal = (float(goal[0]), float(goal[1]))
        now = time.monotonic()
        if now < st.next_due:
            return
        st.next_due = now + self._period
        if goal is not None:  # a goal that moved mid-episode is picked up here, at the max_hz rate
            tr.goal = (float(goal[0]), float(goal[1]))
        self._log_ended()
        self._set_actor_time(st, tr)
        if tr.goal is not None and tr.goal != st.goal_shown:
            self._log_goal(st, tr.goal)
        self._log_robot(st, pose, controller, ranges, depth)
        if now >= st.trajectory_due:
            st.trajectory_due = now + self._trajectory_period
            self._log_trajectory(st, tr)
        self._scalars.maybe_flush(now)
        self._maybe_next_file(now)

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
            raise ValueError(
                f"viz.episode_end: event must be one of {', '.join(EVENTS)}, got {event!r}"
            )
        st = self._actor(actor)
        tr = st.track or _Track(episode=st.last_episode + 1)
        st.track = None
        st.last_episode = tr.episode
        if sim_step is not None:
            st.sim_step = int(sim_step)
        shares = usage_shares(usage, tr.controllers)
        tr.event = event
        self._ended.append((st, st.sim_step, tr))
        if time.monotonic() >= self._ended_due:  # no step() calls to carry them: bound the wait
            self._log_ended()
        st.reached.append(event == "reach")
        steps = (st.sim_step, tr.episode)
        timelines = ("env_step", "episode")
        name, add = st.name, self._scalars.add
        add(
            f"curves/episode_return/{name}",
            episode_return,
            timelines,
            steps,
            name=f"guided return (actor {name})",
        )
        add(
            f"curves/success_rate/{name}",
            sum(st.reached) / len(st.reached),
            timelines,
            steps,
            name=f"guided success (actor {name})",
        )
        for i, ctl in enumerate(CONTROLLERS):
            add(
                f"curves/usage/{name}/{ctl}",
                shares[i],
                timelines,
                steps,
                color=CONTROLLER_COLORS[i],
            )

    # ------------------------------------------------------------------ actor loop hook
    def observe(self, event: str, **data: Any) -> None:
        """`services.actor.loop.StepObserver`: map the loop's events onto this API."""
        if self._rec is None:
            return
        info = data.get("info") or {}
        actor = data.get("actor", 0)
        if event == "episode_start":
            episode = data.get("episode", self._actor(actor).last_episode + 1)
            self.episode_start(actor, episode, info.get("goal"), info.get("pose"))
        elif event == "step":
            self.step(
                actor,
                info["pose"],
                int(data["controller"]),
                info.get("ranges"),
                None,
                info.get("depth"),
                goal=info.get("goal"),
            )
        elif event == "episode_end":
            s = data["summary"]
            self.episode_end(actor, s.event, s.episode_return, s.usage)

    # ------------------------------------------------------------------ internals
    def _log_ended(self) -> None:
        """Log the whole trajectory (and end marker) of every episode that ended since the
        last call, each at its own env_step/episode."""
        self._ended_due = time.monotonic() + self._period
        ended, self._ended = self._ended, []
        for st, sim_step, tr in ended:
            self._rec.set_time("env_step", sequence=sim_step)
            self._rec.set_time("episode", sequence=tr.episode)
            self._log_trajectory(st, tr)

    def _trajectory_path(self, st: _Actor, tr: _Track) -> str:
        keep = self.cfg.keep_episodes
        return f"world/actors/{st.name}/trajectory/{tr.episode % keep if keep else tr.episode}"

    def _set_actor_time(self, st: _Actor, tr: _Track) -> None:
        self._rec.set_time("env_step", sequence=st.sim_step)
        self._rec.set_time("episode", sequence=tr.episode)

    def _log_static_once(self, path: str, parts: Any) -> None:
        """Constant style of `path` (radii, labels, ...), logged static the first time:
        rows then carry only what changes, fewer components for Rerun to convert."""
        if path not in self._static_done:
            self._static_done.add(path)
            self._rec.log(path, parts() if callable(parts) else parts, static=True)

    def _log_goal(self, st: _Actor, goal: tuple[float, float]) -> None:
        st.goal_shown = goal
        path = f"world/actors/{st.name}/goal"
        self._log_static_once(path, lambda: self._styles.goal(st.name))
        self._rec.log(path, ellipse_centers(np.array([goal])))

    def _log_robot(self, st: _Actor, pose: Any, controller: int, ranges: Any, depth: Any) -> None:
        name = st.name
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        xy = np.array([[x, y]], dtype=np.float32)
        heading = np.array([[0.4 * math.cos(yaw), 0.4 * math.sin(yaw)]], dtype=np.float32)
        path = f"world/actors/{name}/robot"
        self._log_static_once(path, lambda: self._styles.robot(name))
        self._rec.log(
            path, [*points(xy), *arrows(xy, heading), *self._styles.robot_colors(controller)]
        )
        if ranges is not None:
            r = np.asarray(ranges, dtype=np.float64).reshape(-1)
            if st.angles is None or len(st.angles) != len(r):
                st.angles = default_angles(len(r))
            rays = laser_rays(x, y, yaw, r, st.angles)
            path = f"world/actors/{name}/laser"
            self._log_static_once(path, self._styles.laser)
            self._rec.log(path, line_strips(rays))
        if depth is not None:
            self._rec.log(
                f"actors/{name}/depth",
                rr.DepthImage(np.asarray(depth, dtype=np.float32), meter=1.0),
            )

    def _log_trajectory(self, st: _Actor, tr: _Track) -> None:
        """One row, one log call: every segment so far (coloured by controller), the
        episode's goal (an outlined circle) and, once it ended, the end marker (Points2D)."""
        parts: list = []
        if tr.controllers:
            colors = PACKED_CONTROLLER_COLORS[np.asarray(tr.controllers, dtype=np.int64)]
            parts += line_strips(segments(np.asarray(tr.xy, dtype=np.float32)), colors)
        if tr.goal is not None:
            parts += ellipse_centers(np.array([tr.goal]))
        if tr.event is not None and tr.xy:
            parts += [*points(np.array([tr.xy[-1]])), *self._styles.end(tr.event)]
        if parts:
            path = self._trajectory_path(st, tr)
            self._log_static_once(path, self._styles.trajectory)
            self._rec.log(path, parts)
