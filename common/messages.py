"""Every message on the bus: its schema, its msgpack codec and its validation.

A message is a msgpack map ``{"v": SCHEMA_VERSION, "kind": KIND, ...fields}``. Arrays are
maps ``{"dtype": "<f4", "shape": [N, D], "data": <raw little-endian bytes>}`` with the dtype
from a whitelist; weights are safetensors bytes. Nothing is unpickled or eval'd.

Decoding validates everything before the caller sees it: field types, dtypes, shapes (N
transitions in every array, one obs dim, action dim 2), finiteness of floats, value ranges
(controller indices, done flags) and size limits. Any problem raises ``MessageError`` whose
``reason`` is a short code (``garbage``, ``too_large``, ``schema_version``, ``kind``,
``missing_field``, ``type``, ``dtype``, ``shape``, ``not_finite``, ``range``, ``limit``,
``weights``) and whose message names the field. Services drop, count and log such
messages with ``Rejects``; a bad message is never fatal. Decoded arrays are fresh,
writable copies. Unknown extra fields are ignored (forward compatibility within a version).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np
import safetensors.numpy

from common.keys import KeyExprError, check_chunk
from common.types import SampledBatch, SwitchEpisode, TransitionBatch

SCHEMA_VERSION = 1
DTYPES = frozenset({"<f4", "<f8", "<i4", "<i8", "|i1", "|u1"})
EVENTS = ("reach", "crash", "timeout")
# not_ready: the table is below replay.min_size; rate_limited: the learner is ahead of the
# data by the limiter's error buffer. Both mean "ask again shortly".
SAMPLE_STATUSES = ("ok", "not_ready", "rate_limited")
N_CONTROLLERS = 3
_NP_DTYPES = {name: np.dtype(name) for name in DTYPES}
_I64_MAX = 2**63 - 1


class MessageError(ValueError):
    """A message that failed validation; ``reason`` is a short code for counting."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Limits:
    """Upper bounds checked on receipt (and on encode, so a sender learns first)."""

    max_bytes: int = 32 * 1024 * 1024  # a 50-transition depth chunk is ~6 MB
    max_n: int = 8192  # transitions per chunk / batch, decisions per episode
    max_dim: int = 65536  # observation dimension (depth 3x60x80+4 = 14404)
    max_entries: int = 512  # stats values, weight tensors
    max_text: int = 128  # strings: names, services, stat keys


DEFAULT_LIMITS = Limits()


# ----------------------------------------------------------------------------- messages


@dataclass
class TransitionChunk:
    actor: int
    seq: int  # chunk sequence number of this actor (0, 1, 2, ...)
    first: int  # sequence number of the chunk's first transition
    version: int  # weights version the actor acted with
    batch: TransitionBatch
    priorities: np.ndarray | None = None  # [N] float32 >= 0, the actor's estimate


@dataclass
class EpisodeMessage:
    actor: int
    seq: int  # episode sequence number of this actor
    version: int
    episode: SwitchEpisode


@dataclass
class PriorityUpdate:
    indices: np.ndarray  # [B] int64
    keys: np.ndarray  # [B] int64
    priorities: np.ndarray  # [B] float32 >= 0
    step: int = 0  # learner update count


@dataclass
class SampleRequest:
    batch_size: int
    step: int = 0  # learner update count (the replay anneals beta by it)


@dataclass
class SampleReply:
    status: str  # "ok" | "not_ready" | "rate_limited"
    table_size: int
    batch: SampledBatch | None = None  # present iff status == "ok"


@dataclass
class WeightsMessage:
    version: int
    step: int
    time: float  # sender wall clock (time.time()), for latency / lag
    weights: dict[str, np.ndarray]


@dataclass
class StatsMessage:
    service: str
    id: str
    time: float
    values: dict[str, float]


@dataclass
class Heartbeat:
    service: str
    id: str
    seq: int
    time: float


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


Message = (
    TransitionChunk | EpisodeMessage | PriorityUpdate | SampleRequest | SampleReply
    | WeightsMessage | StatsMessage | Heartbeat | LimiterMessage
)

# ----------------------------------------------------------------------------- field helpers


def _array(a: Any, dtype: str) -> dict[str, Any]:
    arr = np.ascontiguousarray(a, dtype=_NP_DTYPES[dtype])
    if arr.ndim not in (1, 2):
        raise MessageError("shape", f"arrays on the bus are 1-D or 2-D, got shape {arr.shape}")
    return {"dtype": dtype, "shape": list(arr.shape), "data": memoryview(arr).cast("B")}


def _get(obj: dict, name: str) -> Any:
    if name not in obj:
        raise MessageError("missing_field", f"field {name!r} is missing")
    return obj[name]


def _int(obj: dict, name: str, lo: int = 0, hi: int = _I64_MAX) -> int:
    v = _get(obj, name)
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError("type", f"field {name!r} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise MessageError("range", f"field {name!r} = {v} is outside [{lo}, {hi}]")
    return v


def _float(obj: dict, name: str) -> float:
    v = _get(obj, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError("type", f"field {name!r} must be a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise MessageError("not_finite", f"field {name!r} = {v} is not finite")
    return float(v)


def _text(obj: dict, name: str, limits: Limits, choices: tuple[str, ...] | None = None) -> str:
    v = _get(obj, name)
    if not isinstance(v, str):
        raise MessageError("type", f"field {name!r} must be a string, got {type(v).__name__}")
    if len(v) > limits.max_text:
        raise MessageError("limit", f"field {name!r} is longer than {limits.max_text} characters")
    if choices is not None and v not in choices:
        raise MessageError("range", f"field {name!r} = {v!r} is not one of {', '.join(choices)}")
    return v


def _chunk(obj: dict, name: str, limits: Limits) -> str:
    v = _text(obj, name, limits)
    try:
        return check_chunk(v, f"field {name!r}")
    except KeyExprError as e:
        raise MessageError("range", str(e)) from None


def _arr(obj: dict, name: str, dtype: str, ndim: int, limits: Limits) -> np.ndarray:
    """A validated 1-D or 2-D array field: dtype equal to `dtype` (whitelisted), [N] or
    [N, D] with N <= max_n and D <= max_dim, bytes matching the shape, floats finite."""
    v = obj.get(name)
    if type(v) is not dict:
        if v is None and name not in obj:
            raise MessageError("missing_field", f"field {name!r} is missing")
        raise MessageError("type", f"array {name!r} must be a map with dtype/shape/data")
    dt, shape, data = v.get("dtype"), v.get("shape"), v.get("data")
    if dt != dtype:
        allowed = "" if isinstance(dt, str) and dt in DTYPES else f" (not an allowed dtype; allowed: {sorted(DTYPES)})"
        raise MessageError("dtype", f"array {name!r} has dtype {dt!r}, expected {dtype}{allowed}")
    if type(shape) is not list or len(shape) != ndim:
        raise MessageError("shape" if type(shape) is list else "type",
                           f"array {name!r} shape {shape!r} must be a list of {ndim} integers")
    n = shape[0]
    d = shape[1] if ndim == 2 else 1
    if type(n) is not int or type(d) is not int or n < 0 or d < 0:
        raise MessageError("type", f"array {name!r} shape {shape!r} must hold non-negative integers")
    if n > limits.max_n:
        raise MessageError("limit", f"array {name!r} has {n} rows, more than {limits.max_n}")
    if d > limits.max_dim:
        raise MessageError("limit", f"array {name!r} shape {shape} exceeds dim limit {limits.max_dim}")
    np_dtype = _NP_DTYPES[dt]
    if type(data) is not bytes:
        raise MessageError("type", f"array {name!r} data must be bytes, got {type(data).__name__}")
    if len(data) != n * d * np_dtype.itemsize:
        raise MessageError("shape", f"array {name!r}: {len(data)} bytes do not match shape {shape} of {dt}")
    arr = np.frombuffer(bytearray(data), dtype=np_dtype)  # bytearray: a writable copy
    if ndim == 2:
        arr = arr.reshape(n, d)
    # One float64 sum is finite iff every element is (NaN and ±inf propagate; float32 values
    # cannot overflow a float64 sum), and needs no temporary boolean array.
    if np_dtype.kind == "f" and not math.isfinite(arr.sum(dtype=np.float64)):
        raise MessageError("not_finite", f"array {name!r} holds NaN or infinity")
    return arr


def _rows(name: str, arr: np.ndarray, n: int) -> None:
    if arr.shape[0] != n:
        raise MessageError("shape", f"array {name!r} has {arr.shape[0]} rows, expected {n}")


def _flags(name: str, arr: np.ndarray) -> None:
    if not ((arr == 0) | (arr == 1)).all():
        raise MessageError("range", f"array {name!r} holds values other than 0 and 1")


def _indices_below(name: str, arr: np.ndarray, n: int) -> None:
    if arr.size and (arr.min() < 0 or arr.max() >= n):
        raise MessageError("range", f"array {name!r} holds values outside [0, {n - 1}]")


def _non_negative(name: str, arr: np.ndarray) -> None:
    if arr.size and arr.min() < 0:
        raise MessageError("range", f"array {name!r} holds negative values")


# ----------------------------------------------------------------------------- framing


def _pack(kind: str, fields: dict[str, Any], limits: Limits) -> bytes:
    out = msgpack.packb({"v": SCHEMA_VERSION, "kind": kind, **fields}, use_bin_type=True)
    if len(out) > limits.max_bytes:
        raise MessageError("too_large", f"{kind} message of {len(out)} bytes exceeds {limits.max_bytes}")
    return out


def _unpack(payload: Any, limits: Limits) -> dict:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            payload = bytes(payload)  # e.g. a zenoh.ZBytes
        except Exception:
            raise MessageError("type", f"payload must be bytes, got {type(payload).__name__}") from None
    if len(payload) > limits.max_bytes:
        raise MessageError("too_large", f"payload of {len(payload)} bytes exceeds {limits.max_bytes}")
    try:
        obj = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, use_list=True,
            max_str_len=limits.max_bytes, max_bin_len=limits.max_bytes,
            max_array_len=limits.max_dim, max_map_len=max(64, limits.max_entries * 2),
        )
    except Exception as e:
        raise MessageError("garbage", f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise MessageError("garbage", f"message must be a msgpack map, got {type(obj).__name__}")
    v = obj.get("v")
    if v is None:
        raise MessageError("schema_version", "message has no schema version field 'v'")
    if type(v) is not int or v != SCHEMA_VERSION:
        raise MessageError("schema_version", f"schema version {v!r} is not {SCHEMA_VERSION}")
    kind = obj.get("kind")
    if not isinstance(kind, str) or kind not in _DECODERS:
        raise MessageError("kind", f"unknown message kind {kind!r}")
    return obj


def _expect_kind(obj: dict, kind: str) -> None:
    if obj["kind"] != kind:
        raise MessageError("kind", f"expected a {kind!r} message, got {obj['kind']!r}")


# ----------------------------------------------------------------------------- transitions

_TRANSITION_FIELDS = (("obs", "<f4", 2), ("action", "<f4", 2), ("reward", "<f4", 1),
                      ("next_obs", "<f4", 2), ("done", "<f4", 1), ("controller", "|i1", 1))


def _pack_transitions(b: TransitionBatch) -> dict[str, Any]:
    return {name: _array(getattr(b, name), dt) for name, dt, _ in _TRANSITION_FIELDS}


def _unpack_transitions(obj: dict, limits: Limits, obs_dim: int | None) -> TransitionBatch:
    a = {name: _arr(obj, name, dt, nd, limits) for name, dt, nd in _TRANSITION_FIELDS}
    n = a["obs"].shape[0]
    if n < 1:
        raise MessageError("shape", "a batch of transitions must not be empty")
    for name in a:
        _rows(name, a[name], n)
    d = a["obs"].shape[1]
    if a["next_obs"].shape[1] != d:
        raise MessageError("shape", f"next_obs dim {a['next_obs'].shape[1]} != obs dim {d}")
    if obs_dim is not None and d != obs_dim:
        raise MessageError("shape", f"obs dim {d}, expected {obs_dim}")
    if a["action"].shape[1] != 2:
        raise MessageError("shape", f"action dim {a['action'].shape[1]}, expected 2")
    _flags("done", a["done"])
    _indices_below("controller", a["controller"], N_CONTROLLERS)
    return TransitionBatch(**a)


def encode_transition_chunk(m: TransitionChunk, limits: Limits = DEFAULT_LIMITS) -> bytes:
    fields = {"actor": int(m.actor), "seq": int(m.seq), "first": int(m.first),
              "version": int(m.version), **_pack_transitions(m.batch)}
    if m.priorities is not None:
        fields["priorities"] = _array(m.priorities, "<f4")
    return _pack("transitions", fields, limits)


def _transition_chunk(obj: dict, limits: Limits, obs_dim: int | None = None) -> TransitionChunk:
    batch = _unpack_transitions(obj, limits, obs_dim)
    prio = None
    if obj.get("priorities") is not None:
        prio = _arr(obj, "priorities", "<f4", 1, limits)
        _rows("priorities", prio, len(batch))
        _non_negative("priorities", prio)
    return TransitionChunk(actor=_int(obj, "actor"), seq=_int(obj, "seq"), first=_int(obj, "first"),
                           version=_int(obj, "version"), batch=batch, priorities=prio)


def decode_transition_chunk(payload: bytes, obs_dim: int | None = None,
                            limits: Limits = DEFAULT_LIMITS) -> TransitionChunk:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "transitions")
    return _transition_chunk(obj, limits, obs_dim)


# ----------------------------------------------------------------------------- episodes


def encode_episode(m: EpisodeMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    e = m.episode
    return _pack("episode", {
        "actor": int(m.actor), "seq": int(m.seq), "version": int(m.version),
        "obs": _array(e.obs, "<f4"), "decision": _array(e.decision, "|i1"),
        "ret": _array(e.ret, "<f4"), "episode_return": float(e.episode_return), "event": str(e.event),
    }, limits)


def _episode(obj: dict, limits: Limits, obs_dim: int | None = None) -> EpisodeMessage:
    obs = _arr(obj, "obs", "<f4", 2, limits)
    decision = _arr(obj, "decision", "|i1", 1, limits)
    ret = _arr(obj, "ret", "<f4", 1, limits)
    t = obs.shape[0]
    if t < 1:
        raise MessageError("shape", "an episode must hold at least one decision")
    _rows("decision", decision, t)
    _rows("ret", ret, t)
    if obs_dim is not None and obs.shape[1] != obs_dim:
        raise MessageError("shape", f"obs dim {obs.shape[1]}, expected {obs_dim}")
    _indices_below("decision", decision, N_CONTROLLERS)
    episode = SwitchEpisode(obs=obs, decision=decision, ret=ret, episode_return=_float(obj, "episode_return"),
                            event=_text(obj, "event", limits, EVENTS))
    return EpisodeMessage(actor=_int(obj, "actor"), seq=_int(obj, "seq"), version=_int(obj, "version"),
                          episode=episode)


def decode_episode(payload: bytes, obs_dim: int | None = None, limits: Limits = DEFAULT_LIMITS) -> EpisodeMessage:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "episode")
    return _episode(obj, limits, obs_dim)


# ----------------------------------------------------------------------------- replay


def encode_priority_update(m: PriorityUpdate, limits: Limits = DEFAULT_LIMITS) -> bytes:
    return _pack("priorities", {
        "indices": _array(m.indices, "<i8"), "keys": _array(m.keys, "<i8"),
        "priorities": _array(m.priorities, "<f4"), "step": int(m.step),
    }, limits)


def _priority_update(obj: dict, limits: Limits) -> PriorityUpdate:
    idx = _arr(obj, "indices", "<i8", 1, limits)
    keys = _arr(obj, "keys", "<i8", 1, limits)
    prio = _arr(obj, "priorities", "<f4", 1, limits)
    _rows("keys", keys, idx.shape[0])
    _rows("priorities", prio, idx.shape[0])
    for name, arr in (("indices", idx), ("keys", keys), ("priorities", prio)):
        _non_negative(name, arr)
    return PriorityUpdate(indices=idx, keys=keys, priorities=prio, step=_int(obj, "step"))


def decode_priority_update(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> PriorityUpdate:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "priorities")
    return _priority_update(obj, limits)


def encode_sample_request(m: SampleRequest, limits: Limits = DEFAULT_LIMITS) -> bytes:
    if not 1 <= m.batch_size <= limits.max_n:
        raise MessageError("range", f"batch_size {m.batch_size} outside [1, {limits.max_n}]")
    return _pack("sample_request", {"batch_size": int(m.batch_size), "step": int(m.step)}, limits)


def _sample_request(obj: dict, limits: Limits) -> SampleRequest:
    return SampleRequest(batch_size=_int(obj, "batch_size", 1, limits.max_n), step=_int(obj, "step"))


def decode_sample_request(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> SampleRequest:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "sample_request")
    return _sample_request(obj, limits)


def encode_sample_reply(m: SampleReply, limits: Limits = DEFAULT_LIMITS) -> bytes:
    if m.status not in SAMPLE_STATUSES:
        raise MessageError("range", f"status {m.status!r} not one of {SAMPLE_STATUSES}")
    if (m.batch is not None) != (m.status == "ok"):
        raise MessageError("range", "a batch goes with status 'ok' only")
    fields: dict[str, Any] = {"status": m.status, "table_size": int(m.table_size)}
    if m.batch is not None:
        b = m.batch
        fields.update(_pack_transitions(b.transitions), indices=_array(b.indices, "<i8"),
                      keys=_array(b.keys, "<i8"), weights=_array(b.weights, "<f4"))
    return _pack("sample_reply", fields, limits)


def _sample_reply(obj: dict, limits: Limits, obs_dim: int | None = None) -> SampleReply:
    status = _text(obj, "status", limits, SAMPLE_STATUSES)
    size = _int(obj, "table_size")
    if status != "ok":
        return SampleReply(status=status, table_size=size)
    t = _unpack_transitions(obj, limits, obs_dim)
    idx = _arr(obj, "indices", "<i8", 1, limits)
    keys = _arr(obj, "keys", "<i8", 1, limits)
    w = _arr(obj, "weights", "<f4", 1, limits)
    for name, arr in (("indices", idx), ("keys", keys), ("weights", w)):
        _rows(name, arr, len(t))
        _non_negative(name, arr)
    return SampleReply(status, size, SampledBatch(transitions=t, indices=idx, keys=keys, weights=w))


def decode_sample_reply(payload: bytes, obs_dim: int | None = None, limits: Limits = DEFAULT_LIMITS) -> SampleReply:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "sample_reply")
    return _sample_reply(obj, limits, obs_dim)


# ----------------------------------------------------------------------------- weights


def weights_to_bytes(weights: Mapping[str, np.ndarray]) -> bytes:
    """safetensors bytes of a name → array dict (arrays made contiguous)."""
    return safetensors.numpy.save({str(k): np.ascontiguousarray(v) for k, v in weights.items()})


def weights_from_bytes(data: bytes, limits: Limits = DEFAULT_LIMITS) -> dict[str, np.ndarray]:
    """Load safetensors bytes (never pickle); whitelisted dtypes, finite floats."""
    try:
        out = safetensors.numpy.load(bytes(data))
    except Exception as e:
        raise MessageError("weights", f"not valid safetensors data ({type(e).__name__}: {e})") from None
    if len(out) > limits.max_entries:
        raise MessageError("limit", f"{len(out)} tensors, more than {limits.max_entries}")
    for name, arr in out.items():
        if arr.dtype.str not in DTYPES:
            raise MessageError("dtype", f"tensor {name!r} has dtype {arr.dtype.str}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise MessageError("not_finite", f"tensor {name!r} holds NaN or infinity")
    return out


def check_weights(weights: Mapping[str, np.ndarray], expected: Mapping[str, tuple[int, ...]]) -> None:
    """Raise MessageError('weights') unless `weights` has exactly the expected names and shapes."""
    missing = sorted(set(expected) - set(weights))
    extra = sorted(set(weights) - set(expected))
    if missing or extra:
        raise MessageError("weights", f"tensor names differ: missing {missing}, unexpected {extra}")
    for name, shape in expected.items():
        got = tuple(weights[name].shape)
        if got != tuple(shape):
            raise MessageError("weights", f"tensor {name!r} has shape {got}, expected {tuple(shape)}")


def encode_weights(m: WeightsMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    return _pack("weights", {"version": int(m.version), "step": int(m.step), "time": float(m.time),
                             "tensors": weights_to_bytes(m.weights)}, limits)


def _weights(obj: dict, limits: Limits) -> WeightsMessage:
    data = _get(obj, "tensors")
    if not isinstance(data, bytes):
        raise MessageError("type", "field 'tensors' must be bytes")
    return WeightsMessage(version=_int(obj, "version"), step=_int(obj, "step"), time=_float(obj, "time"),
                          weights=weights_from_bytes(data, limits))


def decode_weights(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> WeightsMessage:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "weights")
    return _weights(obj, limits)


# ----------------------------------------------------------------------------- stats, heartbeat


def encode_stats(m: StatsMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    values = {str(k): float(v) for k, v in m.values.items()}
    bad = [k for k, v in values.items() if not math.isfinite(v)]
    if bad:
        raise MessageError("not_finite", f"stats values {bad} are not finite")
    return _pack("stats", {"service": m.service, "id": str(m.id), "time": float(m.time), "values": values}, limits)


def _stats(obj: dict, limits: Limits) -> StatsMessage:
    values = _get(obj, "values")
    if not isinstance(values, dict):
        raise MessageError("type", "field 'values' must be a map")
    if len(values) > limits.max_entries:
        raise MessageError("limit", f"{len(values)} stats values, more than {limits.max_entries}")
    clean = {}
    for k in values:
        if not isinstance(k, str) or len(k) > limits.max_text:
            raise MessageError("type", f"stats key {k!r} must be a short string")
        clean[k] = _float(values, k)
    return StatsMessage(service=_chunk(obj, "service", limits), id=_chunk(obj, "id", limits),
                        time=_float(obj, "time"), values=clean)


def decode_stats(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> StatsMessage:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "stats")
    return _stats(obj, limits)


def encode_heartbeat(m: Heartbeat, limits: Limits = DEFAULT_LIMITS) -> bytes:
    return _pack("heartbeat", {"service": m.service, "id": str(m.id), "seq": int(m.seq), "time": float(m.time)}, limits)


def _heartbeat(obj: dict, limits: Limits) -> Heartbeat:
    return Heartbeat(service=_chunk(obj, "service", limits), id=_chunk(obj, "id", limits),
                     seq=_int(obj, "seq"), time=_float(obj, "time"))


def decode_heartbeat(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> Heartbeat:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "heartbeat")
    return _heartbeat(obj, limits)


# ----------------------------------------------------------------------------- limiter

MAX_ACTORS = 1_000_000


def encode_limiter(m: LimiterMessage, limits: Limits = DEFAULT_LIMITS) -> bytes:
    _check_limiter(m)
    return _pack("limiter", {
        "seq": int(m.seq), "time": float(m.time), "inserted": int(m.inserted), "sampled": float(m.sampled),
        "samples_per_insert": float(m.samples_per_insert), "error_buffer": float(m.error_buffer),
        "min_size": int(m.min_size), "actors": int(m.actors), "allowance": float(m.allowance),
        "counted": {str(k): int(v) for k, v in m.counted.items()},
    }, limits)


def _check_limiter(m: LimiterMessage) -> None:
    for name in ("sampled", "samples_per_insert", "error_buffer", "allowance", "time"):
        if not math.isfinite(getattr(m, name)):
            raise MessageError("not_finite", f"field {name!r} = {getattr(m, name)} is not finite")
    if m.samples_per_insert <= 0:
        raise MessageError("range", f"field 'samples_per_insert' = {m.samples_per_insert} must be > 0")
    for name in ("sampled", "error_buffer"):
        if getattr(m, name) < 0:
            raise MessageError("range", f"field {name!r} = {getattr(m, name)} must be >= 0")
    if not 1 <= m.actors <= MAX_ACTORS:
        raise MessageError("range", f"field 'actors' = {m.actors} is outside [1, {MAX_ACTORS}]")
    if any(v < 0 for v in m.counted.values()):
        raise MessageError("range", "field 'counted' holds a negative count")


def _limiter(obj: dict, limits: Limits) -> LimiterMessage:
    msg = LimiterMessage(
        seq=_int(obj, "seq"), time=_float(obj, "time"), inserted=_int(obj, "inserted"),
        sampled=_float(obj, "sampled"), samples_per_insert=_float(obj, "samples_per_insert"),
        error_buffer=_float(obj, "error_buffer"), min_size=_int(obj, "min_size"),
        actors=_int(obj, "actors", 1, MAX_ACTORS), allowance=_float(obj, "allowance"),
        counted=_counts(obj, "counted", limits),
    )
    _check_limiter(msg)
    return msg


def _counts(obj: dict, name: str, limits: Limits) -> dict[str, int]:
    """A map of key chunks (ids) to non-negative integers."""
    values = _get(obj, name)
    if not isinstance(values, dict):
        raise MessageError("type", f"field {name!r} must be a map")
    if len(values) > limits.max_entries:
        raise MessageError("limit", f"field {name!r} has {len(values)} entries, more than {limits.max_entries}")
    out = {}
    for k in values:
        if not isinstance(k, str):
            raise MessageError("type", f"field {name!r}: key {k!r} must be a string")
        try:
            check_chunk(k, f"field {name!r} key")
        except KeyExprError as e:
            raise MessageError("range", str(e)) from None
        out[k] = _int(values, k)
    return out


def decode_limiter(payload: bytes, limits: Limits = DEFAULT_LIMITS) -> LimiterMessage:
    obj = _unpack(payload, limits)
    _expect_kind(obj, "limiter")
    return _limiter(obj, limits)


# ----------------------------------------------------------------------------- any

_DECODERS: dict[str, Callable[[dict, Limits], Any]] = {
    "transitions": _transition_chunk, "episode": _episode, "priorities": _priority_update,
    "sample_request": _sample_request, "sample_reply": _sample_reply, "weights": _weights,
    "stats": _stats, "heartbeat": _heartbeat, "limiter": _limiter,
}
_ENCODERS: dict[type, Callable[..., bytes]] = {
    TransitionChunk: encode_transition_chunk, EpisodeMessage: encode_episode,
    PriorityUpdate: encode_priority_update, SampleRequest: encode_sample_request,
    SampleReply: encode_sample_reply, WeightsMessage: encode_weights, StatsMessage: encode_stats,
    Heartbeat: encode_heartbeat, LimiterMessage: encode_limiter,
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
    obj = _unpack(payload, limits)
    return _DECODERS[obj["kind"]](obj, limits)


# ----------------------------------------------------------------------------- rejects

T = TypeVar("T")


class Rejects:
    """Counts dropped messages by reason and logs them, at most once per `log_every_s`
    per reason (with the number suppressed since). Thread-safe; never raises."""

    def __init__(self, name: str = "messages", log_every_s: float = 10.0,
                 logger: logging.Logger | None = None) -> None:
        self.name = name
        self.log_every_s = log_every_s
        self.logger = logger or logging.getLogger("sguide.messages")
        self._counts: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, reason: str, sender: str = "?", detail: str = "") -> None:
        now = time.monotonic()
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + 1
            last = self._last_log.get(reason)
            if last is not None and now - last < self.log_every_s:
                self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
                return
            self._last_log[reason] = now
            more = self._suppressed.pop(reason, 0)
        tail = f" (+{more} more since last report)" if more else ""
        self.logger.warning("%s: dropped a message from %s: %s%s", self.name, sender, detail or reason, tail)

    def reject(self, error: MessageError, sender: str = "?") -> None:
        self.add(error.reason, sender, str(error))

    def decode(self, decoder: Callable[..., T], payload: Any, sender: str = "?", **kwargs: Any) -> T | None:
        """``decoder(payload, **kwargs)``, or None after counting and logging a MessageError."""
        try:
            return decoder(payload, **kwargs)
        except MessageError as e:
            self.reject(e, sender)
            return None

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)
