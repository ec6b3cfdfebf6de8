"""Codec round trips of every message, and rejection of every kind of malformed one."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import msgpack
import numpy as np
import pytest
from helpers import make_batch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sguide.common.transport import keys
from sguide.common.transport import messages as m
from sguide.common.types import SampledBatch, SwitchEpisode, TransitionBatch

D = 124
FINGERPRINT = "0123456789ab"


def make_chunk(n: int = 5, d: int = D, priorities: bool = True) -> m.TransitionChunk:
    prio = np.linspace(0.1, 1.0, n, dtype=np.float32) if priorities else None
    return m.TransitionChunk(
        actor=3, seq=7, first=350, version=12, batch=make_batch(n, d), priorities=prio
    )


def make_episode(t: int = 4) -> m.EpisodeMessage:
    rng = np.random.default_rng(1)
    ep = SwitchEpisode(
        obs=rng.standard_normal((t, D), dtype=np.float32),
        decision=np.array([0, 1, 2, 0][:t], dtype=np.int8),
        ret=rng.standard_normal(t, dtype=np.float32),
        episode_return=3.5,
        event="reach",
    )
    return m.EpisodeMessage(actor=1, seq=2, version=3, episode=ep)


def make_sampled_batch(b: int = 6, seed: int = 0) -> SampledBatch:
    return SampledBatch(
        transitions=make_batch(b, rng=seed),
        indices=np.arange(b, dtype=np.int64) * 3 + seed,
        keys=np.arange(b, dtype=np.int64) + 100 + seed,
        weights=np.linspace(0.2, 1, b, dtype=np.float32),
    )


def make_sample_reply(b: int = 6, batches: int = 1) -> m.SampleReply:
    sampled = [make_sampled_batch(b, seed) for seed in range(batches)]
    return m.SampleReply(status="ok", table_size=5000, batches=sampled)


def make_weights() -> m.WeightsMessage:
    rng = np.random.default_rng(2)
    w = {
        "actor.0.weight": rng.standard_normal((100, D), dtype=np.float32),
        "actor.0.bias": np.zeros(100, np.float32),
        "switch.out.weight": np.ones((2, 100), np.float32),
    }
    return m.WeightsMessage(version=4, step=400, time=1.7e9, weights=w)


def all_messages() -> list[m.Message]:
    return [
        make_chunk(),
        make_chunk(priorities=False),
        make_episode(),
        m.PriorityUpdate(
            indices=np.array([1, 5, 9]),
            keys=np.array([10, 50, 90]),
            priorities=np.array([0.5, 1.5, 0.0], np.float32),
            step=17,
        ),
        m.SampleRequest(batch_size=32, step=9),
        m.SampleRequest(batch_size=32, step=9, batches=4),
        make_sample_reply(),
        make_sample_reply(b=5, batches=3),
        m.PriorityUpdate(
            indices=np.arange(6),
            keys=np.arange(6) + 40,
            priorities=np.linspace(0, 2, 6, dtype=np.float32),
            step=20,
            updates=3,
        ),
        m.SampleReply(status="not_ready", table_size=10),
        make_weights(),
        m.StatsMessage(service="actor", id="3", time=1.5, values={"fps": 120.0, "episodes": 4}),
        m.StatsMessage("actor", "3", 1.5, {"fps": 1.0}, FINGERPRINT, {"ddpg.n_step": "3"}),
        m.Heartbeat(service="replay", id="0", seq=11, time=2.5),
        m.Heartbeat(
            "learner", "0", 4, 2.5, loop_age_s=7.5, every_s=0.5, pid=77, fingerprint=FINGERPRINT
        ),
        replace(make_chunk(), fingerprint=FINGERPRINT),
        replace(make_episode(), fingerprint=FINGERPRINT),
        replace(make_sample_reply(), fingerprint=FINGERPRINT),
        replace(make_weights(), fingerprint=FINGERPRINT, experience={"sim.stack": "3"}),
        m.SampleReply(status="rate_limited", table_size=10),
        m.LimiterMessage(
            seq=3,
            time=1.5,
            inserted=500,
            sampled=280.0,
            samples_per_insert=1.0,
            error_buffer=200.0,
            min_size=100,
            actors=2,
            allowance=20.0,
            counted={"0": 260, "1": 240},
        ),
    ]


def assert_same(a: object, b: object) -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    elif isinstance(a, tuple) and hasattr(a, "_fields"):
        assert type(a) is type(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), (a, b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b)
        for k in a:
            assert_same(a[k], b[k])
    elif hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b)
        for name in a.__dataclass_fields__:
            assert_same(getattr(a, name), getattr(b, name))
    else:
        assert a == b, (a, b)


@pytest.mark.parametrize("msg", all_messages(), ids=lambda x: type(x).__name__)
def test_round_trip_every_message(msg: m.Message) -> None:
    payload = m.encode(msg)
    assert isinstance(payload, bytes)
    assert_same(msg, m.decode_any(payload))


def test_huge_finite_floats_are_accepted() -> None:
    # The finiteness check's fast path (a float32 dot product) overflows on values like
    # these; they are finite, so the exact fallback must accept them.
    c = make_chunk()
    big = np.full_like(c.batch.obs, 3e38)
    c.batch = c.batch._replace(obs=big, next_obs=-big)
    got = m.decode_transition_chunk(m.encode(c), obs_dim=D)
    np.testing.assert_array_equal(got.batch.obs, big)
    np.testing.assert_array_equal(got.batch.next_obs, -big)


def test_per_message_decoders_and_kind_mismatch() -> None:
    chunk = m.decode_transition_chunk(m.encode_transition_chunk(make_chunk()), obs_dim=D)
    # Transition chunks decode to READ-ONLY views of the payload (the replay copies them into
    # its table); every other decoder returns fresh, writable copies.
    assert chunk.batch.size == 5
    assert all(not getattr(chunk.batch, f).flags.writeable for f in chunk.batch._fields)
    with pytest.raises(ValueError):
        chunk.batch.obs[0, 0] = 1.0
    assert m.decode_any(m.encode(make_chunk())).batch.obs.flags.writeable
    assert (
        m.decode_sample_reply(m.encode(make_sample_reply()))
        .batches[0]
        .transitions.obs.flags.writeable
    )
    assert m.decode_sample_reply(m.encode(make_sample_reply())).batches[0].indices.dtype == np.int64
    with pytest.raises(m.MessageError) as e:
        m.decode_weights(m.encode(make_chunk()))
    assert e.value.reason == "kind"


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(1, 20),
    d=st.integers(1, 40),
    data=st.data(),
)
def test_transition_chunk_round_trip_property(n: int, d: int, data: st.DataObject) -> None:
    floats = st.floats(-1e6, 1e6, width=32, allow_nan=False)
    obs = data.draw(hnp.arrays(np.float32, (n, d), elements=floats))
    nxt = data.draw(hnp.arrays(np.float32, (n, d), elements=floats))
    act = data.draw(hnp.arrays(np.float32, (n, 2), elements=floats))
    rew = data.draw(hnp.arrays(np.float32, n, elements=floats))
    done = data.draw(hnp.arrays(np.float32, n, elements=st.sampled_from([0.0, 1.0])))
    unit = st.floats(0.0, 1.0, width=32)
    discount = data.draw(hnp.arrays(np.float32, n, elements=unit)) * (1 - done)
    ctrl = data.draw(hnp.arrays(np.int8, n, elements=st.integers(0, 2)))
    batch = TransitionBatch(obs, act, rew, nxt, done, discount, ctrl)
    msg = m.TransitionChunk(0, 1, 2, 3, batch)
    assert_same(msg, m.decode_transition_chunk(m.encode(msg), obs_dim=d))


@settings(max_examples=20, deadline=None)
@given(
    weights=st.dictionaries(
        st.text("abcdefgh._0123456789", min_size=1, max_size=12),
        hnp.arrays(
            np.float32,
            hnp.array_shapes(max_dims=3, max_side=8),
            elements=st.floats(-10, 10, width=32),
        ),
        min_size=1,
        max_size=5,
    )
)
def test_weights_round_trip_property(weights: dict[str, np.ndarray]) -> None:
    msg = m.WeightsMessage(version=1, step=2, time=3.0, weights=weights)
    assert_same(msg, m.decode_weights(m.encode(msg)))


# ----------------------------------------------------------------------------- rejection


def raw_chunk(**changes: object) -> dict:
    """The msgpack map of a valid chunk, with fields replaced (None deletes)."""
    obj = msgpack.unpackb(m.encode(make_chunk()), raw=False)
    for k, v in changes.items():
        if v is None:
            obj.pop(k)
        else:
            obj[k] = v
    return obj


def arr(a: np.ndarray, dtype: str | None = None, shape: list | None = None) -> dict:
    return {
        "dtype": dtype or a.dtype.str,
        "shape": list(a.shape) if shape is None else shape,
        "data": a.tobytes(),
    }


nan_obs = np.full((5, D), np.nan, np.float32)
bad_payloads = {
    "garbage": (b"\x00\x01\xffnot msgpack at all", "garbage"),
    "not a map": (msgpack.packb([1, 2, 3]), "garbage"),
    "truncated": (m.encode(make_chunk())[:-10], "garbage"),
    "no schema version": (msgpack.packb(raw_chunk(v=None)), "schema_version"),
    "future schema version": (msgpack.packb(raw_chunk(v=99)), "schema_version"),
    "unknown kind": (msgpack.packb(raw_chunk(kind="teleport")), "kind"),
    "missing field": (msgpack.packb(raw_chunk(reward=None)), "missing_field"),
    "wrong type (actor a string)": (msgpack.packb(raw_chunk(actor="three")), "type"),
    "wrong type (obs a list)": (msgpack.packb(raw_chunk(obs=[[1.0] * D] * 5)), "type"),
    "negative seq": (msgpack.packb(raw_chunk(seq=-1)), "range"),
    "wrong dtype (float64 obs)": (
        msgpack.packb(raw_chunk(obs=arr(np.zeros((5, D)), "<f8"))),
        "dtype",
    ),
    "non-whitelisted dtype": (
        msgpack.packb(raw_chunk(obs=arr(np.zeros((5, D), np.float32), "O"))),
        "dtype",
    ),
    "shape vs bytes": (
        msgpack.packb(raw_chunk(obs=arr(np.zeros((5, D), np.float32), shape=[5, D + 1]))),
        "shape",
    ),
    "wrong N in reward": (msgpack.packb(raw_chunk(reward=arr(np.zeros(4, np.float32)))), "shape"),
    "action dim 3": (msgpack.packb(raw_chunk(action=arr(np.zeros((5, 3), np.float32)))), "shape"),
    "next_obs dim differs": (
        msgpack.packb(raw_chunk(next_obs=arr(np.zeros((5, D - 1), np.float32)))),
        "shape",
    ),
    "NaN obs": (msgpack.packb(raw_chunk(obs=arr(nan_obs))), "not_finite"),
    "inf reward": (
        msgpack.packb(raw_chunk(reward=arr(np.array([0, 0, np.inf, 0, 0], np.float32)))),
        "not_finite",
    ),
    "controller 7": (
        msgpack.packb(raw_chunk(controller=arr(np.array([0, 1, 7, 0, 0], np.int8)))),
        "range",
    ),
    "done 0.5": (msgpack.packb(raw_chunk(done=arr(np.full(5, 0.5, np.float32)))), "range"),
    "done NaN": (
        msgpack.packb(raw_chunk(done=arr(np.array([0, 1, np.nan, 0, 0], np.float32)))),
        "not_finite",
    ),
    "controller -1": (
        msgpack.packb(raw_chunk(controller=arr(np.array([0, -1, 2, 0, 0], np.int8)))),
        "range",
    ),
    "one -inf in obs": (
        msgpack.packb(
            raw_chunk(
                obs=arr(
                    np.where(np.arange(5 * D).reshape(5, D) == 17, -np.inf, 0).astype(np.float32)
                )
            )
        ),
        "not_finite",
    ),
    "negative priority": (
        msgpack.packb(raw_chunk(priorities=arr(-np.ones(5, np.float32)))),
        "range",
    ),
    "unknown source": (msgpack.packb(raw_chunk(source="lab")), "range"),
    "source not a string": (msgpack.packb(raw_chunk(source=1)), "type"),
    "too many rows": (msgpack.packb(raw_chunk(obs=arr(np.zeros((9000, 1), np.float32)))), "limit"),
    "oversized": (b"\x00" * (m.DEFAULT_LIMITS.max_bytes + 1), "too_large"),
}


@pytest.mark.parametrize("case", list(bad_payloads), ids=str)
def test_malformed_chunk_is_rejected_and_counted(
    case: str, caplog: pytest.LogCaptureFixture
) -> None:
    payload, reason = bad_payloads[case]
    with pytest.raises(m.MessageError) as e:
        m.decode_transition_chunk(payload)
    assert e.value.reason == reason, str(e.value)
    rejects = m.Rejects("replay")
    with caplog.at_level(logging.WARNING, logger="sguide.messages"):
        assert rejects.decode(m.decode_any, payload, sender="sg/r/transitions/9") is None
    assert rejects[reason] == 1 and rejects.total == 1
    assert "sg/r/transitions/9" in caplog.text and reason in caplog.text


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_corrupted_payloads_raise_only_message_error(data: st.DataObject) -> None:
    """Flip, cut or splice bytes of valid messages: decoding either succeeds (the change
    hit a value) or raises MessageError -- never another exception."""
    payload = bytearray(data.draw(st.sampled_from([m.encode(x) for x in all_messages()[:7]])))
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(payload)))
    try:
        m.decode_any(bytes(payload[:cut]))
    except m.MessageError:
        pass


@given(
    obj=st.recursive(
        st.none()
        | st.booleans()
        | st.integers(-(2**63), 2**64 - 1)
        | st.floats()
        | st.text(max_size=8)
        | st.binary(max_size=16),
        lambda inner: (
            st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
        ),
        max_leaves=20,
    )
)
@settings(max_examples=200, deadline=None)
def test_arbitrary_msgpack_values_raise_only_message_error(obj: object) -> None:
    for framed in (
        obj,
        {"v": 1, "kind": "transitions", "obs": obj, "actor": obj},
        {"v": 1, "kind": "stats", "service": "a", "id": "0", "time": 1.0, "values": obj},
    ):
        try:
            m.decode_any(msgpack.packb(framed))
        except m.MessageError:
            pass


def test_obs_dim_checked_against_expected() -> None:
    with pytest.raises(m.MessageError, match="obs dim 124, expected 40"):
        m.decode_transition_chunk(m.encode(make_chunk()), obs_dim=40)


def test_small_limits_reject_large_messages() -> None:
    tight = m.Limits(max_bytes=1000)
    with pytest.raises(m.MessageError) as e:
        m.decode_any(m.encode(make_chunk()), limits=tight)
    assert e.value.reason == "too_large"
    with pytest.raises(m.MessageError) as e:
        m.decode_any(m.encode(make_chunk(n=5, d=50)), limits=m.Limits(max_dim=40))
    assert e.value.reason == "limit"


def test_other_messages_rejected() -> None:
    good_w = msgpack.unpackb(m.encode(make_weights()), raw=False)
    cases = [
        ({**good_w, "tensors": b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}"}, "weights"),
        ({**good_w, "time": float("nan")}, "not_finite"),
        (
            {"v": 1, "kind": "stats", "service": "a/b", "id": "0", "time": 1.0, "values": {}},
            "range",
        ),
        (
            {
                "v": 1,
                "kind": "stats",
                "service": "actor",
                "id": "0",
                "time": 1.0,
                "values": {"x": "1"},
            },
            "type",
        ),
        (
            {
                "v": 1,
                "kind": "stats",
                "service": "actor",
                "id": "0",
                "time": 1.0,
                "values": {"x": math.inf},
            },
            "not_finite",
        ),
        (
            {"v": 1, "kind": "heartbeat", "service": "actor", "id": "0", "seq": True, "time": 1.0},
            "type",
        ),
        ({"v": 1, "kind": "sample_request", "batch_size": 0, "step": 0}, "range"),
        ({"v": 1, "kind": "sample_reply", "status": "maybe", "table_size": 0}, "range"),
    ]
    ep = msgpack.unpackb(m.encode(make_episode()), raw=False)
    cases.append(({**ep, "event": "exploded"}, "range"))
    cases.append(({**ep, "ret": arr(np.zeros(3, np.float32))}, "shape"))
    pu = msgpack.unpackb(
        m.encode(m.PriorityUpdate(np.arange(3), np.arange(3), np.ones(3, np.float32))), raw=False
    )
    cases.append(({**pu, "keys": arr(np.arange(4, dtype=np.int64))}, "shape"))
    cases.append(({**pu, "priorities": arr(np.array([1, np.nan, 1], np.float32))}, "not_finite"))
    rejects = m.Rejects("test", log_every_s=60)
    for obj, reason in cases:
        with pytest.raises(m.MessageError) as e:
            m.decode_any(msgpack.packb(obj))
        assert e.value.reason == reason, (obj.get("kind"), str(e.value))
        rejects.decode(m.decode_any, msgpack.packb(obj))
    assert rejects.total == len(cases)


def test_check_weights_names_and_shapes() -> None:
    w = make_weights().weights
    m.check_weights(w, {k: v.shape for k, v in w.items()})
    with pytest.raises(m.MessageError, match="missing"):
        m.check_weights(w, {**{k: v.shape for k, v in w.items()}, "critic.w": (1,)})
    with pytest.raises(m.MessageError, match="shape"):
        m.check_weights(w, {k: (1, 2) for k in w})


def test_rejects_logging_is_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    rejects = m.Rejects("replay", log_every_s=3600)
    with caplog.at_level(logging.WARNING, logger="sguide.messages"):
        for _ in range(50):
            rejects.decode(m.decode_any, b"junk", sender="x")
    assert rejects["garbage"] == 50
    assert len(caplog.records) == 1


# ----------------------------------------------------------------------------- keys


def test_keys_built_under_run_prefix() -> None:
    assert keys.transitions("run1", 3) == "sg/run1/transitions/3"
    assert keys.transitions("run1") == "sg/run1/transitions/*"
    assert keys.episodes("r", 0) == "sg/r/episodes/0"
    assert keys.replay_sample("r") == "sg/r/replay/sample"
    assert keys.replay_priorities("r") == "sg/r/replay/priorities"
    assert keys.weights("r") == "sg/r/weights"
    assert keys.stats("r", "actor", 2) == "sg/r/stats/actor/2"
    assert keys.stats("r") == "sg/r/stats/**"
    assert keys.alive("r", "actor") == "sg/r/alive/actor/*"
    assert keys.status("r", "replay") == "sg/r/status/replay"
    assert keys.service_and_id("sg/r/alive/actor/2") == ("actor", "2")
    assert keys.last_chunk(keys.transitions("r", 12)) == "12"
    assert keys.ros_topic("/scan") == "scan"
    assert keys.ros_topic("cmd_vel", "/bot1") == "bot1/cmd_vel"


@pytest.mark.parametrize("bad", ["a*b", "run$", "x#", "what?", "a/b", "", "has space", "..", "**"])
def test_bad_run_ids_are_refused(bad: str) -> None:
    with pytest.raises(keys.KeyExprError, match="run id"):
        keys.transitions(bad, 0)


def test_source_tag_of_chunks_and_episodes() -> None:
    for source in m.SOURCES:
        chunk = replace(make_chunk(), source=source)
        assert m.decode_transition_chunk(m.encode(chunk)).source == source
        episode = replace(make_episode(), source=source)
        assert m.decode_episode(m.encode(episode)).source == source
    # A message from before the field (a chunk log or outbox on disk): a sim actor's.
    assert m.decode_transition_chunk(msgpack.packb(raw_chunk(source=None))).source == "sim"
    old_episode = msgpack.unpackb(m.encode(make_episode()), raw=False)
    del old_episode["source"]
    assert m.decode_episode(msgpack.packb(old_episode)).source == "sim"
    bad = msgpack.unpackb(m.encode(make_episode()), raw=False) | {"source": "lab"}
    with pytest.raises(m.MessageError, match="'source'") as e:
        m.decode_episode(msgpack.packb(bad))
    assert e.value.reason == "range"
    with pytest.raises(m.MessageError, match="'source'"):
        m.encode(replace(make_chunk(), source="lab"))  # a sender learns first


# ----------------------------------------------------------------------------- batching


def test_batching_fields_absent_decode_as_one_as_before_they_existed() -> None:
    """Messages from before `batches` / `updates` (a learner or replay of the older shape)
    decode as holding one batch / one update."""
    req = msgpack.unpackb(m.encode(m.SampleRequest(batch_size=32, step=3)), raw=False)
    del req["batches"]
    assert m.decode_sample_request(msgpack.packb(req)) == m.SampleRequest(32, 3, batches=1)
    rep = msgpack.unpackb(m.encode(make_sample_reply(b=4)), raw=False)
    del rep["batches"]
    got = m.decode_sample_reply(msgpack.packb(rep))
    assert len(got.batches) == 1
    assert_same(got.batches[0], make_sampled_batch(4))
    pu = msgpack.unpackb(m.encode(m.PriorityUpdate(np.arange(3), np.arange(3), np.ones(3))))
    del pu["updates"]
    assert m.decode_priority_update(msgpack.packb(pu)).updates == 1


def test_multi_batch_reply_splits_back_into_its_batches_in_order() -> None:
    reply = m.decode_sample_reply(m.encode(make_sample_reply(b=5, batches=3)), obs_dim=D)
    assert [b.transitions.size for b in reply.batches] == [5, 5, 5]
    for seed, got in enumerate(reply.batches):
        assert_same(got, make_sampled_batch(5, seed))
        assert got.transitions.obs.flags.writeable  # fresh copies, as a single batch's


def test_split_priority_update_gives_each_updates_part_in_order() -> None:
    u = m.PriorityUpdate(np.arange(6), np.arange(6) + 10, np.arange(6, dtype=np.float32), 9, 3)
    parts = m.split_priority_update(u)
    assert [p[0].tolist() for p in parts] == [[0, 1], [2, 3], [4, 5]]
    assert [p[1].tolist() for p in parts] == [[10, 11], [12, 13], [14, 15]]
    assert [p[2].tolist() for p in parts] == [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]]


def test_bad_batching_fields_are_rejected_naming_the_field_and_counted() -> None:
    req = msgpack.unpackb(m.encode(m.SampleRequest(batch_size=32, batches=2)), raw=False)
    rep = msgpack.unpackb(m.encode(make_sample_reply(b=4, batches=2)), raw=False)
    pu = msgpack.unpackb(
        m.encode(m.PriorityUpdate(np.arange(4), np.arange(4), np.ones(4, np.float32), 1, 2)),
        raw=False,
    )
    cases = [
        ({**req, "batches": "4"}, "type", "batches"),
        ({**req, "batches": True}, "type", "batches"),
        ({**req, "batches": 2.0}, "type", "batches"),
        ({**req, "batches": 0}, "range", "batches"),
        ({**req, "batches": -1}, "range", "batches"),
        ({**req, "batches": m.MAX_SAMPLE_BATCHES + 1}, "range", "batches"),
        ({**req, "batches": 2**64 - 1}, "range", "batches"),
        # each within its bounds, together more than a reply's arrays may hold
        ({**req, "batch_size": 8192, "batches": 2}, "limit", "batches"),
        ({**rep, "batches": 3}, "shape", "batches"),  # 8 rows do not split in 3
        ({**rep, "batches": 0}, "range", "batches"),
        ({**rep, "batches": [2]}, "type", "batches"),
        ({**rep, "batches": 9}, "shape", "batches"),  # more batches than rows
        ({**pu, "updates": 3}, "shape", "updates"),
        ({**pu, "updates": 0}, "range", "updates"),
        ({**pu, "updates": None}, "type", "updates"),
        ({**pu, "updates": 10**6}, "range", "updates"),
    ]
    rejects = m.Rejects("test", log_every_s=60)
    for obj, reason, name in cases:
        with pytest.raises(m.MessageError) as e:
            m.decode_any(msgpack.packb(obj))
        assert e.value.reason == reason and name in str(e.value), (obj, str(e.value))
        assert rejects.decode(m.decode_any, msgpack.packb(obj)) is None
    assert rejects.total == len(cases)


def test_encoders_refuse_batching_the_decoders_would_reject() -> None:
    with pytest.raises(m.MessageError, match="batches"):
        m.encode(m.SampleRequest(batch_size=32, batches=0))
    with pytest.raises(m.MessageError, match="batches"):
        m.encode(m.SampleRequest(batch_size=4096, batches=4))
    with pytest.raises(m.MessageError, match="updates"):
        m.encode(m.PriorityUpdate(np.arange(5), np.arange(5), np.ones(5, np.float32), updates=2))
    uneven = [make_sampled_batch(4), make_sampled_batch(5)]
    with pytest.raises(m.MessageError, match="differ in size"):
        m.encode(m.SampleReply("ok", 10, uneven))
    with pytest.raises(m.MessageError, match="status 'ok'"):
        m.encode(m.SampleReply("rate_limited", 10, [make_sampled_batch(4)]))


# ----------------------------------------------------------------------------- discounts, experience


def wire(msg: m.Message) -> dict:
    """A message as the map on the wire, to tamper with."""
    return msgpack.unpackb(m.encode(msg), raw=False)


def test_a_chunk_from_before_per_transition_discounts_reads_as_gamma_to_the_n() -> None:
    chunk = make_chunk(n=8)
    old = wire(chunk)
    del old["discount"]
    got = m.decode_transition_chunk(msgpack.packb(old), old_discount=0.9**3)
    expected = np.where(chunk.batch.done == 1, 0.0, 0.9**3).astype(np.float32)
    np.testing.assert_array_equal(got.batch.discount, expected)
    assert (got.batch.done == 1).any() and (got.batch.done == 0).any()
    # Without a discount to read it with it is refused: never a silent default.
    with pytest.raises(m.MessageError, match="'discount' is missing") as e:
        m.decode_transition_chunk(msgpack.packb(old))
    assert e.value.reason == "missing_field"
    # One that has them keeps its own.
    assert_same(m.decode_transition_chunk(m.encode(chunk), old_discount=0.5).batch, chunk.batch)


@pytest.mark.parametrize(
    "bad, reason",
    [(1.5, "range"), (-0.1, "range"), (float("nan"), "not_finite"), (float("inf"), "not_finite")],
)
def test_a_discount_outside_zero_one_or_nan_is_rejected(bad: float, reason: str) -> None:
    chunk = make_chunk(n=4)
    discount = np.array([0.9, bad, 0.9, 0.9], np.float32) * (1 - chunk.batch.done)
    discount[1] = bad
    obj = wire(chunk)
    obj["discount"] = m.pack_array(discount, "<f4")
    obj["done"] = m.pack_array(np.zeros(4, np.float32), "<f4")
    rejects = m.Rejects("test")
    assert rejects.decode(m.decode_any, msgpack.packb(obj), sender="sg/r/transitions/3") is None
    assert rejects[reason] == 1
    with pytest.raises(m.MessageError, match="discount"):
        m.decode_transition_chunk(msgpack.packb(obj))


def test_a_terminal_transition_with_a_discount_is_rejected() -> None:
    chunk = make_chunk(n=4)
    obj = wire(chunk)
    obj["done"] = m.pack_array(np.array([0, 1, 0, 0], np.float32), "<f4")
    obj["discount"] = m.pack_array(np.full(4, 0.9, np.float32), "<f4")
    with pytest.raises(m.MessageError, match="not 0 where 'done' is 1") as e:
        m.decode_transition_chunk(msgpack.packb(obj))
    assert e.value.reason == "range"


@pytest.mark.parametrize("bad", ["0123456789a", "0123456789abc", "0123456789AB", "xyz", 12, ""])
def test_a_fingerprint_of_the_wrong_length_or_digits_is_rejected(bad: object) -> None:
    rejects = m.Rejects("test")
    for msg in (make_chunk(), make_episode(), make_weights(), make_sample_reply()):
        obj = wire(msg) | {"fingerprint": bad}
        with pytest.raises(m.MessageError, match="'fingerprint'") as e:
            m.decode_any(msgpack.packb(obj))
        assert e.value.reason == "range"
        assert rejects.decode(m.decode_any, msgpack.packb(obj), sender="sg/r/x/1") is None
    beat = wire(m.Heartbeat("replay", "0", 1, 2.0)) | {"fingerprint": bad}
    assert rejects.decode(m.decode_heartbeat, msgpack.packb(beat), sender="sg/r/hb") is None
    assert rejects["range"] == 5
    with pytest.raises(m.MessageError, match="'fingerprint'"):
        m.encode(replace(make_chunk(), fingerprint="short"))  # a sender learns first


def test_messages_from_before_the_fingerprint_decode_without_one() -> None:
    for msg, decode in (
        (make_chunk(), m.decode_transition_chunk),
        (make_episode(), m.decode_episode),
        (make_weights(), m.decode_weights),
    ):
        obj = wire(replace(msg, fingerprint=FINGERPRINT))
        assert decode(msgpack.packb(obj)).fingerprint == FINGERPRINT
        del obj["fingerprint"]
        assert decode(msgpack.packb(obj)).fingerprint == ""


def test_a_heartbeat_from_an_unknown_role_is_rejected_and_logged_with_its_key(
    caplog: pytest.LogCaptureFixture,
) -> None:
    obj = wire(m.Heartbeat("replay", "0", 1, 2.0)) | {"service": "intruder"}
    rejects = m.Rejects("status")
    with caplog.at_level(logging.WARNING, logger="sguide.messages"):
        got = rejects.decode(m.decode_heartbeat, msgpack.packb(obj), sender="sg/r/heartbeat/x/0")
    assert got is None and rejects["range"] == 1
    assert "sg/r/heartbeat/x/0" in caplog.text and "intruder" in caplog.text
    with pytest.raises(m.MessageError, match="'service'"):
        m.encode(m.Heartbeat("intruder", "0", 1, 2.0))


def test_a_heartbeat_from_before_the_loop_age_reads_as_a_moving_loop() -> None:
    obj = wire(m.Heartbeat("actor", "2", 5, 3.0, loop_age_s=4.0, every_s=2.0, pid=9))
    for name in ("loop_age_s", "every_s", "pid"):
        del obj[name]
    got = m.decode_heartbeat(msgpack.packb(obj))
    assert (got.loop_age_s, got.every_s, got.pid) == (0.0, 1.0, 0)
    for field, bad in (("loop_age_s", -1.0), ("every_s", 0.0), ("loop_age_s", float("nan"))):
        with pytest.raises(m.MessageError, match=field):
            m.decode_heartbeat(msgpack.packb(obj | {field: bad}))


@pytest.mark.parametrize(
    "bad",
    [{"a": 1}, {"a": None}, "not a map", {"k" * 200: "v"}, {f"k{i}": "v" for i in range(600)}],
)
def test_experience_values_must_be_a_small_map_of_strings(bad: object) -> None:
    obj = wire(make_weights()) | {"experience": bad}
    with pytest.raises(m.MessageError, match="'experience'"):
        m.decode_weights(msgpack.packb(obj))
