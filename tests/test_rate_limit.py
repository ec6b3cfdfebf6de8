"""The sample-to-insert ratio held from both sides: the replay refuses samples beyond the
budget, and throttled actors pace their env steps to the limiter's insert allowance.

The stack test runs real processes on 127.0.0.1 (router, replay, learner, a throttled
actor, then an unthrottled one) and reads the services' stats; every wait is bounded by a
deadline on a condition. The units test the pieces in-process.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from helpers import Stack, make_batch, small_stack_sets

from sguide.common.config import Config
from sguide.common.transport import bus
from sguide.common.transport import messages as m
from sguide.services.actor.outbox import Outbox
from sguide.services.actor.transport import Pacer
from sguide.services.learner.service import take_replies
from sguide.services.replay.limiter import RateLimiter

R, BUFFER, MIN_SIZE, CHUNK = 1.0, 30.0, 200, 10
WINDOW = 400  # inserted transitions in the steady window
# Over a window of W inserts the updates may differ from R*W by what the limits allow at
# its two ends: the learner up to BUFFER ahead, the data up to BUFFER (+ one step) ahead.
RATIO_SLACK = (2 * BUFFER + 1) / WINDOW


def ahead(v: dict[str, float]) -> float:
    """Updates the data is ahead of the learner: R*(inserted - min_size) - sampled."""
    return R * max(0.0, v["inserted"] - MIN_SIZE) - v["sampled_updates"]


def next_stats(stack: Stack, actor: str) -> dict[str, float]:
    """The actor's next stats message (sent after this call)."""
    stack.update()
    seen = len(stack.history)
    stack.wait_for(
        f"actor {actor}'s next stats",
        lambda: any(s.service == "actor" and s.id == actor for s in stack.history[seen:]),
        timeout=30,
    )
    return stack.values("actor", actor)


@pytest.mark.slow
def test_throttled_actor_holds_the_ratio_and_an_unthrottled_one_runs_ahead(
    tmp_path: Path, free_port: int
) -> None:
    stack = Stack(tmp_path, free_port)
    sets = small_stack_sets(
        MIN_SIZE, R, BUFFER, f"actor.chunk={CHUNK}", "learner.policy_every=100000"
    )
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *sets)
        stack.start_service(
            "actor0", "actor", "--id", "0", *sets, "--set", "actor.weights_wait_s=0"
        )
        # No learner yet: the throttled actor fills min_size plus the error buffer, then waits.
        stack.wait_for(
            "the actor to wait on the limiter",
            lambda: (
                stack.values("actor", "0").get("throttle_waits", 0) > 0
                and stack.values("replay").get("inserted", 0) >= MIN_SIZE
            ),
        )
        stack.start_service("learner", "learner", *sets)
        stack.wait_for(
            "the learner to update", lambda: stack.values("learner").get("step", 0) >= 50
        )

        start = stack.values("replay")
        stack.wait_for(
            f"{WINDOW} more transitions",
            lambda: stack.values("replay").get("inserted", 0) >= start["inserted"] + WINDOW,
            timeout=90,
        )
        end = stack.values("replay")
        ratio = (end["sampled_updates"] - start["sampled_updates"]) / (
            end["inserted"] - start["inserted"]
        )
        assert max(0.7, 1 - RATIO_SLACK) * R <= ratio <= R * (1 + RATIO_SLACK), (ratio, start, end)
        replay_stats = [s.values for s in stack.history if s.service == "replay"]
        for v in replay_stats:  # at every moment: the learner within the budget, the data too
            assert v["sample_budget"] == R * (v["inserted"] - MIN_SIZE) + BUFFER, v
            assert v["sampled_updates"] <= max(0.0, v["sample_budget"]), v
            assert ahead(v) <= BUFFER + R, v  # one step of rounding
        actor0 = stack.values("actor", "0")
        assert actor0["paced"] == 1 and actor0["throttled_s"] > 0 and actor0["limiter_received"] > 0

        # An actor with throttle off steps flat out: the data outruns the learner, while the
        # throttled one holds still (the allowance is negative).
        stack.start_service(
            "actor1",
            "actor",
            "--id",
            "1",
            *sets,
            "--set",
            "actor.weights_wait_s=0",
            "--set",
            "actor.throttle=false",
        )
        stack.wait_for(
            "the unthrottled actor to run ahead",
            lambda: ahead(stack.values("replay")) > 10 * BUFFER,
        )
        held = next_stats(stack, "0")["env_step"]
        stack.wait_for(
            "it to run further ahead", lambda: ahead(stack.values("replay")) > 20 * BUFFER
        )
        assert next_stats(stack, "0")["env_step"] - held <= 1  # one step of rounding at most
        v = stack.values("actor", "1")
        assert v["throttle"] == 0 and v["throttle_waits"] == 0 and v["env_step"] > 10 * BUFFER

        # Nothing was lost on the way: every transition of both actors is in the table.
        for name in ("actor1", "actor0"):
            assert stack.stop(name) == 0, stack.log(name)
        stack.wait_for(
            "the actors' final stats",
            lambda: all(stack.values("actor", i).get("stopped") == 1 for i in ("0", "1")),
            timeout=30,
        )
        sent = {i: stack.values("actor", i)["transitions_sent"] for i in ("0", "1")}
        stack.wait_for(
            "the replay to count every transition",
            lambda: all(
                stack.values("replay").get(f"actor.{i}.transitions") == n for i, n in sent.items()
            ),
            timeout=30,
        )
        r = stack.values("replay")
        assert r["gaps"] == 0 and r["duplicates"] == 0 and r["inserted"] == sum(sent.values())
        for name in ("learner", "replay", "router"):
            assert stack.stop(name) == 0, stack.log(name)
    finally:
        stack.close()


# ----------------------------------------------------------------------------- units


def limiter_message(
    lim: RateLimiter, actors: int = 1, counted: dict[str, int] | None = None
) -> m.LimiterMessage:
    return m.decode_limiter(m.encode(lim.message(seq=0, actors=actors, counted=counted or {})))


def test_insert_allowance_is_what_keeps_the_data_within_the_buffer() -> None:
    lim = RateLimiter(ratio=0.5, min_size=100, error_buffer=4)
    assert lim.insert_allowance() == 100 + 8  # before min_size: fill it, plus the buffer's worth
    lim.inserted = 100 + 8
    assert lim.insert_allowance() == 0 and lim.behind() == lim.error_buffer
    while lim.can_sample(1):  # the learner takes the whole budget: 2 * buffer updates
        lim.sampled += 1
    assert lim.sampled == 8 and lim.insert_allowance() == 16  # 8 updates at R 0.5 = 16 transitions
    lim.inserted += 20  # an overshoot shows as a negative allowance
    assert lim.insert_allowance() == -4
    msg = limiter_message(lim, actors=2, counted={"0": 100, "7": 28})
    assert (msg.inserted, msg.sampled, msg.allowance, msg.actors) == (128, 8.0, -4.0, 2)
    assert msg.counted == {"0": 100, "7": 28}
    assert (msg.samples_per_insert, msg.error_buffer, msg.min_size) == (0.5, 4.0, 100)


def test_pacer_counts_its_uncounted_transitions_against_its_share() -> None:
    lim = RateLimiter(ratio=1.0, min_size=0, error_buffer=10)
    pacer = Pacer(actor_id=3, stale_s=2.0)
    assert pacer.may_step(10_000, 10_000, now=100.0)  # nothing heard: not held
    lim.inserted = 40  # 40 of this actor's 50 counted (10 on the way); the other actor none yet
    lim.sampled = 40  # allowance 10, 5 for each of 2 actors
    pacer.update(limiter_message(lim, actors=2, counted={"3": 40}), now=100.0)
    assert pacer.share == 5 and pacer.uncounted(50, 50) == 10
    assert not pacer.may_step(50, 50, now=100.1)  # 10 uncounted > 5: held
    # The same snapshot again grants nothing new: held until the replay counts more or the
    # learner samples more.
    pacer.update(limiter_message(lim, actors=2, counted={"3": 40}), now=100.2)
    assert not pacer.may_step(50, 50, now=100.3)
    lim.inserted = 50  # the 10 arrived: 0 uncounted, allowance 0
    pacer.update(limiter_message(lim, actors=2, counted={"3": 50}), now=100.4)
    assert not pacer.may_step(50, 50, now=100.5)
    lim.sampled = 60  # the learner sampled 20: 10 each
    pacer.update(limiter_message(lim, actors=2, counted={"3": 50}), now=100.6)
    assert [pacer.may_step(s, 50, now=100.7) for s in (50, 59, 60)] == [True, True, False]
    # A count larger than what this actor ever sent is from its former run (restarted).
    assert pacer.uncounted(5, 0) == 5
    assert pacer.fresh(102.6) and not pacer.fresh(102.7) and pacer.may_step(60, 50, now=102.7)


def test_limiter_message_validation() -> None:
    good = limiter_message(RateLimiter(1.0, 10, 5))
    assert m.decode_any(m.encode(good)) == good
    for field, bad in (
        ("samples_per_insert", 0.0),
        ("error_buffer", -1.0),
        ("actors", 0),
        ("allowance", float("nan")),
        ("sampled", -2.0),
        ("counted", {"0": -1}),
        ("counted", {"a/b": 1}),
        ("counted", [1]),
    ):
        obj = msgpack.unpackb(m.encode(good))
        obj[field] = bad
        with pytest.raises(m.MessageError):
            m.decode_limiter(msgpack.packb(obj))


def test_learner_treats_rate_limited_and_not_ready_as_refusals() -> None:
    from sguide.common.types import SampledBatch

    n, d = 4, 124
    batch = SampledBatch(
        transitions=make_batch(n, d),
        indices=np.arange(n, dtype=np.int64),
        keys=np.arange(n, dtype=np.int64),
        weights=np.ones(n, np.float32),
    )
    other = batch._replace(keys=batch.keys + 50)
    replies = [
        bus.Reply(key, m.encode(msg), True)
        for key, msg in (
            ("a", m.SampleReply(status="rate_limited", table_size=9)),
            ("b", m.SampleReply(status="not_ready", table_size=3)),
            ("c", m.SampleReply(status="ok", table_size=9, batches=[batch])),
            ("d", m.SampleReply(status="ok", table_size=9, batches=[batch, other])),
        )
    ]
    rejects = m.Rejects("test")
    batches, refusals = take_replies(replies, rejects, obs_dim=d)
    assert refusals == ["rate_limited", "not_ready"] and rejects.total == 0
    # every batch of every reply, in order
    assert [b.keys.tolist() for b in batches] == [[0, 1, 2, 3], [0, 1, 2, 3], [50, 51, 52, 53]]
    assert take_replies(replies[:1], rejects, obs_dim=d) == ([], ["rate_limited"])


def test_batches_allowed_never_exceed_the_budget() -> None:
    lim = RateLimiter(1.0, 10, 2.5)
    assert lim.batches_allowed(1.0, 4) == 0  # not ready: below min_size
    lim.inserted = 10
    assert lim.batches_allowed(1.0, 4) == 2  # budget 2.5 updates
    assert lim.batches_allowed(0.5, 4) == 4  # half batches: 5 fit, 4 asked
    assert lim.batches_allowed(1.0, 1) == 1
    lim.sampled = 2.0
    assert lim.batches_allowed(1.0, 4) == 0 and not lim.can_sample(1.0)
    for n in range(1, 6):  # whatever is asked: within the budget, and as many as fit
        k = lim.batches_allowed(0.25, n)
        assert lim.can_sample(k * 0.25) and (k == n or not lim.can_sample((k + 1) * 0.25))


def test_paced_actor_waits_without_blocking_a_stop() -> None:
    """`ActorService.pace` waits while the share is used up and returns once a stop is set."""
    from sguide.services.actor.service import ActorService

    svc = ActorService.__new__(ActorService)  # only the pacing parts: no sim, no bus
    svc.pacer, svc.paced, svc.throttled_s, svc.throttle_waits = (
        Pacer(0, stale_s=60.0),
        False,
        0.0,
        0,
    )
    svc.logger = logging.getLogger("test")
    flushed = []
    svc.loop = type(
        "Loop", (), {"env_step": 7, "transitions": 7, "flush": lambda self: flushed.append(1)}
    )()
    svc.sink = type(
        "Sink",
        (),
        {"transitions_sent": 5, "outbox": Outbox(0, 1, 10, 2.0), "take_limiter": lambda s, m: 0},
    )()
    svc.cfg = Config()
    svc.presence = type("P", (), {"tick": lambda self, values: None})()
    lim = RateLimiter(1.0, 0, 1)
    lim.inserted = 50  # far ahead of the learner
    msg = limiter_message(lim)

    class OneMessage:
        received, sent = 0, False

        def poll(self, wait_s: float = 0.0) -> m.LimiterMessage | None:
            if self.sent:
                time.sleep(wait_s)  # nothing more comes
                return None
            self.sent = True
            return msg

    svc.limiter = OneMessage()
    stop = threading.Event()
    pacing = threading.Thread(target=svc.pace, args=(stop,), daemon=True)
    pacing.start()
    pacing.join(0.3)
    assert pacing.is_alive() and svc.throttle_waits == 1 and svc.paced  # held: no allowance
    assert flushed == [1]  # its partial chunk went out for the replay to count
    stop.set()
    pacing.join(10)
    assert not pacing.is_alive() and svc.throttled_s > 0
