"""The Rerun live view: log through the real API into real .rrd files, read them back.

Nothing here is timed: the subprocess tests carry a generous timeout only so that a hang
fails instead of blocking the suite.
"""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from helpers import end_process

from sguide.common.config import VizConfig
from sguide.common.types import DDPG, OA, PID
from sguide.common.viz import (
    CONTROLLER_COLORS,
    EVENT_COLORS,
    Box,
    Viz,
    VizSinkWarning,
    WorldGeometry,
)
from sguide.common.viz.read import (
    decode_trajectory,
    episode_marks,
    episode_rows,
    last_with,
    read_rrd,
    recording_ids,
    scalar_series,
    trajectories,
    unpack_color,
)
from sguide.common.viz.world import GOAL_COLOR, GOAL_RADIUS, world_geometry

REPO = Path(__file__).resolve().parents[1]
WORLD = WorldGeometry(
    arena_size=(8.0, 8.0), boxes=(Box((0.0, 1.25), (1.0, 0.5)), Box((1.75, 0.0), (0.5, 2.0), 0.3))
)


def scripted_episode(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Poses [n+1, 3] of a wandering robot and the controller of each of its n steps,
    switching every 5 steps as the switch does (with repeats, so runs merge)."""
    rng = np.random.default_rng(seed)
    poses = np.zeros((n + 1, 3))
    for t in range(n):
        x, y, yaw = poses[t]
        poses[t + 1] = (
            x + 0.04 * math.cos(yaw),
            y + 0.04 * math.sin(yaw),
            yaw + rng.normal(0, 0.2),
        )
    decisions = rng.integers(0, 3, size=(n + 4) // 5)
    return poses, np.repeat(decisions, 5)[:n]


def log_scripted_episode(
    viz: Viz, episode: int, n: int, event: str, ret: float, pause_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Log `scripted_episode(n, seed=episode)` for actor 0 (goal (3, 3)), each step
    `pause_s` apart; returns its (poses, controllers)."""
    poses, ctl = scripted_episode(n, seed=episode)
    viz.episode_start(0, episode, goal=(3, 3), pose=poses[0])
    for t in range(n):
        viz.step(0, poses[t + 1], int(ctl[t]))
        if pause_s:
            time.sleep(pause_s)
    viz.episode_end(0, event, ret)
    return poses, ctl


def open_save(
    tmp_path: Path, run_id: str = "t1", service: str = "actor", instance: int | str = 0, **cfg
) -> Viz:
    viz = Viz.open(VizConfig(sink="save", **cfg), run_id, service, instance, run_dir=tmp_path)
    assert viz.sink == "save" and viz.path is not None
    return viz


def test_saved_recording_holds_world_episode_and_curves(tmp_path: Path) -> None:
    poses, ctl = scripted_episode(120)
    ranges = np.random.default_rng(1).uniform(0.3, 5.6, size=(120, 40))
    viz = open_save(tmp_path, max_hz=2.0)
    viz.log_world(WORLD)
    started = time.monotonic()
    viz.episode_start(0, 0, goal=(3.0, -2.5), pose=poses[0])
    for t in range(120):
        viz.step(0, poses[t + 1], int(ctl[t]), ranges=ranges[t], sim_step=t + 1)
    elapsed = time.monotonic() - started
    viz.episode_end(0, "reach", 4.25)
    viz.close()

    assert viz.path == tmp_path / "viz" / "actor-0.rrd"
    assert recording_ids(viz.path) == ["sguide-t1"]
    import rerun as rr

    assert rr.chunk.RrdReader(viz.path).blueprints(), (
        "the default blueprint is saved with the recording"
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # close() finalised the file: it has its footer
        rr.chunk.RrdReader(viz.path).store()
    rows = read_rrd(viz.path)
    for entity in (
        "world/static/arena",
        "world/static/obstacles",
        "world/actors/0/robot",
        "world/actors/0/laser",
        "world/actors/0/goal",
        "world/actors/0/trajectory/0",
        "curves/usage/0/ddpg",
        "curves/usage/0/pid",
        "curves/usage/0/oa",
        "curves/episode_return/0",
        "curves/success_rate/0",
    ):
        assert entity in rows, entity

    # Static world: arena outline corners and one outline per box.
    arena = rows["world/static/arena"][0]
    assert arena["static"]
    assert np.allclose(np.abs(np.asarray(arena["LineStrips2D:strips"][0])), 4.0)
    assert len(rows["world/static/obstacles"][0]["LineStrips2D:strips"]) == 2

    # Rate-limited entities: at most one per 1/max_hz slot (plus the first), and the last
    # logged robot position is one of the poses fed in.
    robot_rows = [r for r in rows["world/actors/0/robot"] if r.get("Points2D:positions")]
    assert 1 <= len(robot_rows) <= math.floor(elapsed * 2.0) + 1 < 120
    logged_xy = np.asarray(robot_rows[-1]["Points2D:positions"][0])
    step_of_row = robot_rows[-1]["env_step"]
    assert np.allclose(logged_xy, poses[step_of_row, :2], atol=1e-5)
    laser = last_with(rows["world/actors/0/laser"], "LineStrips2D:strips")
    rays = np.asarray(laser["LineStrips2D:strips"])
    assert rays.shape == (40, 2, 2)
    assert np.allclose(
        np.linalg.norm(rays[:, 1] - rays[:, 0], axis=1), ranges[laser["env_step"] - 1], atol=1e-4
    )
    assert np.allclose(rays[:, 0], poses[laser["env_step"], :2], atol=1e-5)

    # The trajectory is complete despite the rate limit, and coloured by controller.
    points, controllers = trajectories(rows, 0)[0]
    assert np.allclose(points, poses[:, :2], atol=1e-5)
    assert controllers.tolist() == ctl.tolist()
    final = episode_rows(rows, 0)[0]
    strip_colors = [unpack_color(c)[:3] for c in final["LineStrips2D:colors"]]
    assert set(strip_colors) <= set(CONTROLLER_COLORS)

    assert final["Points2D:labels"] == ["reach"]
    assert final["Points2D:show_labels"] == [False], "labels on hover: the map stays readable"
    # Constant styles sit in one static row per entity, so each temporal row carries only data.
    styles = [r for r in rows["world/actors/0/trajectory/0"] if r["static"]]
    assert len(styles) == 1 and styles[0]["LineStrips2D:radii"] == [pytest.approx(0.03)]
    # No Points2D part in it: the viewer would draw the goal's centre as a point of its own.
    assert not any(k.startswith("Points2D:") for k in styles[0] if styles[0][k] is not None)
    assert [r["Points2D:labels"] for r in rows["world/actors/0/robot"] if r["static"]] == [["0"]]
    marks = episode_marks(final)
    assert np.allclose(marks["reach"], poses[-1, :2], atol=1e-5), "end marker at the last pose"
    assert np.allclose(marks["goal"], (3.0, -2.5))
    assert unpack_color(final["Points2D:colors"][0])[:3] == EVENT_COLORS["reach"]
    # Goals are outlines of the reach circle, thin, drawn under the trajectories (Ellipses2D:
    # draw order 10 < 20 of lines), with their label on hover only.
    for entity in ("world/actors/0/goal", "world/actors/0/trajectory/0"):
        (style,) = [r for r in rows[entity] if r["static"]]
        assert style["Ellipses2D:half_sizes"] == [[pytest.approx(GOAL_RADIUS)] * 2]
        assert style["Ellipses2D:line_radii"][0] < style.get("LineStrips2D:radii", [0.03])[0]
        assert style["Ellipses2D:show_labels"] == [False]
        assert style.get("Ellipses2D:draw_order") is None
    goal = last_with(rows["world/actors/0/goal"], "Ellipses2D:centers")
    assert np.allclose(goal["Ellipses2D:centers"][0], (3.0, -2.5))
    # The legend: one labelled dot per controller, end event and the goal, in their colours.
    (legend,) = rows["legend"]
    assert legend["static"]
    assert legend["Points2D:labels"] == ["DDPG", "PID", "OA", "reach", "crash", "timeout", "goal"]
    assert [unpack_color(c)[:3] for c in legend["Points2D:colors"]] == [
        *CONTROLLER_COLORS,
        *EVENT_COLORS.values(),
        GOAL_COLOR,
    ]

    # Curves: usage shares per controller sum to 1 and match the controllers fed in.
    shares = [
        scalar_series(rows[f"curves/usage/0/{c}"], "episode")[1] for c in ("ddpg", "pid", "oa")
    ]
    assert all(len(s) == 1 for s in shares)
    got = np.array([s[0] for s in shares])
    assert got.sum() == pytest.approx(1.0)
    assert np.allclose(got, np.bincount(ctl, minlength=3) / len(ctl))
    assert scalar_series(rows["curves/episode_return/0"], "episode")[1].tolist() == [4.25]
    assert scalar_series(rows["curves/success_rate/0"], "env_step") == (
        pytest.approx([120]),
        pytest.approx([1.0]),
    )


def test_every_scalar_arrives_in_order_despite_batching(tmp_path: Path) -> None:
    viz = open_save(tmp_path, service="learner")
    losses = np.random.default_rng(2).normal(size=500)
    for u in range(500):
        viz.learner_stats({"critic_loss": losses[u], "updates_per_s": 100.0 + u}, update=u)
    viz.eval_result({"success_rate": 0.68, "crash_rate": 0.2, "episodes": 100}, env_step=20000)
    viz.usage_overall(np.array([6, 3, 1]), step=20000)
    viz.replay_stats({"size": 1234, "insert_rate": 50.5}, step=7)
    viz.close()

    rows = read_rrd(viz.path)
    steps, values = scalar_series(rows["learner/critic_loss"], "update")
    assert steps.tolist() == list(range(500))
    assert np.allclose(values, losses)
    assert scalar_series(rows["learner/updates_per_s"], "update")[1][-1] == pytest.approx(599.0)
    assert scalar_series(rows["curves/eval/success_rate"], "env_step")[1].tolist() == [0.68]
    assert scalar_series(rows["curves/eval/episodes"], "env_step")[1].tolist() == [100.0]
    overall = [
        scalar_series(rows[f"curves/usage/all/{c}"], "env_step")[1][0]
        for c in ("ddpg", "pid", "oa")
    ]
    assert np.allclose(overall, [0.6, 0.3, 0.1])
    assert scalar_series(rows["replay/size"], "replay_step")[1].tolist() == [1234.0]


def test_services_share_one_recording_and_never_overwrite(tmp_path: Path) -> None:
    actor = open_save(tmp_path, run_id="shared", service="actor", instance=3)
    learner = open_save(tmp_path, run_id="shared", service="learner")
    respawned = open_save(tmp_path, run_id="shared", service="actor", instance=3)
    actor.step(3, (0.0, 0.0, 0.0), DDPG)
    actor.step(3, (0.1, 0.0, 0.0), PID)
    learner.learner_stats({"critic_loss": 1.0}, 1)
    respawned.step(3, (0.5, 0.5, 0.0), OA)
    for v in (actor, learner, respawned):
        v.close()
    assert respawned.path == tmp_path / "viz" / "actor-3.1.rrd"
    files = sorted((tmp_path / "viz").glob("*.rrd"))
    assert len(files) == 3
    assert all(recording_ids(f) == ["sguide-shared"] for f in files)
    merged = read_rrd(files)
    assert "learner/critic_loss" in merged and "world/actors/3/trajectory/0" in merged


def test_the_map_keeps_the_last_episodes_and_the_recording_keeps_all(tmp_path: Path) -> None:
    viz = open_save(tmp_path, keep_episodes=2)
    fed = {
        ep: log_scripted_episode(viz, ep, 10, "reach" if ep == 2 else "crash", -5.0)
        for ep in range(5)
    }
    viz.close()
    rows = read_rrd(viz.path)
    slots = sorted(e for e in rows if e.startswith("world/actors/0/trajectory/"))
    assert slots == ["world/actors/0/trajectory/0", "world/actors/0/trajectory/1"], (
        "a bounded entity tree"
    )
    # What the map shows now (latest row of each slot): the two most recent episodes.
    assert sorted(rows[s][-1]["episode"] for s in slots) == [3, 4]
    # Every episode is still in the recording, pose for pose.
    got = trajectories(rows, 0)
    assert sorted(got) == [0, 1, 2, 3, 4]
    for ep, (poses, ctl) in fed.items():
        assert (
            np.allclose(got[ep][0], poses[:, :2], atol=1e-5) and got[ep][1].tolist() == ctl.tolist()
        )
    assert scalar_series(rows["curves/success_rate/0"], "episode")[1].tolist() == [
        0.0,
        0.0,
        1 / 3,
        0.25,
        0.2,
    ]


@pytest.mark.slow
def test_a_saving_process_goes_on_in_numbered_files_and_loses_nothing(tmp_path: Path) -> None:
    """viz.file_mb: once a file is that big the rows go on in the next numbered file (rerun
    keeps about a file's size in memory until it ends); every file opens on its own (legend,
    world and styles again) and all of them together hold every episode and every value."""
    viz = open_save(tmp_path, file_mb=0.02, keep_episodes=3, max_hz=1000.0)
    viz.log_world(WORLD)
    fed = {}
    for ep in range(12):
        # 2 ms apart: the max_hz slots come due, so rows are logged as they go
        fed[ep] = log_scripted_episode(viz, ep, 60, "reach", 1.0, pause_s=0.002)
        viz.scalars({"learner/critic_loss": float(ep)}, ep, timeline="update")
    viz.close()
    files = viz.files
    assert len(files) >= 3, f"expected the recording to go on in several files, got {files}"
    assert [f.name for f in files[:3]] == ["actor-0.rrd", "actor-0.1.rrd", "actor-0.2.rrd"]
    assert all(f.is_file() and f.stat().st_size > 0 for f in files)
    import rerun as rr

    for f in files:  # each file on its own: the legend, the world and the styles are there
        rows = read_rrd(f)
        assert "legend" in rows and "world/static/arena" in rows, f.name
        assert recording_ids(f) == ["sguide-t1"]
        assert rr.chunk.RrdReader(f).blueprints(), f"{f.name} opens without its layout"
    rows = read_rrd(files)
    got = trajectories(rows, 0)
    assert sorted(got) == list(range(12)), "every episode once, across the files"
    for ep, (poses, ctl) in fed.items():
        assert np.allclose(got[ep][0], poses[:, :2], atol=1e-5)
        assert got[ep][1].tolist() == ctl.tolist()
    assert scalar_series(rows["learner/critic_loss"], "update")[1].tolist() == [
        float(ep) for ep in range(12)
    ]


def anonymous_rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) / 1024 for line in f if line.startswith("RssAnon:"))


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc (Linux)")
def test_each_new_file_keeps_nothing_in_memory(tmp_path: Path) -> None:
    """A process goes on in new files for days (viz.file_mb): each must cost nothing once
    it is done. rerun-sdk keeps ~1.35 MB of every blueprint stream it opens, and its
    `set_sinks(default_blueprint=...)` opened one per file: 40 new files grew the process by
    ~54 MB (issue 34's soak: the actors' creep). One blueprint stream serves them all now."""
    viz = open_save(tmp_path, file_mb=0.001, max_hz=1000.0)
    viz.log_world(WORLD)

    def new_files(k: int) -> None:
        for _ in range(k):
            before = len(viz.files)
            while len(viz.files) == before:
                viz.scalars({"learner/critic_loss": 1.0}, len(viz.files), timeline="update")
                viz.flush()

    new_files(5)  # the first new files allocate what every next one reuses
    start = anonymous_rss_mb()
    new_files(40)
    grown = anonymous_rss_mb() - start
    viz.close()
    assert len(viz.files) == 46
    assert grown < 15.0, f"40 new files kept {grown:.1f} MB"


def test_file_mb_zero_keeps_one_file(tmp_path: Path) -> None:
    viz = open_save(tmp_path, file_mb=0.0, max_hz=1000.0)
    for ep in range(4):
        log_scripted_episode(viz, ep, 60, "crash", -1.0, pause_s=0.002)
    viz.close()
    assert viz.files == [tmp_path / "viz" / "actor-0.rrd"]
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["actor-0.rrd"]


def run_script(code: str, timeout: float = 90.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_file_of_a_killed_writer_is_readable(tmp_path: Path) -> None:
    code = f"""
        import sys, time
        from sguide.common.config import VizConfig
        from sguide.common.viz import Viz, WorldGeometry
        viz = Viz.open(VizConfig(sink="save"), "killed", "actor", 0, run_dir={str(tmp_path)!r})
        viz.log_world(WorldGeometry((8.0, 8.0)))
        viz.episode_start(0, 0, goal=(2.0, 2.0), pose=(0.0, 0.0, 0.0))
        for t in range(50):
            viz.step(0, (0.01 * (t + 1), 0.0, 0.0), t % 3)
        viz.flush()
        print("ready", flush=True)
        time.sleep(120)
    """
    proc = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        end_process(proc)
    with pytest.warns(Warning, match="no footer"):  # the writer never finished the file
        rows = read_rrd(tmp_path / "viz" / "actor-0.rrd")
    assert "world/static/arena" in rows
    points, controllers = trajectories(rows, 0)[0]
    assert np.allclose(points[:, 0], 0.01 * np.arange(51), atol=1e-6)
    assert controllers.tolist() == [t % 3 for t in range(50)]


def test_connect_without_a_viewer_warns_falls_back_and_exits(
    tmp_path: Path, free_port: int
) -> None:
    code = f"""
        import json, warnings
        from sguide.common.config import VizConfig
        from sguide.common.viz import Viz
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            viz = Viz.open(VizConfig(sink="connect", url="rerun+http://127.0.0.1:{free_port}/proxy"),
                           "noviewer", "actor", 0, run_dir={str(tmp_path)!r})
        for t in range(1000):
            viz.step(0, (0.001 * t, 0.0, 0.0), t % 3, ranges=[1.0] * 40)
        viz.episode_end(0, "timeout", -2.0)
        viz.close()
        print(json.dumps({{"sink": viz.sink, "warnings": [str(w.message) for w in caught]}}))
    """
    done = run_script(code)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["sink"] == "save"
    assert any(str(free_port) in w for w in result["warnings"])
    points, _ = trajectories(read_rrd(tmp_path / "viz" / "actor-0.rrd"), 0)[0]
    assert len(points) == 1000


def test_a_viewer_that_goes_away_does_not_stop_the_service(tmp_path: Path, free_port: int) -> None:
    # A real Rerun gRPC server (what `rerun --serve-grpc` hosts), bound to 127.0.0.1.
    server = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
            import time, rerun as rr
            rec = rr.RecordingStream("viewer", recording_id="viewer")
            rec.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port={free_port}))
            print("up", flush=True)
            time.sleep(120)
        """),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert server.stdout.readline().strip() == "up"
        code = f"""
            import json, os, signal, sys
            from sguide.common.config import VizConfig
            from sguide.common.viz import Viz
            viz = Viz.open(VizConfig(sink="connect", url="rerun+http://127.0.0.1:{free_port}/proxy"),
                           "goesaway", "actor", 0, run_dir={str(tmp_path)!r})
            sink = viz.sink
            for t in range(500):
                viz.step(0, (0.001 * t, 0.0, 0.0), t % 3)
            viz.flush()
            os.kill({server.pid}, signal.SIGKILL)
            for t in range(500, 1000):
                viz.step(0, (0.001 * t, 0.0, 0.0), t % 3)
            viz.episode_end(0, "timeout", -2.0)
            viz.close()
            print(json.dumps({{"sink": sink}}))
        """
        done = run_script(code)
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout.strip().splitlines()[-1]) == {"sink": "connect"}
        assert not list(tmp_path.rglob("*.rrd")), "a reachable viewer gets the data, no file"
    finally:
        end_process(server, timeout=30)


def test_off_is_a_no_op(tmp_path: Path) -> None:
    viz = Viz.open(VizConfig(sink="off"), "off", "actor", 0, run_dir=tmp_path)
    assert not viz.enabled and viz.sink == "off" and viz.path is None
    viz.log_world(WORLD)
    viz.episode_start(0, 0, goal=(1, 1), pose=(0, 0, 0))
    viz.step(0, (0.1, 0, 0), PID, ranges=np.ones(40))
    viz.episode_end(0, "reach", 5.0)
    viz.scalars({"learner/critic_loss": 1.0}, 1)
    viz.close()
    assert not any(tmp_path.iterdir())
    assert not Viz.disabled().enabled


def test_bad_input_gets_a_clear_error(tmp_path: Path) -> None:
    viz = open_save(tmp_path)
    with pytest.raises(ValueError, match="controller"):
        viz.step(0, (0, 0, 0), 3)
    viz.step(0, (0, 0, 0), DDPG)
    with pytest.raises(ValueError, match="event"):
        viz.episode_end(0, "explode", 0.0)
    with pytest.raises(ValueError, match="usage"):
        viz.episode_end(0, "reach", 0.0, usage=np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="key"):
        viz.scalars({"learner/critic loss": 1.0}, 1)
    with pytest.raises(ValueError, match="number"):
        viz.scalars({"learner/critic_loss": "high"}, 1)
    with pytest.raises(ValueError, match="actor id"):
        viz.episode_start("a/b", 0)
    viz.close()
    with pytest.raises(ValueError, match="max_hz"):
        Viz.open(VizConfig(max_hz=0.0), "r", "actor", 0, run_dir=tmp_path)
    with pytest.raises(ValueError, match="sink"):
        Viz.open(VizConfig(sink="screen"), "r", "actor", 0, run_dir=tmp_path)
    for name in ("trajectory_hz", "scalar_period_s", "flush_tick_s"):
        with pytest.raises(ValueError, match=name):
            Viz.open(VizConfig(**{name: 0.0}), "r", "actor", 0, run_dir=tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fallback = Viz.open(
            VizConfig(sink="connect", url="http://x/proxy"), "r", "actor", 1, run_dir=tmp_path
        )
    assert fallback.sink == "save"
    assert any(
        issubclass(w.category, VizSinkWarning) and "scheme" in str(w.message) for w in caught
    )
    fallback.close()


def test_world_geometry_accepts_the_sim_world_and_toml_tables() -> None:
    from sguide.common.sim import resolve_world

    stage = world_geometry(resolve_world("stage"))
    assert stage.arena_size == (8.0, 8.0) and len(stage.boxes) == 4
    table = {
        "arena": {"size": [6, 4]},
        "boxes": [{"center": [1, 1], "size": [0.5, 0.5], "yaw": 0.5}],
    }
    geo = world_geometry(table)
    assert geo.arena_size == (6.0, 4.0) and geo.boxes[0].yaw == 0.5
    with pytest.raises(ValueError, match="arena_size"):
        world_geometry(object())
    with pytest.raises(ValueError, match=r"boxes\[0\].size"):
        world_geometry({"arena": {"size": [6, 4]}, "boxes": [{"center": [1, 1], "size": [1]}]})


def test_actor_loop_events_are_understood(tmp_path: Path) -> None:
    from types import SimpleNamespace

    viz = open_save(tmp_path)
    poses, ctl = scripted_episode(12)
    viz.observe(
        "episode_start", actor=1, episode=7, info={"pose": tuple(poses[0]), "goal": (2.0, 1.0)}
    )
    for t in range(12):
        viz.observe(
            "step",
            actor=1,
            controller=int(ctl[t]),
            info={"pose": tuple(poses[t + 1]), "ranges": np.ones(40)},
        )
    summary = SimpleNamespace(
        event="crash", episode_return=-5.0, usage=np.bincount(ctl, minlength=3) / 12
    )
    viz.observe("episode_end", actor=1, summary=summary, info={})
    viz.close()
    rows = read_rrd(viz.path)
    points, controllers = trajectories(rows, 1)[7]
    assert np.allclose(points, poses[:, :2], atol=1e-5) and controllers.tolist() == ctl.tolist()
    assert episode_marks(episode_rows(rows, 1)[7]) == {
        "goal": (2.0, 1.0),
        "crash": tuple(np.float32(poses[-1, :2])),
    }


def test_a_real_stage_episode_is_logged_pose_for_pose(tmp_path: Path) -> None:
    import gymnasium as gym

    import sguide.common.sim  # noqa: F401  (registers sguide/Stage-v0)

    env = gym.make("sguide/Stage-v0")
    try:
        base = env.unwrapped
        viz = open_save(tmp_path, max_hz=5.0)
        viz.log_world(base.world)
        _, info = env.reset(seed=3)
        sim_poses, controllers = [info["pose"]], []
        viz.episode_start(0, 0, goal=info["goal"], pose=info["pose"], sim_step=0)
        rng = np.random.default_rng(3)
        done, t = False, 0
        while not done:
            controller = (t // 5) % 3
            action = rng.uniform(env.action_space.low, env.action_space.high)
            _, reward, terminated, truncated, info = env.step(action)
            t += 1
            viz.step(
                0,
                info["pose"],
                controller,
                ranges=info["ranges"],
                angles=base.layout.beam_angles(),
                sim_step=t,
            )
            sim_poses.append(info["pose"])
            controllers.append(controller)
            done = terminated or truncated
        viz.episode_end(0, info["event"] or "timeout", 0.0)
        viz.close()
    finally:
        env.close()
    rows = read_rrd(viz.path)
    points, logged_controllers = trajectories(rows, 0)[0]
    assert np.allclose(points, np.asarray(sim_poses)[:, :2], atol=1e-5)
    assert logged_controllers.tolist() == controllers
    marks = episode_marks(episode_rows(rows, 0)[0])
    assert np.allclose(marks[info["event"] or "timeout"], sim_poses[-1][:2], atol=1e-5)
    assert np.allclose(marks["goal"], info["goal"], atol=1e-5)
    assert len(rows["world/static/obstacles"][0]["LineStrips2D:strips"]) == 4
    assert decode_trajectory(episode_rows(rows, 0)[0])[0].shape == (t + 1, 2)


def _views(part) -> list:
    """Every view under a blueprint container, depth first."""
    if hasattr(part, "contents") and not hasattr(part, "origin"):
        return [v for child in part.contents for v in _views(child)]
    return [part]


def test_the_layout_gives_each_loss_its_own_scale_and_names_its_tabs() -> None:
    from sguide.common.viz.blueprint import (
        CURVES_TABS,
        LEARNER_KEYS,
        LOSS_KEYS,
        STATS_TABS,
        default_blueprint,
    )
    from sguide.services.learner.loop import LOSS_FIELDS, SWITCH_FIELDS

    learner_figures = set(LOSS_FIELDS) | set(SWITCH_FIELDS)
    assert set(LOSS_KEYS) <= learner_figures, "the losses are named as the learner logs them"
    assert {"critic_loss", "actor_loss", "switch_loss", "baseline_loss"} == set(LOSS_KEYS)
    assert set(LEARNER_KEYS) - {"updates_per_s", "weight_lag"} <= learner_figures
    views = {str(v.name): v for v in _views(default_blueprint().root_container)}
    for key in (*LOSS_KEYS, *LEARNER_KEYS):
        assert str(views[key].origin) == f"/learner/{key}", f"{key}: a plot of its own"
    assert {"Map", "Legend", *CURVES_TABS, *set(STATS_TABS) - {"Losses", "Learner"}} <= set(views)
    # Each tab can be the open one; a name that is no tab is a clear error.
    for curves_tab in CURVES_TABS:
        for stats_tab in STATS_TABS:
            default_blueprint(curves_tab, stats_tab)
    with pytest.raises(ValueError, match="tabs are"):
        default_blueprint(curves_tab="Lossses")


def test_guided_and_policy_success_are_two_named_series(tmp_path: Path) -> None:
    viz = open_save(tmp_path)
    viz.episode_start(0, 0, goal=(1.0, 1.0), pose=(0.0, 0.0, 0.0))
    viz.step(0, (0.1, 0.0, 0.0), DDPG)
    viz.episode_end(0, "reach", 5.0)
    viz.eval_result(
        {"success_rate": 0.7, "crash_rate": 0.2, "mean_return": 3.0, "episodes": 100}, 500
    )
    viz.close()
    rows = read_rrd(viz.path)

    def name(entity: str) -> str:
        (style,) = [r for r in rows[entity] if r["static"]]
        return style["SeriesLines:names"][0]

    assert name("curves/success_rate/0") == "guided success (actor 0)"
    assert name("curves/eval/success_rate") == "policy success (DDPG alone)"
    assert name("curves/episode_return/0") == "guided return (actor 0)"
    assert name("curves/eval/mean_return") == "policy return (DDPG alone)"
    assert name("curves/eval/crash_rate") == "crash_rate"
    assert scalar_series(rows["curves/eval/success_rate"], "env_step")[1].tolist() == [0.7]
    assert "curves/eval/episodes" in rows


# A `rerun` command: the word at the start of a command (line start, after a shell operator,
# a path or an opening backtick), followed by a space, outside prose.
_RERUN_COMMAND = re.compile(r"(?:^|[\s;&|(/`])rerun[ \t]+(?P<args>[^`\n]*)")
_NO_SERVER = ("analytics", "rrd", "man", "help", "--help", "--version")


def rerun_commands_without_loopback(text: str) -> list[str]:
    """The `rerun` invocations in the code of `text` (fenced blocks, `inline code`,
    supervisord `command=` lines) that do not pass --bind 127.0.0.1."""
    code: list[str] = []
    fenced = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced or line.startswith("command="):
            code.append(line)
        else:
            code += re.findall(r"`([^`]+)`", line)
    bad = []
    for snippet in code:
        for m in _RERUN_COMMAND.finditer(snippet):
            args = m.group("args").split()
            if args and args[0] in _NO_SERVER:
                continue
            if "--bind 127.0.0.1" not in " ".join(args).split("&&")[0]:
                bad.append(snippet.strip())
    return bad


def test_every_documented_rerun_command_binds_loopback() -> None:
    assert rerun_commands_without_loopback("```sh\nrerun runs/r1/viz/*.rrd\n```") != []
    assert rerun_commands_without_loopback("or `scp a . && rerun viz/*.rrd`") != []
    assert rerun_commands_without_loopback("`rerun --bind 127.0.0.1 a.rrd`, `rerun rrd`") == []
    docs = [REPO / "README.md", REPO / "deploy" / "supervisord.conf.template"]
    docs += sorted((REPO / "deploy").rglob("*.md")) + sorted((REPO / "docs").rglob("*.md"))
    # docs/lab/ is the dated record of what was run (as BENCHMARKS.md was before it moved
    # there), quoted as it ran: not instructions, so not held to this rule.
    docs = [p for p in docs if "lab" not in p.relative_to(REPO).parts]
    found = {str(p.relative_to(REPO)): rerun_commands_without_loopback(p.read_text()) for p in docs}
    assert all(not bad for bad in found.values()), {k: v for k, v in found.items() if v}
    template = (REPO / "deploy" / "supervisord.conf.template").read_text()
    assert "rerun --serve-grpc --bind 127.0.0.1" in template, "the viewer program is checked"


def test_the_docs_script_refuses_what_is_not_a_recording(tmp_path: Path) -> None:
    from sguide.common.viz.web import check_recordings

    text = tmp_path / "notes.rrd"
    text.write_text("not a recording")
    readme = REPO / "README.md"
    for path, problem in (
        (tmp_path / "missing.rrd", "no such file"),
        (text, "not a Rerun recording (it does not start with"),
        (readme, "not a Rerun recording (the name must end in .rrd)"),
    ):
        with pytest.raises(ValueError, match=re.escape(f"{path}: {problem}")):
            check_recordings([path])
        script = [sys.executable, str(REPO / "scripts" / "record_policy_run.py"), "screenshot"]
        done = subprocess.run(
            [*script, str(path), "-o", str(tmp_path / "out.png")],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode != 0 and f"{path}: {problem}" in done.stderr, done.stderr
        assert not (tmp_path / "out.png").exists()


def test_depth_images_are_logged_per_actor(tmp_path: Path) -> None:
    viz = open_save(tmp_path, max_hz=0.01)  # one slot per 100 s: the second step is not due
    depth = np.linspace(0.2, 5.0, 60 * 80, dtype=np.float32).reshape(60, 80)
    viz.step(2, (0.0, 0.0, 0.0), DDPG, depth=depth)
    viz.step(2, (0.1, 0.0, 0.0), OA, depth=depth)
    viz.close()
    rows = read_rrd(viz.path)
    images = [r for r in rows["actors/2/depth"] if r.get("DepthImage:buffer")]
    assert len(images) == 1
    assert np.allclose(
        np.frombuffer(bytes(images[0]["DepthImage:buffer"][0]), dtype=np.float32).reshape(60, 80),
        depth,
    )
