"""Load actors (`sguide actor --load RATE --recording FILE`, services/load_actor.py): the
transitions of a real run's replay checkpoint sent through the actor's own outbox,
transport and limiter pacing, into a real replay on a real router (127.0.0.1, free port)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, end_process, wait_until

from sguide.common import tensorfile
from sguide.common.rundir import RunDir
from sguide.services.books import run_books
from sguide.services.replay.latency import FirstSampleClock

ACTORS, RATE, STEPS = 8, 50, 300


def sguide(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sguide.cli", *args], cwd=REPO, text=True, **kw)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The replay checkpoint of a real (short, one-process) run of the stage world."""
    out = tmp_path_factory.mktemp("recorded") / "run"
    train = sguide(
        "train", "--steps", "600", "--out", str(out), "--quiet", "--set", "viz.sink=off",
        "--set", "train.eval_episodes=1", stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip
    log, _ = train.communicate(timeout=300)
    assert train.returncode == 0, log
    return RunDir(out).replay_checkpoint


def row_hashes(arrays: dict[str, np.ndarray], prefix: str = "table/store.") -> set[bytes]:
    parts = [np.ascontiguousarray(arrays[prefix + k]) for k in ("obs", "action", "next_obs")]
    return {
        hashlib.blake2b(b"".join(p[i].tobytes() for p in parts), digest_size=16).digest()
        for i in range(len(parts[0]))
    }


@pytest.mark.slow
def test_eight_load_actors_feed_a_real_replay_with_no_loss(
    tmp_path: Path, zenoh_router, recording: Path
) -> None:
    run_dir, run_id = tmp_path / "run", f"load{uuid.uuid4().hex[:6]}"
    common = ["--connect", zenoh_router.endpoint, "--run-id", run_id, "--run-dir", str(run_dir)]
    # No learner samples here: a min_size above what they send keeps the limiter's allowance open.
    common += ["--set", "viz.sink=off", "--set", "replay.min_size=20000"]
    logs = tmp_path / "logs"
    logs.mkdir()

    def start(name: str, *args: str) -> subprocess.Popen:
        with (logs / f"{name}.log").open("w") as log:
            return sguide(*args, *common, stdout=log, stderr=subprocess.STDOUT)

    def log(name: str) -> str:
        return (logs / f"{name}.log").read_text()[-3000:]

    replay = start("replay", "replay")
    load = ["--load", str(RATE), "--recording", str(recording), "--steps", str(STEPS)]
    # Actors 0-4 share one process (--count), 5-7 have one each: both kinds, one books.
    actors = [start("actor0-4", "actor", "--id", "0", "--count", "5", *load)]
    actors += [start(f"actor{i}", "actor", "--id", str(i), *load) for i in range(5, ACTORS)]
    try:
        wait_until(
            "every load actor to finish its steps",
            lambda: all(a.poll() is not None for a in actors) or replay.poll() is not None,
            timeout=240,
            details=lambda: log("replay"),
        )
        for name, actor in zip(["actor0-4", "actor5", "actor6", "actor7"], actors, strict=True):
            assert actor.returncode == 0, log(name)
        group_log = (logs / "actor0-4.log").read_text()
        for i in range(5):  # each member is an actor of its own, with its own log lines
            assert f"load actor {i}: " in group_log and f"actor {i} acting" in group_log
        replay.terminate()
        assert replay.wait(60) == 0, log("replay")
    finally:
        for p in [*actors, replay]:
            end_process(p)
    books = run_books(run_dir)
    assert books["env_steps"] == ACTORS * STEPS, books
    assert books["transitions_lost"] == 0, books
    assert books["chunks_stored"] == books["chunks_sent"] == ACTORS * STEPS // 50, books
    stored, _ = tensorfile.load(RunDir(run_dir).replay_checkpoint, "replay")
    recorded, _ = tensorfile.load(recording, "replay")
    assert row_hashes(stored) <= row_hashes(recorded)  # what they sent is the recording's


def refused(*args: str) -> str:
    """stderr of a load actor that must refuse to start (exit 2) before connecting."""
    done = sguide("actor", "--set", "bus.connect_timeout_ms=1000", *args,
                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    out, err = done.communicate(timeout=120)
    assert done.returncode == 2, out + err
    return err


def test_a_recording_of_another_observation_layout_is_refused(
    recording: Path, tmp_path: Path
) -> None:
    # Its experience names the field; one from before the experience was recorded (its
    # metadata stripped) is still refused by the observations' width.
    err = refused("--load", "50", "--recording", str(recording), "--set", "sim.laser_beams=20")
    assert f"--recording {recording}: its transitions were made with other experience" in err
    assert (
        "sim.laser_beams was 40, now 20; to use it as it was made: --set sim.laser_beams=40" in err
    )
    arrays, meta = tensorfile.load(recording, "replay")
    old = tmp_path / "old.safetensors"
    del meta["experience"], meta["fingerprint"]
    tensorfile.save(old, "replay", arrays, meta)
    err = refused("--load", "50", "--recording", str(old), "--set", "sim.laser_beams=20")
    assert f"--recording {old}: its observations have 124 values" in err, err
    assert "(laser, 3 x 20 beams + 4 state values) has 64" in err, err


def test_a_load_actor_refuses_what_is_not_a_replay_checkpoint(recording: Path) -> None:
    policy = RunDir(recording.parents[1]).policy  # a safetensors file of another kind
    assert f"--recording {policy}: not a replay checkpoint" in refused(
        "--load", "50", "--recording", str(policy)
    )
    assert "--load and --recording go together" in refused("--load", "50")
    assert "--count needs --load" in refused("--count", "4")
    assert "--count must be >= 1, got 0" in refused(
        "--load", "50", "--recording", str(recording), "--count", "0"
    )
    assert "--load must be > 0" in refused("--load", "0", "--recording", str(recording))


def test_the_replay_times_each_transition_to_its_first_sample_only() -> None:
    clock = FirstSampleClock(capacity=4)
    assert clock.percentiles_ms(0.0) == {}
    clock.inserted(end_key=3, n=3, now=10.0)  # keys 0, 1, 2
    clock.sampled_keys(np.array([0, 0, 2]), now=10.5)  # key 0 twice in one batch: timed once
    clock.sampled_keys(np.array([0, 1]), now=12.0)  # key 0 again: not a first sample
    assert clock.percentiles_ms(12.0) == {
        "insert_to_sample_p50_ms": 500.0,  # of 0.5, 0.5 and 2.0 s
        "insert_to_sample_p99_ms": pytest.approx(1970.0),
    }
    clock.inserted(end_key=5, n=2, now=29.75)  # keys 3, 4: key 4 takes key 0's slot
    clock.sampled_keys(np.array([4]), now=30.0)
    # Only the last WINDOW_S (10 s) count: the earlier first samples have left the window.
    assert clock.percentiles_ms(30.0) == {
        "insert_to_sample_p50_ms": 250.0,
        "insert_to_sample_p99_ms": 250.0,
    }


@pytest.mark.slow
def test_bench_scale_prints_its_figures(tmp_path: Path, recording: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "bench", "scale", "--actors", "2",
         "--samples-per-insert", "1", "--seconds", "3", "--recording", str(recording)],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    figures = result["2"]
    assert figures["offered_per_s"] == 100 and figures["ingest_per_s"] > 0
    assert figures["chunks_lost"] == 0 and figures["transitions_lost"] == 0
    for name in ("insert_to_sample_p99_ms", "weight_p99_ms", "router_cpu"):
        assert figures[name] is not None and figures[name] >= 0, figures


def test_a_load_actor_keeps_its_rate_in_bursts_and_does_not_catch_up_after_a_pause(
    monkeypatch,
) -> None:
    from types import SimpleNamespace

    from sguide.services import load_actor as load

    clock = SimpleNamespace(t=0.0, sleeps=0)

    def sleep(seconds: float) -> None:
        clock.t += seconds
        clock.sleeps += 1

    monkeypatch.setattr(load.time, "monotonic", lambda: clock.t)
    monkeypatch.setattr(load.time, "sleep", sleep)
    recording = SimpleNamespace(size=10, batch=SimpleNamespace(done=np.zeros(10, bool)))
    weights = SimpleNamespace(poll=lambda have: None)
    loop = load.RecordedLoop(recording, sink=None, weights=weights, rate=50, chunk=10**6, start=3)
    for _ in range(500):
        loop.step()
    assert abs(clock.t - 500 / 50) <= load.BURST_S + 0.01  # 50 steps/s
    assert clock.sleeps <= 500 / (load.BURST_S * 50)  # one wake-up per burst, not per step
    assert loop.next_row == (3 + 500) % 10 and loop.env_step == 500
    clock.t += 30.0  # a pause (throttled): it catches up at most one burst
    t0 = clock.t
    for _ in range(50):
        loop.step()
    assert clock.t - t0 >= 50 / 50 - load.BURST_S - 0.02


def test_a_process_decodes_each_same_payload_once_and_checks_every_other() -> None:
    """The actors of a load group each receive every limiter message; the same bytes are
    decoded once (one message object for all), other bytes are decoded, bad bytes are
    refused and counted by each receiver."""
    from sguide.common.transport import messages as m
    from sguide.services.actor.transport import SameBytesDecoder

    def payload(version: int, value: float) -> bytes:
        w = {"actor.w": np.full((3, 2), value, dtype=np.float32)}
        return m.encode_weights(m.WeightsMessage(version, version, 1.0, w))

    calls = []

    def counting(data: bytes) -> m.WeightsMessage:
        calls.append(len(data))
        return m.decode_weights(data)

    shared = SameBytesDecoder(counting)
    first, second = m.Rejects("a"), m.Rejects("b")
    one = payload(1, 0.5)
    a = first.decode(shared, one)
    b = second.decode(shared, bytes(bytearray(one)))  # equal bytes, another object
    assert a is b and a.version == 1 and len(calls) == 1
    c = second.decode(shared, payload(2, 0.25))
    assert c is not a and c.version == 2 and len(calls) == 2
    assert float(c.weights["actor.w"][0, 0]) == 0.25
    bad = bytearray(one)
    bad[len(bad) // 2] ^= 0xFF  # inside the tensors: the codec's checks catch it
    assert first.decode(shared, bytes(bad)) is None
    assert second.decode(shared, bytes(bad)) is None
    assert first.total == 1 and second.total == 1 and len(calls) == 4  # decoded each time
    assert first.decode(shared, payload(2, 0.25)) is c  # the last good one is still there


def test_a_load_groups_actors_share_one_weight_feed(zenoh_session) -> None:
    """One subscription and one decode per broadcast for all the sources on a WeightFeed
    (real Zenoh): each source gets the same checked message, a bad one is counted by
    each, and a source that joins later gets the newest at once."""
    import time

    from sguide.common.transport import keys
    from sguide.common.transport import messages as m
    from sguide.services.weights import WeightFeed, ZenohWeightSource

    shapes = {"actor.w": (3, 2)}
    run = f"feed{uuid.uuid4().hex[:6]}"
    pub = zenoh_session.declare_publisher(keys.weights(run))

    def send(version: int, shape=(3, 2)) -> None:
        w = {"actor.w": np.full(shape, version, dtype=np.float32)}
        pub.put(m.encode_weights(m.WeightsMessage(version, version, time.time(), w)))

    feed = WeightFeed(zenoh_session, run, shapes)
    a = ZenohWeightSource(zenoh_session, run, shapes, feed=feed)
    b = ZenohWeightSource(zenoh_session, run, shapes, feed=feed)
    try:
        time.sleep(0.5)  # the subscription reaches the router
        send(1)
        wait_until("both sources have version 1", lambda: a.version == b.version == 1, 30)
        (va, wa), (vb, wb) = a.poll(0), b.poll(0)
        assert va == vb == 1 and wa is wb  # one decoded message for both
        assert float(wa["actor.w"][0, 0]) == 1.0
        send(2, shape=(2, 3))  # the wrong shape: refused by the feed, counted by each
        wait_until("the bad weights counted", lambda: a.rejects.total == b.rejects.total == 1, 30)
        assert a.version == b.version == 1
        send(3)
        wait_until("version 3", lambda: a.version == b.version == 3, 30)
        late = ZenohWeightSource(zenoh_session, run, shapes, feed=feed)
        assert late.version == 3 and late.poll(0)[1] is b.poll(1)[1]  # at once, no wait
        late.close()
        with pytest.raises(ValueError, match="same weight shapes"):
            ZenohWeightSource(zenoh_session, run, {"actor.w": (2, 2)}, feed=feed)
    finally:
        a.close()
        b.close()
        feed.close()
        pub.undeclare()
