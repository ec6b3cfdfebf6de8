"""Batched sampling and priorities between the replay and the learner: several batches per
SampleReply (within the rate limiter's allowance, each sampled as a single one would be)
and the priorities of several updates in one PriorityUpdate.

In-process services on real Zenoh sessions (clients of a router on 127.0.0.1, multicast
scouting off): the replay's own `answer` and `take_priorities` serve what the learner's
`Prefetcher` and `ZenohPriorities` send. Every wait is bounded by a deadline on a condition.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import pytest
from helpers import make_chunk

from sguide.common.config import Config, ConfigError, load_config
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import SampledBatch
from sguide.services.learner.service import (
    Prefetcher,
    ZenohPriorities,
    check_config,
)
from sguide.services.replay.service import ReplayService

BATCH, MIN_SIZE, CAPACITY = 8, 16, 32
LOG = logging.getLogger("test.sample_batches")


def replay_config(bus_config: object, *extra: str) -> Config:
    sets = [
        "viz.sink=off",
        f"ddpg.batch_size={BATCH}",
        f"replay.min_size={MIN_SIZE}",
        f"replay.capacity={CAPACITY}",
        "replay_service.samples_per_insert=1.0",
        "replay_service.error_buffer=2.5",
        *extra,
    ]
    return dataclasses.replace(load_config(None, sets), bus=bus_config)


@contextmanager
def replay_on_bus(cfg: Config, run_dir: Path) -> Iterator[tuple[ReplayService, object]]:
    """A connected ReplayService (not running its loop) and a second session to talk to it."""
    with ExitStack() as stack:
        served = stack.enter_context(bus.open_session(cfg.bus))
        other = stack.enter_context(bus.open_session(cfg.bus))
        svc = ReplayService(cfg, run_dir, resume=False, logger=LOG)
        svc.connect(served)
        try:
            yield svc, other
        finally:
            svc.close()


def insert(svc: ReplayService, seq: int, n: int) -> None:
    chunk = make_chunk(0, seq, n, rng=seq)
    assert svc.insert_chunk(m.encode(chunk), keys.transitions(svc.cfg.bus.run_id, 0))


def ask(svc: ReplayService, session: object, batches: int) -> m.SampleReply:
    """One SampleRequest from `session`, answered by `svc.answer` (sent again while the
    queryable is not routed yet: such a query reaches nobody)."""
    request = m.encode(m.SampleRequest(batch_size=BATCH, step=1, batches=batches))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        pending = bus.start_query(session, keys.replay_sample(svc.cfg.bus.run_id), request)
        q = svc.queries.recv(2.0)
        if q is not None:
            svc.answer(q)
        replies = pending.result()
        if replies:
            assert len(replies) == 1 and replies[0].ok, replies
            return m.decode_sample_reply(replies[0].payload, obs_dim=svc.obs_dim)
    raise AssertionError("the replay's queryable never answered")


def test_multi_batch_reply_never_exceeds_the_limiters_allowance(
    zenoh_router, tmp_path: Path
) -> None:
    cfg = replay_config(zenoh_router.bus_config())
    with replay_on_bus(cfg, tmp_path / "run") as (svc, learner):
        assert ask(svc, learner, 4).status == "not_ready"  # nothing inserted yet
        insert(svc, 0, MIN_SIZE)
        # budget = R*(inserted - min_size) + error_buffer = 2.5 updates: 2 whole batches
        first = ask(svc, learner, 4)
        assert first.status == "ok" and len(first.batches) == 2
        assert all(b.transitions.size == BATCH for b in first.batches)
        assert svc.limiter.sampled == 2.0
        assert ask(svc, learner, 4).status == "rate_limited"  # 0.5 left: not one batch
        insert(svc, 1, 1)  # +1 update of budget: 3.5
        second = ask(svc, learner, 4)
        assert second.status == "ok" and len(second.batches) == 1
        assert svc.limiter.sampled == 3.0 and svc.limiter.sampled <= svc.limiter.budget()
        c = svc.counters
        assert (c.sample_requests, c.rate_limited, c.not_ready) == (4, 1, 1)
        assert c.sampled_transitions == 3 * BATCH
        assert svc.table.samples_drawn == 3  # one draw (one beta step) per batch


def test_batches_of_one_reply_are_those_single_requests_would_get(
    zenoh_router, tmp_path: Path
) -> None:
    """Same seed, same data: one request for 3 batches gives exactly the batches (and the
    beta schedule's state) of 3 requests for one."""
    cfg = replay_config(zenoh_router.bus_config(), "replay_service.error_buffer=100")
    got: list[list[SampledBatch]] = []
    for name, per_request in (("batched", 3), ("single", 1)):
        with replay_on_bus(cfg, tmp_path / name) as (svc, learner):
            for seq in range(3):
                insert(svc, seq, 10)
            slots = np.arange(30)
            svc.table.update_priorities(slots, svc.table.store.keys[slots], np.linspace(0.1, 3, 30))
            batches: list[SampledBatch] = []
            while len(batches) < 3:
                batches += ask(svc, learner, per_request).batches
            got.append(batches)
            assert svc.table.samples_drawn == 3 and svc.limiter.sampled == 3.0
    for a, b in zip(*got, strict=True):
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.keys, b.keys)
        np.testing.assert_array_equal(a.weights, b.weights)
        np.testing.assert_array_equal(a.transitions.obs, b.transitions.obs)


def wait_for(what: str, condition, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def test_batched_priorities_change_exactly_the_sampled_live_keys(
    zenoh_router, tmp_path: Path
) -> None:
    """Three updates' priorities in one message; slots overwritten since the first batch was
    sampled keep their new transitions' priority (stale, as when sent one by one)."""
    cfg = replay_config(zenoh_router.bus_config(), "replay_service.error_buffer=100")
    with replay_on_bus(cfg, tmp_path / "run") as (svc, learner):
        insert(svc, 0, CAPACITY)
        slots = np.arange(CAPACITY)
        # Slots 0..7 on top: the batch's first stratum (1/8 of the mass) lands on one of them.
        svc.table.update_priorities(slots, svc.table.store.keys[slots], (slots < 8) * 4.5 + 0.5)
        sampled = ask(svc, learner, 1).batches
        insert(svc, 1, 8)  # FIFO: overwrites slots 0..7 (new keys, the max priority)
        sampled += ask(svc, learner, 2).batches
        before = svc.table.priorities(slots)
        live_keys = svc.table.store.keys[slots].copy()

        sink = ZenohPriorities(learner, cfg.bus.run_id, step=lambda: 42, per_message=3)
        try:
            expected, stale = before.copy(), 0
            for i, b in enumerate(sampled):
                p = np.full(BATCH, 2.0 + i, np.float32)
                sink.update_priorities(b.indices, b.keys, p)
                live = live_keys[b.indices] == b.keys
                expected[b.indices[live]] = p[live]  # later updates win, as in the table
                stale += int((~live).sum())
                assert sink.sent == (1 if i == 2 else 0)  # held until the third update
            assert stale > 0  # the first batch drew some overwritten slots

            def applied() -> bool:
                for item in svc.priorities.drain():
                    svc.take_priorities(item)
                return svc.counters.priority_updates == 3

            wait_for("the batched priorities", applied)
        finally:
            sink.close()
        after = svc.table.priorities(slots)
        np.testing.assert_allclose(after, expected, rtol=1e-6)
        touched = {int(i) for b in sampled for i in b.indices}
        untouched = [i for i in range(CAPACITY) if i not in touched]
        np.testing.assert_array_equal(after[untouched], before[untouched])
        assert svc.table.stale_updates == stale
        assert svc.rejects.total == 0


def test_held_priorities_are_sent_at_close(zenoh_router) -> None:
    bus_config = zenoh_router.bus_config()
    run = bus_config.run_id
    with bus.open_session(bus_config) as replay, bus.open_session(bus_config) as learner:
        inbox = bus.Inbox.subscribe(replay, keys.replay_priorities(run), capacity=16)
        sink = ZenohPriorities(learner, run, step=lambda: 7, per_message=4)
        probe = np.array([100, 101])
        # The subscription may not be routed yet: prove the route with flushed probes.
        wait_for_route = time.monotonic() + 30
        while inbox.recv(0.2) is None:
            assert time.monotonic() < wait_for_route, "no route to the subscriber"
            sink.update_priorities(probe, probe, np.ones(2, np.float32))
            sink.flush()
        for i in range(2):
            sink.update_priorities(np.arange(2) + 2 * i, np.arange(2), np.full(2, i, np.float32))
        assert len(sink.held) == 2
        sink.close()  # held: two updates, below per_message
        while True:
            item = inbox.recv(30.0)
            assert item is not None, "the held priorities were not sent at close"
            upd = m.decode_priority_update(item.payload)
            if upd.indices.tolist() != probe.tolist():  # not a probe still on the way
                break
        assert upd.updates == 2 and upd.step == 7
        assert upd.indices.tolist() == [0, 1, 2, 3]
        assert upd.priorities.tolist() == [0.0, 0.0, 1.0, 1.0]
        inbox.close()


def test_prefetcher_queues_every_batch_of_multi_batch_replies(zenoh_router, tmp_path: Path) -> None:
    """The learner's prefetcher asks for batches_per_request per request, against the real
    replay loop, and hands the batches out one by one."""
    cfg = replay_config(
        zenoh_router.bus_config(),
        "replay_service.error_buffer=12",
        "learner.batches_per_request=3",
        "learner.prefetch=2",
    )
    with replay_on_bus(cfg, tmp_path / "run") as (svc, learner):
        insert(svc, 0, MIN_SIZE)
        stop = threading.Event()
        server = threading.Thread(target=svc.run, args=(stop,), daemon=True)
        server.start()
        prefetch = Prefetcher(learner, cfg.bus.run_id, cfg, svc.obs_dim, lambda: 0, m.Rejects())
        try:
            got = []
            deadline = time.monotonic() + 60
            while len(got) < 12:  # the whole budget: 12 updates
                assert time.monotonic() < deadline, (len(got), svc.counters)
                batch = prefetch.get(timeout=0.5)
                if batch is not None:
                    got.append(batch)
        finally:
            prefetch.close()
            stop.set()
            server.join(10)
        assert all(b.transitions.size == BATCH for b in got)
        assert svc.limiter.sampled == 12.0  # never beyond the budget
        served = svc.counters.sample_requests - svc.counters.rate_limited
        served -= svc.counters.not_ready
        assert served == 4  # 3 batches per served request
        assert prefetch.rejects.total == 0


def test_batching_is_bounded_by_the_message_limits() -> None:
    check_config(load_config(None, [f"learner.batches_per_request={m.MAX_SAMPLE_BATCHES}"]), None)
    with pytest.raises(ConfigError, match="learner.batches_per_request"):
        check_config(load_config(None, ["learner.batches_per_request=65"]), None)
    # what one message holds (Limits: max_n rows, max_bytes), never less than one batch
    laser, depth = m.sample_row_bytes(124), m.sample_row_bytes(19200)
    assert m.parts_that_fit(4, 32, laser) == 4
    assert m.parts_that_fit(4, 4096, laser) == 2
    assert m.parts_that_fit(4, 8192, laser) == 1
    assert m.parts_that_fit(4, 32, depth) == 3  # 32 transitions of 150 KB: 3 in 16 MB
    assert m.parts_that_fit(4, 512, depth) == 1
    assert m.parts_that_fit(4, 256, m.PRIORITY_ROW_BYTES) == 4
    # and such a reply does encode within the limits
    rng = np.random.default_rng(0)
    big = SampledBatch(
        make_chunk(0, 0, 32).batch._replace(
            obs=rng.random((32, 19200), np.float32), next_obs=rng.random((32, 19200), np.float32)
        ),
        np.arange(32),
        np.arange(32),
        np.ones(32, np.float32),
    )
    assert len(m.encode(m.SampleReply("ok", 32, [big] * 3))) <= m.DEFAULT_LIMITS.max_bytes


def test_a_checkpoint_sends_the_held_priorities_before_writing(tmp_path: Path) -> None:
    """A restart resumes from the checkpoint: priorities of the updates up to it that were
    still held back would never reach the replay."""
    from sguide.common.rundir import RunDir
    from sguide.common.sim import layout_for
    from sguide.common.viz import Viz
    from sguide.services.learner.learner import Learner
    from sguide.services.learner.loop import LearningLoop

    cfg = load_config(None, ["viz.sink=off"])
    run = RunDir(tmp_path)
    flushed: list[bool] = []  # per flush: was the checkpoint on disk already?
    loop = LearningLoop(
        cfg,
        Learner(layout_for(cfg.sim, cfg.sim.world), cfg, 0),
        run,
        weights=None,  # type: ignore[arg-type]  # not broadcast here
        priorities=None,  # type: ignore[arg-type]  # no update here
        viz=Viz.open(cfg.viz, "test", "learner", 0, tmp_path),
        flush_priorities=lambda: flushed.append(run.learner_checkpoint.exists()),
    )
    assert loop.checkpoint()
    assert flushed == [False] and run.learner_checkpoint.exists()
