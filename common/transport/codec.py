"""The wire format under common/transport/messages.py: framing, array encoding and the
generic field validators (numbers, text, maps, arrays, equal parts, weights).

A message is a msgpack map ``{"v": SCHEMA_VERSION, "kind": KIND, ...fields}``. Arrays are
maps ``{"dtype": "<f4", "shape": [N, D], "data": <raw little-endian bytes>}`` with the dtype
from a whitelist; weights are safetensors bytes. Nothing is unpickled or eval'd. Every
validator raises ``MessageError`` with a short ``reason`` code and a message naming the field.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Container, Mapping
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from sguide.common import tensorfile
from sguide.common.transport.keys import KeyExprError, check_chunk

SCHEMA_VERSION = 1
DTYPES = frozenset({"<f4", "<f8", "<i4", "<i8", "|i1", "|u1"})
NP_DTYPES = {name: np.dtype(name) for name in DTYPES}
I64_MAX = 2**63 - 1
_BYTE_VALUES = bytes(range(256))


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


# ----------------------------------------------------------------------------- field helpers


def pack_array(a: Any, dtype: str) -> dict[str, Any]:
    arr = np.ascontiguousarray(a, dtype=NP_DTYPES[dtype])
    if arr.ndim not in (1, 2):
        raise MessageError("shape", f"arrays on the bus are 1-D or 2-D, got shape {arr.shape}")
    return {"dtype": dtype, "shape": list(arr.shape), "data": memoryview(arr).cast("B")}


def get_field(obj: dict, name: str) -> Any:
    if name not in obj:
        raise MessageError("missing_field", f"field {name!r} is missing")
    return obj[name]


def int_field(obj: dict, name: str, lo: int = 0, hi: int = I64_MAX) -> int:
    v = get_field(obj, name)
    if isinstance(v, bool) or not isinstance(v, int):
        raise MessageError("type", f"field {name!r} must be an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise MessageError("range", f"field {name!r} = {v} is outside [{lo}, {hi}]")
    return v


def float_field(obj: dict, name: str) -> float:
    v = get_field(obj, name)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise MessageError("type", f"field {name!r} must be a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise MessageError("not_finite", f"field {name!r} = {v} is not finite")
    return float(v)


def text_field(obj: dict, name: str, limits: Limits, choices: tuple[str, ...] | None = None) -> str:
    v = get_field(obj, name)
    if not isinstance(v, str):
        raise MessageError("type", f"field {name!r} must be a string, got {type(v).__name__}")
    if len(v) > limits.max_text:
        raise MessageError("limit", f"field {name!r} is longer than {limits.max_text} characters")
    if choices is not None and v not in choices:
        raise MessageError("range", f"field {name!r} = {v!r} is not one of {', '.join(choices)}")
    return v


def chunk_field(obj: dict, name: str, limits: Limits) -> str:
    v = text_field(obj, name, limits)
    try:
        return check_chunk(v, f"field {name!r}")
    except KeyExprError as e:
        raise MessageError("range", str(e)) from None


def array_field(
    obj: dict, name: str, dtype: str, ndim: int, limits: Limits, copy: bool = True
) -> np.ndarray:
    """A validated 1-D or 2-D array field: dtype equal to `dtype` (whitelisted), [N] or
    [N, D] with N <= max_n and D <= max_dim, bytes matching the shape, floats finite.
    ``copy=True``: a fresh, writable array; ``copy=False``: a read-only view of the payload's
    bytes (for callers that copy into their own storage anyway, e.g. the replay insert)."""
    v = obj.get(name)
    if type(v) is not dict:
        if v is None and name not in obj:
            raise MessageError("missing_field", f"field {name!r} is missing")
        raise MessageError("type", f"array {name!r} must be a map with dtype/shape/data")
    dt, shape, data = v.get("dtype"), v.get("shape"), v.get("data")
    if dt != dtype:
        allowed = (
            ""
            if isinstance(dt, str) and dt in DTYPES
            else f" (not an allowed dtype; allowed: {sorted(DTYPES)})"
        )
        raise MessageError("dtype", f"array {name!r} has dtype {dt!r}, expected {dtype}{allowed}")
    if type(shape) is not list or len(shape) != ndim:
        raise MessageError(
            "shape" if type(shape) is list else "type",
            f"array {name!r} shape {shape!r} must be a list of {ndim} integers",
        )
    n = shape[0]
    d = shape[1] if ndim == 2 else 1
    if type(n) is not int or type(d) is not int or n < 0 or d < 0:
        raise MessageError(
            "type", f"array {name!r} shape {shape!r} must hold non-negative integers"
        )
    if n > limits.max_n:
        raise MessageError("limit", f"array {name!r} has {n} rows, more than {limits.max_n}")
    if d > limits.max_dim:
        raise MessageError(
            "limit", f"array {name!r} shape {shape} exceeds dim limit {limits.max_dim}"
        )
    np_dtype = NP_DTYPES[dt]
    if type(data) is not bytes:
        raise MessageError("type", f"array {name!r} data must be bytes, got {type(data).__name__}")
    if len(data) != n * d * np_dtype.itemsize:
        raise MessageError(
            "shape", f"array {name!r}: {len(data)} bytes do not match shape {shape} of {dt}"
        )
    # bytes are immutable, so frombuffer(bytes) is a read-only view; bytearray makes a writable copy.
    arr = np.frombuffer(bytearray(data) if copy else data, dtype=np_dtype)
    if np_dtype.kind == "f" and not all_finite(arr):
        raise MessageError("not_finite", f"array {name!r} holds NaN or infinity")
    return arr.reshape(n, d) if ndim == 2 else arr


_zeros: dict[
    np.dtype, np.ndarray
] = {}  # by float dtype: zeros at least as long as any array checked yet


def all_finite(flat: np.ndarray) -> bool:
    """Whether every element of the 1-D float array `flat` is finite.

    One BLAS dot product with zeros: each finite element times 0 is exactly 0, while NaN
    and ±inf give NaN, so the result is 0 iff every element is finite. One fast pass, no
    temporary, and no overflow on large finite values (as a sum or a sum of squares has)."""
    zeros = _zeros.get(flat.dtype)
    if zeros is None or zeros.shape[0] < flat.shape[0]:
        zeros = _zeros[flat.dtype] = np.zeros(max(flat.shape[0], 1 << 16), flat.dtype)
    with np.errstate(invalid="ignore"):  # inf * 0: the NaN is the answer, not a warning
        return math.isfinite(np.dot(flat, zeros[: flat.shape[0]]))


def check_rows(name: str, arr: np.ndarray, n: int) -> None:
    if arr.shape[0] != n:
        raise MessageError("shape", f"array {name!r} has {arr.shape[0]} rows, expected {n}")


def check_flags(name: str, arr: np.ndarray) -> None:
    # Every value is 0 or 1 iff the non-zero ones are exactly the ones equal to 1 (NaN is
    # non-zero and not 1): two counting passes, no boolean OR temporary.
    if np.count_nonzero(arr) != np.count_nonzero(arr == 1):
        raise MessageError("range", f"array {name!r} holds values other than 0 and 1")


def check_indices_below(name: str, arr: np.ndarray, n: int) -> None:
    if (
        arr.dtype.itemsize == 1 and 0 <= n <= 128
    ):  # 1-byte ints: delete the allowed bytes 0..n-1; anything left is out of range
        bad = len(arr.tobytes().translate(None, _BYTE_VALUES[:n])) > 0
    else:
        bad = arr.size > 0 and (arr.min() < 0 or arr.max() >= n)
    if bad:
        raise MessageError("range", f"array {name!r} holds values outside [0, {n - 1}]")


def check_non_negative(name: str, arr: np.ndarray) -> None:
    if arr.size and arr.min() < 0:
        raise MessageError("range", f"array {name!r} holds negative values")


# ----------------------------------------------------------------------------- framing


_packers = threading.local()


def bool_field(obj: dict, name: str) -> bool:
    """A true/false field."""
    v = get_field(obj, name)
    if not isinstance(v, bool):
        raise MessageError("type", f"field {name!r} must be true or false, got {type(v).__name__}")
    return v


def counts_field(obj: dict, name: str, limits: Limits) -> dict[str, int]:
    """A map of key chunks (ids) to non-negative integers."""
    values = get_field(obj, name)
    if not isinstance(values, dict):
        raise MessageError("type", f"field {name!r} must be a map")
    if len(values) > limits.max_entries:
        raise MessageError(
            "limit", f"field {name!r} has {len(values)} entries, more than {limits.max_entries}"
        )
    out = {}
    for k in values:
        if not isinstance(k, str):
            raise MessageError("type", f"field {name!r}: key {k!r} must be a string")
        try:
            check_chunk(k, f"field {name!r} key")
        except KeyExprError as e:
            raise MessageError("range", str(e)) from None
        out[k] = int_field(values, k)
    return out


def text_map_field(values: Any, name: str, limits: Limits) -> dict[str, str]:
    """`values` (field `name`): a map of strings to strings, within the limits."""
    if not isinstance(values, dict):
        raise MessageError("type", f"field {name!r} must be a map")
    if len(values) > limits.max_entries:
        raise MessageError("limit", f"field {name!r} has more than {limits.max_entries} entries")
    for k, v in values.items():
        if not isinstance(k, str) or not isinstance(v, str):
            raise MessageError("type", f"field {name!r} must map strings to strings")
        if len(k) > limits.max_text or len(v) > limits.max_text:
            raise MessageError("limit", f"field {name!r} entry {k[:40]!r} is too long")
    return values


def parts_field(obj: dict, name: str, most: int) -> int:
    """How many equal parts a message's arrays hold (field `name`, 1..`most`); absent: a
    message from before the field, which holds one."""
    return int_field(obj, name, 1, most) if name in obj else 1


def check_parts(name: str, parts: int, rows: int, most: int) -> None:
    """`rows` must split into `parts` equal parts, 1 <= parts <= `most`."""
    if isinstance(parts, bool) or not isinstance(parts, int) or not 1 <= parts <= most:
        raise MessageError("range", f"field {name!r} = {parts!r} is outside [1, {most}]")
    if rows % parts:
        raise MessageError("shape", f"{rows} rows do not split into {name!r} = {parts} equal parts")


def pack(kind: str, fields: dict[str, Any], limits: Limits) -> bytes:
    # One Packer per thread, reused: msgpack.packb builds a new one (and its buffer) per call.
    packer = getattr(_packers, "packer", None)
    if packer is None:
        packer = _packers.packer = msgpack.Packer(use_bin_type=True)
    try:
        out = packer.pack({"v": SCHEMA_VERSION, "kind": kind, **fields})
    except BaseException:
        packer.reset()  # a failed pack must not leave half a message in the next one's buffer
        raise
    if len(out) > limits.max_bytes:
        raise MessageError(
            "too_large", f"{kind} message of {len(out)} bytes exceeds {limits.max_bytes}"
        )
    return out


def unpack(payload: Any, limits: Limits, kinds: Container[str]) -> dict:
    """Parse and frame-check a message: size, msgpack map, schema version, a kind in `kinds`."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        try:
            payload = bytes(payload)  # e.g. a zenoh.ZBytes
        except Exception:
            raise MessageError(
                "type", f"payload must be bytes, got {type(payload).__name__}"
            ) from None
    if len(payload) > limits.max_bytes:
        raise MessageError(
            "too_large", f"payload of {len(payload)} bytes exceeds {limits.max_bytes}"
        )
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            use_list=True,
            max_str_len=limits.max_bytes,
            max_bin_len=limits.max_bytes,
            max_array_len=limits.max_dim,
            max_map_len=max(64, limits.max_entries * 2),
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
    if not isinstance(kind, str) or kind not in kinds:
        raise MessageError("kind", f"unknown message kind {kind!r}")
    return obj


def expect_kind(obj: dict, kind: str) -> None:
    if obj["kind"] != kind:
        raise MessageError("kind", f"expected a {kind!r} message, got {obj['kind']!r}")


# ----------------------------------------------------------------------------- weights


def weights_to_bytes(weights: Mapping[str, np.ndarray]) -> bytes:
    """safetensors bytes of a name → array dict (arrays made contiguous)."""
    return tensorfile.dumps(weights)


def weights_from_bytes(data: bytes, limits: Limits = DEFAULT_LIMITS) -> dict[str, np.ndarray]:
    """Load safetensors bytes (never pickle); whitelisted dtypes, finite floats."""
    try:
        out, _ = tensorfile.loads(data, "weights")
    except tensorfile.TensorFileError as e:
        raise MessageError("weights", str(e)) from None
    if len(out) > limits.max_entries:
        raise MessageError("limit", f"{len(out)} tensors, more than {limits.max_entries}")
    for name, arr in out.items():
        if arr.dtype.str not in DTYPES:
            raise MessageError("dtype", f"tensor {name!r} has dtype {arr.dtype.str}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise MessageError("not_finite", f"tensor {name!r} holds NaN or infinity")
    return out


def check_weights(
    weights: Mapping[str, np.ndarray], expected: Mapping[str, tuple[int, ...]]
) -> None:
    """Raise MessageError('weights') unless `weights` has exactly the expected names and shapes."""
    missing = sorted(set(expected) - set(weights))
    extra = sorted(set(weights) - set(expected))
    if missing or extra:
        raise MessageError("weights", f"tensor names differ: missing {missing}, unexpected {extra}")
    for name, shape in expected.items():
        got = tuple(weights[name].shape)
        if got != tuple(shape):
            raise MessageError(
                "weights", f"tensor {name!r} has shape {got}, expected {tuple(shape)}"
            )
