"""Every message on the bus: its schema, its msgpack codec and its validation.

A message is a msgpack map ``{"v": SCHEMA_VERSION, "kind": KIND, ...fields}``. Arrays are
maps ``{"dtype": "<f4", "shape": [N, D], "data": <raw little-endian bytes>}`` with the dtype
from a whitelist; weights are safetensors bytes. Nothing is unpickled or eval'd.

Decoding validates everything before the caller sees it: field types, dtypes, shapes (N
transitions in every array, one obs dim, action dim 2), finiteness of floats, value ranges
(controller indices, done flags) and size limits. Any problem raises ``MessageError`` whose
``reason`` is a short code (``garbage``, ``too_large``, ``schema_version``, ``kind``,
``missing_field``, ``type``, ``dtype``, ``shape``, ``not_finite``, ``range``, ``limit``,
``weights``) and whose message names the field (the framing, array encoding and field
validators live in common/transport/codec.py). Services drop, count and log such
messages with ``Rejects`` (common/transport/rejects.py); a bad message is never fatal. Decoded arrays are fresh,
writable copies, except those of ``decode_transition_chunk``: read-only views of the
payload (the hot ingest path; the replay copies them into its table; ``decode_any``
still copies). Unknown extra fields are ignored (forward compatibility within a version).
Batching on the replay's keys stays within schema version 1: a SampleRequest may ask for
``batches`` batches and a SampleReply carries ``batches`` equal batches concatenated in its
arrays; a PriorityUpdate holds the priorities of ``updates`` learner updates, concatenated.
A message without the field is from before it and holds one (it decodes as 1).
Transition chunks and switch episodes carry their ``source`` (one of ``SOURCES``: a sim
actor's or a real robot's experience); one without it is from before the field was added
(all sim: chunk logs and outboxes on disk keep such messages) and decodes as ``"sim"``.
Transitions carry their own ``discount`` (gamma^m for the m rewards summed, 0 where the
episode ended; in [0, 1]); a chunk without it is from before the field and decodes with
the reader's gamma^n (`decode_transition_chunk`'s ``old_discount``). Chunks, episodes,
sample replies, weights, stats and heartbeats carry the sender's experience
``fingerprint`` (common/experience.py: FINGERPRINT_LEN hex digits; absent: from before the
field); weights and some stats also its ``experience`` values, so a receiver that refuses
another fingerprint can name the fields. Heartbeats come from a known role (``SERVICES``)
and say how long the sender's main loop has not moved (``loop_age_s``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sguide.common.experience import fingerprint_problem

# The wire layer; names re-exported here are part of this module's public API.
from sguide.common.transport.codec import (  # noqa: F401
    DEFAULT_LIMITS,
    DTYPES,
    SCHEMA_VERSION,
    Limits,
    MessageError,
    array_field,
    bool_field,
    check_flags,
    check_indices_below,
    check_non_negative,
    check_parts,
    check_rows,
    check_weights,
    chunk_field,
    counts_field,
    expect_kind,
    float_field,
    get_field,
    int_field,
    pack,
    pack_array,
    parts_field,
    text_field,
    text_map_field,
    unpack,
    weights_from_bytes,
    weights_to_bytes,
)
from sguide.common.transport.rejects import Rejects  # noqa: F401
from sguide.common.types import (
    SampledBatch,
    SwitchEpisode,
    TransitionBatch,
    discount_before_the_field,
)

EVENTS = ("reach", "crash", "timeout")
SOURCES = ("sim", "robot")  # where an actor's experience came from
SERVICES = ("replay", "learner", "evaluator", "actor")  # the roles that send heartbeats
# not_ready: the table is below replay.min_size; rate_limited: the learner is ahead of the
# data by the limiter's error buffer. Both mean "ask again shortly".
SAMPLE_STATUSES = ("ok", "not_ready", "rate_limited")
MAX_SAMPLE_BATCHES = 64  # batches one SampleRequest may ask for (one SampleReply carries)
N_CONTROLLERS = 3


def ros_rejected_stat(topic: str) -> str:
    """The robot actor's stats value (services/robot/source.py): the messages on ROS 2
    `topic` (keys.ROS_*) it dropped: not decodable, of a wrong type, or refused by its
    checks (services/robot/inputs.py `refusal`). ``dropped`` is their sum. A slash of the
    topic becomes ``_`` (stats names are flat: ``ros_rejected.camera_depth_image_raw``)."""
    return "ros_rejected." + topic.replace("/", "_")


# ----------------------------------------------------------------------------- messages


@dataclass
class TransitionChunk:
    actor: int
    seq: int  # chunk sequence number of this actor (0, 1, 2, ...)
    first: int  # sequence number of the chunk's first transition
    version: int  # weights version the actor acted with
    batch: TransitionBatch
    priorities: np.ndarray | None = None  # [N] float32 >= 0, the actor's estimate
    incarnation: int = 0  # random per actor process: a new one means the actor restarted
    source: str = "sim"  # one of SOURCES
    fingerprint: str = ""  # the sender's experience (common/experience.py); "": from before it


@dataclass
class EpisodeMessage:
    actor: int
    seq: int  # episode sequence number of this actor
    version: int
    episode: SwitchEpisode
    source: str = "sim"  # one of SOURCES
    fingerprint: str = ""  # the sender's experience; "": from before the field


@dataclass
class PriorityUpdate:
    indices: np.ndarray  # [B] int64
    keys: np.ndarray  # [B] int64
    priorities: np.ndarray  # [B] float32 >= 0
    step: int = 0  # learner update count (of the newest update it holds)
    # Learner updates whose priorities it holds, concatenated: B/updates entries each.
    updates: int = 1


@dataclass
class SampleRequest:
    batch_size: int
    step: int = 0  # learner update count (the replay anneals beta by it)
    batches: int = 1  # batches of batch_size wanted, 1..MAX_SAMPLE_BATCHES


@dataclass
class SampleReply:
    status: str  # "ok" | "not_ready" | "rate_limited"
    table_size: int
    # 1..MAX_SAMPLE_BATCHES batches of the request's batch_size iff status == "ok", else none
    batches: list[SampledBatch] = field(default_factory=list)
    fingerprint: str = ""  # the replay's experience; "": from before the field


@dataclass
class WeightsMessage:
    version: int
    step: int
    time: float  # sender wall clock (time.time()), for latency / lag
    weights: dict[str, np.ndarray]
    # Counts the learner's starts: weights of a newer generation replace any of an older
    # one whatever their versions (a restarted learner resumes from an earlier step).
    generation: int = 0
    fingerprint: str = ""  # the learner's experience; "": from before the field
    # The learner's experience values (common/experience.py, name -> JSON text), so that an
    # actor refusing them can say which fields differ; {}: not sent.
    experience: dict[str, str] = field(default_factory=dict)


@dataclass
class StatsMessage:
    service: str
    id: str
    time: float
    values: dict[str, float]
    fingerprint: str = ""  # the service's experience; "": none (or from before the field)
    # The service's experience values (name -> JSON text), announced in its first stats and
    # every few after (service_common.Presence); {} in the others.
    experience: dict[str, str] = field(default_factory=dict)


@dataclass
class Heartbeat:
    """A service's sign of life, sent from a thread of its own (service_common.Presence):
    it keeps coming while the service's main loop is stuck, and says for how long."""

    service: str  # one of SERVICES
    id: str
    seq: int
    time: float
    loop_age_s: float = 0.0  # seconds since the service's main loop last moved
    every_s: float = 1.0  # seconds between heartbeats: silent for 3 of them is gone
    pid: int = 0  # the sender's process id (`sguide up` matches it to supervisord's)
    fingerprint: str = ""  # the service's experience; "": none (or from before the field)
    # Its main loop runs; False while it starts (waits for its peers, loads its parts) or
    # closes (final checkpoints): then a still loop is not a stuck one.
    running: bool = True


@dataclass
class LimiterMessage:
    """The replay's sample-to-insert limiter, for the actors to pace their inserts by.

    Counts are in transitions (inserted) and learner updates (sampled). ``allowance`` is
    the number of transitions that may still be inserted before the data is more than
    ``error_buffer`` updates ahead of the learner:
    ``min_size + (sampled + error_buffer) / samples_per_insert - inserted`` (negative once
    overshot). ``actors`` is how many actors share it (live ones, at least 1). ``counted``:
    per actor id, the transitions of its current run (``first + len`` of its newest chunk)
    the replay has counted, so an actor knows what of its own is still on the way."""

    seq: int  # message count of this replay process
    time: float  # sender wall clock
    inserted: int
    sampled: float
    samples_per_insert: float
    error_buffer: float
    min_size: int
    actors: int
    allowance: float
    counted: dict[str, int]
    epoch: int = 0  # random per replay process: a new one means the replay restarted
    # Per "<actor>-<incarnation>": chunks below this seq are durable in the replay (logged
    # or checkpointed); the actor may forget them. The rest it sends again if they get lost.
    durable: dict[str, int] = field(default_factory=dict)


@dataclass
class EvalMessage:
    """One DDPG-alone evaluation (no noise, switch off, fixed seeded goals) by the evaluator:
    the rates of `sguide eval`'s JSON line, of the weights of learner step `learner_step`,
    at `env_step` env steps of the run; `best_success` is the best success rate so far."""

    env_step: int
    learner_step: int
    success_rate: float
    crash_rate: float
    timeout_rate: float
    mean_return: float
    episodes: int
    best_success: float
    time: float  # sender wall clock


Message = (
    TransitionChunk
    | EpisodeMessage
    | PriorityUpdate
    | SampleRequest
    | SampleReply
    | WeightsMessage
    | StatsMessage
    | Heartbeat
    | LimiterMessage
    | EvalMessage
)

# ----------------------------------------------------------------------------- transitions

_TRANSITION_FIELDS = (
    ("obs", "<f4", 2),
    ("action", "<f4", 2),
    ("reward", "<f4", 1),
    ("next_obs", "<f4", 2),
    ("done", "<f4", 1),
    ("discount", "<f4", 1),
    ("controller", "|i1", 1),
)


def _pack_transitions(b: TransitionBatch) -> dict[str, Any]:
    return {name: pack_array(getattr(b, name), dt) for name, dt, _ in _TRANSITION_FIELDS}


def _unpack_transitions(
    obj: dict,
    limits: Limits,
    obs_dim: int | None,
    copy: bool = True,
    old_discount: float | None = None,
) -> TransitionBatch:
    """The transitions of a message, validated. A message without ``discount`` is from
    before transitions carried their own: `old_discount` (the reader's gamma^n) is what it
    meant (`types.discount_before_the_field`); without one it is refused."""
    a = {
        name: array_field(obj, name, dt, nd, limits, copy)
        for name, dt, nd in _TRANSITION_FIELDS
        if name != "discount" or name in obj or old_discount is None
    }
    if "discount" not in a:
        a["discount"] = discount_before_the_field(a["done"], old_discount)
    n = a["obs"].shape[0]
    if n < 1:
        raise MessageError("shape", "a batch of transitions must not be empty")
    for name in a:
        check_rows(name, a[name], n)
    d = a["obs"].shape[1]
    if a["next_obs"].shape[1] != d:
        raise MessageError("shape", f"next_obs dim {a['next_obs'].shape[1]} != obs dim {d}")
    if obs_dim is not None and d != obs_dim:
        raise MessageError("shape", f"obs dim {d}, expected {obs_dim}")
    if a["action"].shape[1] != 2:
        raise MessageError("shape", f"action dim {a['action'].shape[1]}, expected 2")
    check_flags("done", a["done"])
    check_discounts(a["discount"], a["done"])
    check_indices_below("controller", a["controller"], N_CONTROLLERS)
    return TransitionBatch(**a)


def check_discounts(discount: np.ndarray, done: np.ndarray) -> None:
    """Each transition's discount is in [0, 1] (finite: checked with the array), and 0 where
    the episode ended (`done`): nothing is bootstrapped past a terminal state."""
    if discount.size and not (discount.min() >= 0.0 and discount.max() <= 1.0):
        raise MessageError("range", "array 'discount' holds values outside [0, 1]")
    if np.count_nonzero(discount[done == 1]):
        raise MessageError("range", "array 'discount' is not 0 where 'done' is 1")


def _fingerprint(text: str) -> dict[str, str]:
    """The message field of a sender's fingerprint ("": none, the field is left out)."""
    if not text:
        return {}
    problem = fingerprint_problem(text)
    if problem:
        raise MessageError("range", f"field 'fingerprint' {problem}")
    return {"fingerprint": text}


def _fingerprint_field(obj: dict) -> str:
    """The message's fingerprint; absent: a message from before the field ("")."""
    if "fingerprint" not in obj:
        return ""
    problem = fingerprint_problem(obj["fingerprint"])
    if problem:
        raise MessageError("range", f"field 'fingerprint' {problem}")
    return obj["fingerprint"]


def _experience(values: dict[str, str], limits: Limits) -> dict[str, Any]:
    """The message field of a sender's experience values ({}: left out)."""
    if not values:
        return {}
    return {"experience": text_map_field(dict(values), "experience", limits)}


def _experience_field(obj: dict, limits: Limits) -> dict[str, str]:
    """The message's experience values (field name -> JSON text); absent: {}."""
    return text_map_field(obj.get("experience", {}), "experience", limits)


def encode_transition_chunk(m: TransitionChunk, limits: Limits = DEFAULT_LIMITS) -> bytes:
    fields = {
        "actor": int(m.actor),
        "seq": int(m.seq),
        "first": int(m.first),
        "version": int(m.version),
        "incarnation": int(m.incarnation),
        "source": _checked_source(m.source),
        **_fingerprint(m.fingerprint),
        **_pack_transitions(m.batch),
    }
    if m.priorities is not None:
        fields["priorities"] = pack_array(m.priorities, "<f4")
    return pack("transitions", fields, limits)


def _transition_chunk(
    obj: dict,
    limits: Limits,
    obs_dim: int | None = None,
    copy: bool = True,
    old_discount: float | None = None,
) -> TransitionChunk:
    batch = _unpack_transitions(obj, limits, obs_dim, copy, old_discount)
    prio = None
    if obj.get("priorities") is not None:
        prio = array_field(obj, "priorities", "<f4", 1, limits, copy)
        check_rows("priorities", prio, batch.size)
        check_non_negative("priorities", prio)
    return TransitionChunk(
        actor=int_field(obj, "actor"),
        seq=int_field(obj, "seq"),
        first=int_field(obj, "first"),
        version=int_field(obj, "version"),
        batch=batch,
        priorities=prio,
        incarnation=int_field(obj, "incarnation"),
        source=_source_field(obj, limits),
        fingerprint=_fingerprint_field(obj),
    )


def _checked_source(source: str) -> str:
    if source not in SOURCES:
        raise MessageError("range", f"field 'source' = {source!r} is not one of {SOURCES}")
    return source


def _source_field(obj: dict, limits: Limits) -> str:
    """The message's source; absent: a message from before the field, a sim actor's."""
    if "source" not in obj:
        return "sim"
    return text_field(obj, "source", limits, SOURCES)


def decode_transition_chunk(
    payload: bytes,
    obs_dim: int | None = None,
    limits: Limits = DEFAULT_LIMITS,
    old_discount: float | None = None,
) -> TransitionChunk:
    """Decode and validate a chunk. Its arrays are READ-ONLY views of the payload's bytes
    (no copy: the replay copies them into its table anyway); ``.copy()`` one to modify it.
    A chunk from before per-transition discounts (chunk logs, outboxes) decodes with
    `old_discount` (the reader's ddpg.bootstrap_gamma, 0 where terminal); without one it is
    refused (``missing_field``)."""
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "transitions")
    return _transition_chunk(obj, limits, obs_dim, copy=False, old_discount=old_discount)


# ----------------------------------------------------------------------------- episodes


def encode_episode(m: EpisodeMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    e = m.episode
    return pack(
        "episode",
        {
            "actor": int(m.actor),
            "seq": int(m.seq),
            "version": int(m.version),
            "obs": pack_array(e.obs, "<f4"),
            "decision": pack_array(e.decision, "|i1"),
            "ret": pack_array(e.ret, "<f4"),
            "episode_return": float(e.episode_return),
            "event": str(e.event),
            "source": _checked_source(m.source),
            **_fingerprint(m.fingerprint),
        },
        limits,
    )


def _episode(obj: dict, limits: Limits, obs_dim: int | None = None) -> EpisodeMessage:
    obs = array_field(obj, "obs", "<f4", 2, limits)
    decision = array_field(obj, "decision", "|i1", 1, limits)
    ret = array_field(obj, "ret", "<f4", 1, limits)
    t = obs.shape[0]
    if t < 1:
        raise MessageError("shape", "an episode must hold at least one decision")
    check_rows("decision", decision, t)
    check_rows("ret", ret, t)
    if obs_dim is not None and obs.shape[1] != obs_dim:
        raise MessageError("shape", f"obs dim {obs.shape[1]}, expected {obs_dim}")
    check_indices_below("decision", decision, N_CONTROLLERS)
    episode = SwitchEpisode(
        obs=obs,
        decision=decision,
        ret=ret,
        episode_return=float_field(obj, "episode_return"),
        event=text_field(obj, "event", limits, EVENTS),
    )
    return EpisodeMessage(
        actor=int_field(obj, "actor"),
        seq=int_field(obj, "seq"),
        version=int_field(obj, "version"),
        episode=episode,
        source=_source_field(obj, limits),
        fingerprint=_fingerprint_field(obj),
    )


def decode_episode(
    payload: bytes, obs_dim: int | None = None, limits: Limits = DEFAULT_LIMITS
) -> EpisodeMessage:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "episode")
    return _episode(obj, limits, obs_dim)


# ----------------------------------------------------------------------------- replay


def encode_priority_update(m: PriorityUpdate, limits: Limits = DEFAULT_LIMITS) -> bytes:
    check_parts("updates", m.updates, len(m.indices), limits.max_n)
    return pack(
        "priorities",
        {
            "indices": pack_array(m.indices, "<i8"),
            "keys": pack_array(m.keys, "<i8"),
            "priorities": pack_array(m.priorities, "<f4"),
            "step": int(m.step),
            "updates": int(m.updates),
        },
        limits,
    )


def _priority_update(obj: dict, limits: Limits) -> PriorityUpdate:
    idx = array_field(obj, "indices", "<i8", 1, limits)
    keys = array_field(obj, "keys", "<i8", 1, limits)
    prio = array_field(obj, "priorities", "<f4", 1, limits)
    check_rows("keys", keys, idx.shape[0])
    check_rows("priorities", prio, idx.shape[0])
    for name, arr in (("indices", idx), ("keys", keys), ("priorities", prio)):
        check_non_negative(name, arr)
    updates = parts_field(obj, "updates", limits.max_n)
    check_parts("updates", updates, idx.shape[0], limits.max_n)
    return PriorityUpdate(
        indices=idx, keys=keys, priorities=prio, step=int_field(obj, "step"), updates=updates
    )


def split_priority_update(u: PriorityUpdate) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(indices, keys, priorities) of each learner update `u` holds, oldest first."""
    return list(
        zip(
            np.split(u.indices, u.updates),
            np.split(u.keys, u.updates),
            np.split(u.priorities, u.updates),
            strict=True,
        )
    )


PRIORITY_ROW_BYTES = 20  # a PriorityUpdate's bytes per entry: index, key (i8), priority (f4)


def sample_row_bytes(obs_dim: int) -> int:
    """A SampleReply's bytes per transition: obs, next_obs, action, reward, done (f4),
    controller (i1), index, key (i8), weight (f4)."""
    return 4 * (2 * obs_dim + 2 + 1 + 1) + 1 + 8 + 8 + 4


def parts_that_fit(
    wanted: int, part_rows: int, row_bytes: int, limits: Limits = DEFAULT_LIMITS
) -> int:
    """`wanted` parts (batches, updates) of `part_rows` rows of `row_bytes` each in one
    message, fewer where it would exceed the limits (max_n rows; half of max_bytes, room
    for the framing), at least 1 (one part is what a sender of one would send)."""
    rows = min(limits.max_n, limits.max_bytes // 2 // row_bytes)
    return max(1, min(wanted, rows // part_rows))


def decode_priority_update(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> PriorityUpdate:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "priorities")
    return _priority_update(obj, limits)


def encode_sample_request(m: SampleRequest, limits: Limits = DEFAULT_LIMITS) -> bytes:
    if not 1 <= m.batch_size <= limits.max_n:
        raise MessageError("range", f"batch_size {m.batch_size} outside [1, {limits.max_n}]")
    _check_sample_batches(m.batches, m.batch_size, limits)
    return pack(
        "sample_request",
        {"batch_size": int(m.batch_size), "step": int(m.step), "batches": int(m.batches)},
        limits,
    )


def _check_sample_batches(batches: int, batch_size: int, limits: Limits) -> None:
    """1..MAX_SAMPLE_BATCHES batches (what a sender may ask for), see `_check_reply_room`."""
    if isinstance(batches, bool) or not isinstance(batches, int):
        raise MessageError("type", f"field 'batches' must be an integer, got {batches!r}")
    if not 1 <= batches <= MAX_SAMPLE_BATCHES:
        raise MessageError(
            "range", f"field 'batches' = {batches} is outside [1, {MAX_SAMPLE_BATCHES}]"
        )
    _check_reply_room(batches, batch_size, limits)


def _check_reply_room(batches: int, batch_size: int, limits: Limits) -> None:
    """The transitions asked for must fit one reply's arrays."""
    if batches * batch_size > limits.max_n:
        raise MessageError(
            "limit",
            f"{batches} batches of {batch_size} are more than the {limits.max_n} transitions "
            "a reply holds",
        )


def _sample_request(obj: dict, limits: Limits) -> SampleRequest:
    batch_size = int_field(obj, "batch_size", 1, limits.max_n)
    batches = parts_field(obj, "batches", MAX_SAMPLE_BATCHES)  # type and range checked
    _check_reply_room(batches, batch_size, limits)
    return SampleRequest(batch_size=batch_size, step=int_field(obj, "step"), batches=batches)


def decode_sample_request(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> SampleRequest:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "sample_request")
    return _sample_request(obj, limits)


def encode_sample_reply(m: SampleReply, limits: Limits = DEFAULT_LIMITS) -> bytes:
    if m.status not in SAMPLE_STATUSES:
        raise MessageError("range", f"status {m.status!r} not one of {SAMPLE_STATUSES}")
    if bool(m.batches) != (m.status == "ok"):
        raise MessageError("range", "batches go with status 'ok' only, and it needs one")
    fields: dict[str, Any] = {
        "status": m.status,
        "table_size": int(m.table_size),
        **_fingerprint(m.fingerprint),
    }
    if m.batches:
        sizes = {b.transitions.size for b in m.batches}
        if len(sizes) != 1:
            raise MessageError("shape", f"the batches of a reply differ in size: {sorted(sizes)}")
        check_parts("batches", len(m.batches), sizes.pop() * len(m.batches), MAX_SAMPLE_BATCHES)
        # One set of arrays for all the batches: one decode per field, not per batch.
        fields.update(
            _pack_transitions(TransitionBatch.concat([b.transitions for b in m.batches])),
            indices=pack_array(np.concatenate([b.indices for b in m.batches]), "<i8"),
            keys=pack_array(np.concatenate([b.keys for b in m.batches]), "<i8"),
            weights=pack_array(np.concatenate([b.weights for b in m.batches]), "<f4"),
            batches=len(m.batches),
        )
    return pack("sample_reply", fields, limits)


def _sample_reply(obj: dict, limits: Limits, obs_dim: int | None = None) -> SampleReply:
    status = text_field(obj, "status", limits, SAMPLE_STATUSES)
    size = int_field(obj, "table_size")
    fingerprint = _fingerprint_field(obj)
    if status != "ok":
        return SampleReply(status=status, table_size=size, fingerprint=fingerprint)
    t = _unpack_transitions(obj, limits, obs_dim)
    idx = array_field(obj, "indices", "<i8", 1, limits)
    keys = array_field(obj, "keys", "<i8", 1, limits)
    w = array_field(obj, "weights", "<f4", 1, limits)
    for name, arr in (("indices", idx), ("keys", keys), ("weights", w)):
        check_rows(name, arr, t.size)
        check_non_negative(name, arr)
    n = parts_field(obj, "batches", MAX_SAMPLE_BATCHES)
    check_parts("batches", n, t.size, MAX_SAMPLE_BATCHES)
    parts = zip(
        zip(*(np.split(a, n) for a in t), strict=True),
        np.split(idx, n),
        np.split(keys, n),
        np.split(w, n),
        strict=True,
    )
    batches = [SampledBatch(TransitionBatch(*tb), i, k, wb) for tb, i, k, wb in parts]
    return SampleReply(status, size, batches, fingerprint)


def decode_sample_reply(
    payload: bytes, obs_dim: int | None = None, limits: Limits = DEFAULT_LIMITS
) -> SampleReply:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "sample_reply")
    return _sample_reply(obj, limits, obs_dim)


# ----------------------------------------------------------------------------- weights


def encode_weights(m: WeightsMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    return pack(
        "weights",
        {
            "version": int(m.version),
            "step": int(m.step),
            "time": float(m.time),
            "generation": int(m.generation),
            "tensors": weights_to_bytes(m.weights),
            **_fingerprint(m.fingerprint),
            **_experience(m.experience, limits),
        },
        limits,
    )


def _weights(obj: dict, limits: Limits) -> WeightsMessage:
    data = get_field(obj, "tensors")
    if not isinstance(data, bytes):
        raise MessageError("type", "field 'tensors' must be bytes")
    return WeightsMessage(
        version=int_field(obj, "version"),
        step=int_field(obj, "step"),
        time=float_field(obj, "time"),
        weights=weights_from_bytes(data, limits),
        generation=int_field(obj, "generation"),
        fingerprint=_fingerprint_field(obj),
        experience=_experience_field(obj, limits),
    )


def decode_weights(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> WeightsMessage:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "weights")
    return _weights(obj, limits)


# ----------------------------------------------------------------------------- stats, heartbeat


def encode_stats(m: StatsMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    values = {str(k): float(v) for k, v in m.values.items()}
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise MessageError("not_finite", f"stats values {bad} are not finite")
    return pack(
        "stats",
        {
            "service": m.service,
            "id": str(m.id),
            "time": float(m.time),
            "values": values,
            **_fingerprint(m.fingerprint),
            **_experience(m.experience, limits),
        },
        limits,
    )


def _stats(obj: dict, limits: Limits) -> StatsMessage:
    values = get_field(obj, "values")
    if not isinstance(values, dict):
        raise MessageError("type", "field 'values' must be a map")
    if len(values) > limits.max_entries:
        raise MessageError("limit", f"{len(values)} stats values, more than {limits.max_entries}")
    clean = {}
    for k in values:
        if not isinstance(k, str) or len(k) > limits.max_text:
            raise MessageError("type", f"stats key {k!r} must be a short string")
        clean[k] = float_field(values, k)
    return StatsMessage(
        service=chunk_field(obj, "service", limits),
        id=chunk_field(obj, "id", limits),
        time=float_field(obj, "time"),
        values=clean,
        fingerprint=_fingerprint_field(obj),
        experience=_experience_field(obj, limits),
    )


def decode_stats(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> StatsMessage:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "stats")
    return _stats(obj, limits)


def encode_heartbeat(m: Heartbeat, limits: Limits = DEFAULT_LIMITS) -> bytes:
    _check_heartbeat(m)
    return pack(
        "heartbeat",
        {
            "service": m.service,
            "id": str(m.id),
            "seq": int(m.seq),
            "time": float(m.time),
            "loop_age_s": float(m.loop_age_s),
            "every_s": float(m.every_s),
            "pid": int(m.pid),
            "running": bool(m.running),
            **_fingerprint(m.fingerprint),
        },
        limits,
    )


def _check_heartbeat(m: Heartbeat) -> None:
    if m.service not in SERVICES:
        raise MessageError("range", f"field 'service' = {m.service!r} is not one of {SERVICES}")
    for name in ("time", "loop_age_s", "every_s"):
        if not math.isfinite(getattr(m, name)):
            raise MessageError("not_finite", f"field {name!r} = {getattr(m, name)} is not finite")
    if m.loop_age_s < 0:
        raise MessageError("range", f"field 'loop_age_s' = {m.loop_age_s} must be >= 0")
    if m.every_s <= 0:
        raise MessageError("range", f"field 'every_s' = {m.every_s} must be > 0")


def _heartbeat(obj: dict, limits: Limits) -> Heartbeat:
    # A heartbeat from before loop_age_s was sent from the loop itself: the loop had just moved.
    msg = Heartbeat(
        service=text_field(obj, "service", limits, SERVICES),
        id=chunk_field(obj, "id", limits),
        seq=int_field(obj, "seq"),
        time=float_field(obj, "time"),
        loop_age_s=float_field(obj, "loop_age_s") if "loop_age_s" in obj else 0.0,
        every_s=float_field(obj, "every_s") if "every_s" in obj else 1.0,
        pid=int_field(obj, "pid") if "pid" in obj else 0,
        fingerprint=_fingerprint_field(obj),
        running=bool_field(obj, "running") if "running" in obj else True,
    )
    _check_heartbeat(msg)
    return msg


def decode_heartbeat(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Heartbeat:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "heartbeat")
    return _heartbeat(obj, limits)


# ----------------------------------------------------------------------------- limiter

MAX_ACTORS = 1_000_000


def encode_limiter(m: LimiterMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    _check_limiter(m)
    return pack(
        "limiter",
        {
            "seq": int(m.seq),
            "time": float(m.time),
            "inserted": int(m.inserted),
            "sampled": float(m.sampled),
            "samples_per_insert": float(m.samples_per_insert),
            "error_buffer": float(m.error_buffer),
            "min_size": int(m.min_size),
            "actors": int(m.actors),
            "allowance": float(m.allowance),
            "counted": {str(k): int(v) for k, v in m.counted.items()},
            "epoch": int(m.epoch),
            "durable": {str(k): int(v) for k, v in m.durable.items()},
        },
        limits,
    )


def _check_limiter(m: LimiterMessage) -> None:
    for name in ("sampled", "samples_per_insert", "error_buffer", "allowance", "time"):
        if not math.isfinite(getattr(m, name)):
            raise MessageError("not_finite", f"field {name!r} = {getattr(m, name)} is not finite")
    if m.samples_per_insert <= 0:
        raise MessageError(
            "range", f"field 'samples_per_insert' = {m.samples_per_insert} must be > 0"
        )
    for name in ("sampled", "error_buffer"):
        if getattr(m, name) < 0:
            raise MessageError("range", f"field {name!r} = {getattr(m, name)} must be >= 0")
    if not 1 <= m.actors <= MAX_ACTORS:
        raise MessageError("range", f"field 'actors' = {m.actors} is outside [1, {MAX_ACTORS}]")
    for name in ("counted", "durable"):
        if any(v < 0 for v in getattr(m, name).values()):
            raise MessageError("range", f"field {name!r} holds a negative count")


def _limiter(obj: dict, limits: Limits) -> LimiterMessage:
    msg = LimiterMessage(
        seq=int_field(obj, "seq"),
        time=float_field(obj, "time"),
        inserted=int_field(obj, "inserted"),
        sampled=float_field(obj, "sampled"),
        samples_per_insert=float_field(obj, "samples_per_insert"),
        error_buffer=float_field(obj, "error_buffer"),
        min_size=int_field(obj, "min_size"),
        actors=int_field(obj, "actors", 1, MAX_ACTORS),
        allowance=float_field(obj, "allowance"),
        counted=counts_field(obj, "counted", limits),
        epoch=int_field(obj, "epoch"),
        durable=counts_field(obj, "durable", limits),
    )
    _check_limiter(msg)
    return msg


def decode_limiter(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> LimiterMessage:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "limiter")
    return _limiter(obj, limits)


# ----------------------------------------------------------------------------- evaluation

EVAL_RATES = ("success_rate", "crash_rate", "timeout_rate", "best_success")


def encode_eval(m: EvalMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    _check_eval(m)
    return pack(
        "eval",
        {
            "env_step": int(m.env_step),
            "learner_step": int(m.learner_step),
            "success_rate": float(m.success_rate),
            "crash_rate": float(m.crash_rate),
            "timeout_rate": float(m.timeout_rate),
            "mean_return": float(m.mean_return),
            "episodes": int(m.episodes),
            "best_success": float(m.best_success),
            "time": float(m.time),
        },
        limits,
    )


def _check_eval(m: EvalMessage) -> None:
    for name in (*EVAL_RATES, "mean_return", "time"):
        if not math.isfinite(getattr(m, name)):
            raise MessageError("not_finite", f"field {name!r} = {getattr(m, name)} is not finite")
    for name in EVAL_RATES:
        if not 0.0 <= getattr(m, name) <= 1.0:
            raise MessageError("range", f"field {name!r} = {getattr(m, name)} is outside [0, 1]")
    if m.episodes < 1:
        raise MessageError("range", f"field 'episodes' = {m.episodes} must be >= 1")
    for name in ("env_step", "learner_step"):
        if getattr(m, name) < 0:
            raise MessageError("range", f"field {name!r} = {getattr(m, name)} must be >= 0")


def _eval(obj: dict, limits: Limits) -> EvalMessage:
    msg = EvalMessage(
        env_step=int_field(obj, "env_step"),
        learner_step=int_field(obj, "learner_step"),
        success_rate=float_field(obj, "success_rate"),
        crash_rate=float_field(obj, "crash_rate"),
        timeout_rate=float_field(obj, "timeout_rate"),
        mean_return=float_field(obj, "mean_return"),
        episodes=int_field(obj, "episodes", 1),
        best_success=float_field(obj, "best_success"),
        time=float_field(obj, "time"),
    )
    _check_eval(msg)
    return msg


def decode_eval(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> EvalMessage:
    obj = unpack(payload, limits, _DECODERS)
    expect_kind(obj, "eval")
    return _eval(obj, limits)


# ----------------------------------------------------------------------------- any

_DECODERS: dict[str, Callable[[dict, Limits], Any]] = {
    "transitions": _transition_chunk,
    "episode": _episode,
    "priorities": _priority_update,
    "sample_request": _sample_request,
    "sample_reply": _sample_reply,
    "weights": _weights,
    "stats": _stats,
    "heartbeat": _heartbeat,
    "limiter": _limiter,
    "eval": _eval,
}
_ENCODERS: dict[type, Callable[..., bytes]] = {
    TransitionChunk: encode_transition_chunk,
    EpisodeMessage: encode_episode,
    PriorityUpdate: encode_priority_update,
    SampleRequest: encode_sample_request,
    SampleReply: encode_sample_reply,
    WeightsMessage: encode_weights,
    StatsMessage: encode_stats,
    Heartbeat: encode_heartbeat,
    LimiterMessage: encode_limiter,
    EvalMessage: encode_eval,
}
KINDS = tuple(_DECODERS)


def encode(m: Message, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """Encode any message by its type."""
    try:
        fn = _ENCODERS[type(m)]
    except KeyError:
        raise MessageError("kind", f"cannot encode a {type(m).__name__}") from None
    return fn(m, limits)


def decode_any(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Message:
    """Decode and validate a message of any kind."""
    obj = unpack(payload, limits, _DECODERS)
    return _DECODERS[obj["kind"]](obj, limits)
