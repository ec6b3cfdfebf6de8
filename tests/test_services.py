"""The Zenoh services as real processes on 127.0.0.1: router, replay, learner, actors.

Every process is `python -m sguide.cli <service>` with explicit endpoints (a free port per
test, multicast scouting off); the test watches the services' stats over its own client
session. Every wait is bounded by a deadline on a condition (no sleeps that assume a
speed), and every process is killed in `finally`.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers import (
    OBS_DIM,
    REPO,
    START_TIMEOUT,
    Stack,
    make_chunk,
    small_stack_sets,
)

from sguide.common.policy_file import read_policy_file
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.viz.read import read_rrd, trajectories

# test_service_checkpoints.py and test_evaluator.py import Stack, make_chunk and
# START_TIMEOUT from here (they live in helpers.py).


def publish_until_counted(
    stack: Stack, pub, chunk: m.TransitionChunk, counted: Callable[[], bool]
) -> None:
    """Publish `chunk` (again, if needed: the route may not exist yet) until `counted()`."""
    payload = m.encode(chunk)
    deadline = time.monotonic() + START_TIMEOUT
    while True:
        pub.put(payload)
        resend = time.monotonic() + 3.0
        while time.monotonic() < resend:
            stack.update()
            if counted():
                return
            time.sleep(0.05)
        assert time.monotonic() < deadline, (
            f"chunk never counted; {stack.latest}\n{stack.all_logs()}"
        )


def sample_once(stack: Stack, batch_size: int = 16) -> m.SampleReply:
    """One sample request to the replay (asked again while no replay answers yet)."""
    deadline = time.monotonic() + 30
    while True:
        replies = bus.query(
            stack.session,
            keys.replay_sample(stack.run_id),
            m.encode(m.SampleRequest(batch_size=batch_size)),
            timeout=5.0,
        )
        if replies or time.monotonic() > deadline:
            break
    assert len(replies) == 1 and replies[0].ok, (replies, stack.all_logs())
    return m.decode_sample_reply(replies[0].payload, obs_dim=OBS_DIM)


# ----------------------------------------------------------------------------- tests

RATIO, BUFFER, MIN_SIZE, BROADCAST_EVERY = 0.05, 20.0, 200, 20


@pytest.mark.slow
@pytest.mark.parametrize("n_step", [1, 3])
def test_stack_delivers_every_transition_once_and_holds_the_rate(
    tmp_path: Path, free_port: int, n_step: int
) -> None:
    """With n-step transitions too: an actor stopped mid-episode sends the steps still
    waiting for their rewards, so every env step is one transition."""
    stack = Stack(tmp_path, free_port)
    sets = small_stack_sets(
        MIN_SIZE,
        RATIO,
        BUFFER,
        f"learner.broadcast_every={BROADCAST_EVERY}",
        "learner.policy_every=100",
        f"ddpg.n_step={n_step}",
    )
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *sets)
        stack.start_service("learner", "learner", *sets)
        # Actor 0 waits for the learner's first weights; actor 1 starts at once with its own
        # version-0 weights: both paths of an actor's start.
        stack.start_service(
            "actor0", "actor", "--id", "0", *sets, "--set", "actor.weights_wait_s=120"
        )
        stack.start_service(
            "actor1", "actor", "--id", "1", *sets, "--set", "actor.weights_wait_s=0"
        )

        def actors_have_new_weights() -> bool:
            return all(
                stack.values("actor", i).get("weights_received", 0) >= 3
                and stack.values("actor", i).get("weight_version", 0) >= 2 * BROADCAST_EVERY
                for i in ("0", "1")
            )

        stack.wait_for("both actors to receive new weight versions", actors_have_new_weights)
        stack.wait_for(
            "the learner's step to advance",
            lambda: stack.values("learner").get("step", 0) >= 2 * BROADCAST_EVERY,
            timeout=30,
        )
        for name in ("actor0", "actor1"):
            assert stack.stop(name) == 0, stack.log(name)
        stack.wait_for(
            "the actors' final stats",
            lambda: all(stack.values("actor", i).get("stopped") == 1 for i in ("0", "1")),
            timeout=30,
        )
        sent = {i: stack.values("actor", i) for i in ("0", "1")}
        for v in sent.values():
            assert v["transitions_sent"] == v["env_step"] > 0, v  # the final stats: all flushed

        def replay_has_everything() -> bool:
            r = stack.values("replay")
            return all(r.get(f"actor.{i}.chunks") == v["chunks_sent"] for i, v in sent.items())

        stack.wait_for("the replay to count every chunk", replay_has_everything, timeout=30)
        r = stack.values("replay")
        for i, v in sent.items():  # exactly once: no gaps, no duplicates, every transition
            assert r[f"actor.{i}.transitions"] == v["transitions_sent"]
            assert r[f"actor.{i}.gaps"] == 0 and r[f"actor.{i}.duplicates"] == 0
        total = sum(v["transitions_sent"] for v in sent.values())
        assert r["inserted"] == total and r["rejected"] == 0

        # With no more data the learner uses up the sampling budget, then is refused.
        budget = RATIO * (total - MIN_SIZE) + BUFFER

        def learner_saturated() -> bool:
            r = stack.values("replay")
            return r.get("rate_limited", 0) > 0 and r.get("sampled_updates", 0) > budget - 1

        stack.wait_for("the learner to reach the rate limit", learner_saturated, timeout=90)
        replay_stats = [s.values for s in stack.history if s.service == "replay"]
        for v in replay_stats:  # the limiter held at every moment
            assert v["sample_budget"] == RATIO * (v["inserted"] - MIN_SIZE) + BUFFER
            if v["inserted"] < MIN_SIZE:
                assert v["sampled_updates"] == 0, v
            else:
                assert v["sampled_updates"] <= v["sample_budget"], v
        r = stack.values("replay")
        assert budget - 1 < r["sampled_updates"] <= budget
        assert r["samples_per_insert"] <= RATIO + BUFFER / total
        assert r["sampled"] == r["sampled_updates"] * 32
        stack.wait_for(
            "the learner to see the refusals",
            lambda: stack.values("learner").get("refused", 0) > 0,
            timeout=30,
        )
        learner = stack.values("learner")
        assert learner["step"] <= r["sampled_updates"] and learner["episodes"] > 0

        for name in ("learner", "replay"):
            assert stack.stop(name) == 0, stack.log(name)
        assert "final:" in stack.log("learner") and "final:" in stack.log("replay")
        assert (stack.run_dir / "learner" / "checkpoint.safetensors").is_file()
        assert (stack.run_dir / "replay" / "checkpoint.safetensors").is_file()
        weights, meta = read_policy_file(stack.run_dir / "policy.safetensors")
        assert "actor.fc0.weight" in weights and int(meta["learner_step"]) >= 2 * BROADCAST_EVERY
        assert stack.stop("router") == 0
    finally:
        stack.close()


@pytest.mark.slow
def test_replay_drops_a_malformed_chunk_and_keeps_serving(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    rng = np.random.default_rng(3)
    try:
        # Started before its router: the client waits for it (start order does not matter).
        stack.start_service(
            "replay",
            "replay",
            "--set",
            "replay.min_size=20",
            "--set",
            "replay_service.stats_every_s=0.2",
            "--set",
            "viz.sink=off",
        )
        stack.start_router()
        pub = bus.declare_publisher(stack.session, keys.transitions(stack.run_id, 5))
        publish_until_counted(
            stack,
            pub,
            make_chunk(5, 0, 20, rng),
            lambda: stack.values("replay").get("actor.5.chunks") == 1,
        )
        pub.put(b"\x93\x01\x02 definitely not a chunk")
        wrong_actor = make_chunk(6, 1, 20, rng)  # claims actor 6 on actor 5's key
        pub.put(m.encode(wrong_actor))
        pub.put(m.encode(make_chunk(5, 1, 20, rng)))
        stack.wait_for(
            "the bad chunks to be counted and the good one inserted",
            lambda: (
                stack.values("replay").get("rejected") == 2
                and stack.values("replay").get("actor.5.chunks") == 2
            ),
            timeout=30,
        )
        r = stack.values("replay")
        assert r["size"] == 40 and r["inserted"] == 40 and r["actors"] == 1
        assert r["rejected.garbage"] == 1 and r["rejected.actor"] == 1
        bad = bus.query(
            stack.session, keys.replay_sample(stack.run_id), b"not a request", timeout=10.0
        )
        assert len(bad) == 1 and not bad[0].ok  # an explicit error reply, not silence
        assert sample_once(stack).status == "ok"  # still serving
        stack.wait_for(
            "the bad query to be counted",
            lambda: stack.values("replay").get("rejected") == 3,
            timeout=30,
        )
        assert "dropped a message from sg/" in stack.log("replay")
        assert stack.stop("replay") == 0
    finally:
        stack.close()


@pytest.mark.slow
def test_actor_stops_after_steps_and_stamps_its_chunks(tmp_path: Path, free_port: int) -> None:
    """No learner and no replay at all: the actor acts on its own weights and never waits
    (no limiter to pace it); --steps ends it (actor.deliver_s=0: it does not wait for a
    replay to acknowledge its chunks). Its Rerun file holds every step it took."""
    stack = Stack(tmp_path, free_port)
    steps, chunk = 300, 40
    try:
        stack.start_router()
        chunks = bus.Inbox.subscribe(stack.session, keys.transitions(stack.run_id), capacity=4096)
        episodes = bus.Inbox.subscribe(stack.session, keys.episodes(stack.run_id), capacity=4096)
        try:
            # The subscriptions reach the router before the actor's session opens.
            time.sleep(0.5)
            actor = stack.start_service(
                "actor",
                "actor",
                "--id",
                "3",
                "--steps",
                str(steps),
                "--set",
                f"actor.chunk={chunk}",
                "--set",
                "actor.weights_wait_s=0",
                "--set",
                "actor.deliver_s=0",
            )
            assert actor.wait(START_TIMEOUT) == 0, stack.log("actor")
            stack.running.discard("actor")
            got: list[m.TransitionChunk] = []
            deadline = time.monotonic() + 30
            while sum(c.batch.size for c in got) < steps and time.monotonic() < deadline:
                got += [
                    c
                    for _, c in chunks.drain_decoded(
                        m.decode_transition_chunk, m.Rejects(), obs_dim=OBS_DIM
                    )
                ]
                time.sleep(0.05)
            eps = [
                e for _, e in episodes.drain_decoded(m.decode_episode, m.Rejects(), obs_dim=OBS_DIM)
            ]
        finally:
            chunks.close()
            episodes.close()
        seqs = [c.seq for c in got]
        assert seqs == list(range(len(got))), seqs  # in order, none lost, none twice
        first = np.cumsum([0] + [c.batch.size for c in got])[:-1]
        assert [c.first for c in got] == first.tolist()
        assert sum(c.batch.size for c in got) == steps
        assert all(c.actor == 3 and c.version == 0 and c.batch.size <= chunk for c in got)
        assert eps and [e.seq for e in eps] == list(range(len(eps)))
        assert "local version-0 weights" in stack.log(
            "actor"
        ) and "final: env_step 300" in stack.log("actor")
        assert "throttled_s 0," in stack.log("actor")

        # The view (viz.sink=save by default): runs/<id>/viz/actor-3.rrd, read back whole. Its
        # trajectories, episode by episode, are the steps of the chunks, coloured by the
        # controller that drove each one.
        rrd = stack.run_dir / "viz" / "actor-3.rrd"
        rows = read_rrd(rrd)
        assert "world/static/arena" in rows and any(
            e.startswith("world/actors/3/trajectory/") for e in rows
        )
        drawn = trajectories(rows, 3)
        assert len(drawn) in (len(eps), len(eps) + 1)  # the finished episodes, and the one cut off
        controllers = np.concatenate([c.batch.controller for c in got]).astype(np.int64)
        np.testing.assert_array_equal(
            np.concatenate([ctl for _, ctl in drawn.values()]), controllers
        )
    finally:
        stack.close()


@pytest.mark.slow
def test_services_refuse_a_bad_config(tmp_path: Path) -> None:
    bad = tmp_path / "run.toml"
    bad.write_text("[replay_service]\nsamples_per_insert = -1\n")
    for service, needle in (
        ("replay", "replay_service.samples_per_insert"),
        ("learner", "learner.prefetch"),
        ("actor", "unknown key actor.nope"),
    ):
        args = {
            "replay": ["--config", str(bad)],
            "learner": ["--set", "learner.prefetch=0"],
            "actor": ["--set", "actor.nope=1"],
        }[service]
        proc = subprocess.run(
            [sys.executable, "-m", "sguide.cli", service, *args, "--connect", "tcp/127.0.0.1:9"],
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 2 and needle in proc.stderr, (service, proc.stdout, proc.stderr)


# ----------------------------------------------------------------------------- in-process units


def test_rate_limiter_follows_the_ratio_with_its_error_buffer() -> None:
    from sguide.services.replay.limiter import RateLimiter

    lim = RateLimiter(ratio=0.5, min_size=100, error_buffer=4)
    lim.inserted = 99
    assert not lim.ready() and not lim.can_sample(1)
    lim.inserted = 100  # budget = error buffer
    served = 0
    while lim.can_sample(1):
        lim.sampled += 1
        served += 1
    assert served == 4 and lim.behind() == -4
    lim.inserted += 10  # 10 more transitions allow 5 more updates
    while lim.can_sample(1):
        lim.sampled += 1
        served += 1
    assert served == 9 and lim.sampled == lim.budget() == 9
    assert not lim.can_sample(0.5)  # requests count in updates: half a batch does not fit either
    lim.inserted += 1000  # data outruns the learner: inserts are never refused
    assert lim.behind() == 0.5 * 1010 - 9 and lim.can_sample(1)


def test_seq_tracker_counts_gaps_duplicates_late_chunks_and_restarts() -> None:
    from sguide.services.replay.limiter import SeqTracker

    t = SeqTracker()
    assert [t.accept(1, s) for s in (0, 1, 2)] == [True, True, True]
    assert t.accept(1, 1) is False and t.actors[1].duplicates == 1
    assert t.accept(1, 5) is True and t.actors[1].gaps == 2  # 3 and 4 missing
    assert t.accept(1, 4) is True and t.actors[1].gaps == 1  # a late chunk fills its gap
    assert t.accept(1, 4) is False and t.actors[1].duplicates == 2
    assert t.accept(2, 0) is True and t.actors[2].gaps == 0  # actors are independent
    assert t.accept(1, 0) is True  # seq 0 again: the actor restarted
    s = t.actors[1]
    assert s.restarts == 1 and s.next_seq == 1 and s.gaps == 1 and s.missing == []
    restored = SeqTracker()
    restored.load_state(t.state())
    assert restored.actors == t.actors
