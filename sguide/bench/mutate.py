"""Seeded mutations of valid bus messages, for `sguide bench fuzz` (sguide/bench/fuzz.py).

Each mutation starts from one valid encoded message (msgpack, our own bytes: unpacking
it here is safe) and breaks it one way: truncated, bit-flipped, a field of a wrong type, a
wrong schema version, huge declared sizes (array shapes, a safetensors header length,
msgpack headers declaring 4 G entries), NaN/inf, wrong array shapes, a missing field, a
wrong kind, empty, random bytes. Some mutations still decode (a flipped bit in float
data); the caller tells them apart with the project's decoder. `CdrMutator` does the same
for the robot's ROS 2 messages (CDR), with the byte-level mutations and its own.
"""

from __future__ import annotations

import copy
from typing import Any

import msgpack
import numpy as np

from sguide.common.transport import messages as m

MUTATIONS = (
    "truncated",
    "bit_flip",
    "wrong_type",
    "schema_version",
    "huge_size",
    "not_finite",
    "wrong_shape",
    "missing_field",
    "wrong_kind",
    "empty",
    "random_bytes",
)
_WRONG_VALUES: tuple[Any, ...] = (
    None,
    "x",
    [1, 2],
    {"a": 1},
    1.5,
    -1,
    True,
    b"\x00\x01",
    2**64 - 1,
)


def _arrays(obj: dict) -> list[str]:
    """Fields of `obj` that are encoded arrays (maps with dtype/shape/data)."""
    return [k for k, v in obj.items() if isinstance(v, dict) and "shape" in v and "data" in v]


class ByteMutator:
    """Seeded mutations of one valid message that need no knowledge of its format: the
    byte-level ones, shared by `Mutator` (msgpack) and `CdrMutator` (ROS 2 CDR)."""

    mutations: tuple[str, ...] = ("truncated", "bit_flip", "empty", "random_bytes")

    def __init__(self, valid: bytes, seed: int) -> None:
        self.valid = valid
        self.rng = np.random.default_rng(seed)

    def _pick(self, items: list) -> Any:
        return items[int(self.rng.integers(len(items)))]

    def mutate(self) -> tuple[str, bytes]:
        """(mutation name, payload)."""
        name = self._pick(list(self.mutations))
        return name, getattr(self, name)()

    def truncated(self) -> bytes:
        return self.valid[: int(self.rng.integers(len(self.valid)))]

    def bit_flip(self) -> bytes:
        data = bytearray(self.valid)
        for _ in range(int(self.rng.integers(1, 9))):
            i = int(self.rng.integers(len(data)))
            data[i] ^= 1 << int(self.rng.integers(8))
        return bytes(data)

    def empty(self) -> bytes:
        return b""

    def random_bytes(self) -> bytes:
        return self.rng.bytes(int(self.rng.integers(1, 2048)))


class Mutator(ByteMutator):
    """Seeded mutations of one valid encoded message (msgpack, our own bytes)."""

    mutations = MUTATIONS

    def __init__(self, valid: bytes, seed: int) -> None:
        super().__init__(valid, seed)
        self.obj = msgpack.unpackb(valid, raw=False)

    def _pack(self, obj: dict) -> bytes:
        return msgpack.packb(obj, use_bin_type=True)

    def wrong_type(self) -> bytes:
        obj = copy.deepcopy(self.obj)
        name = self._pick(sorted(obj))
        target = obj
        if name in _arrays(obj) and self.rng.random() < 0.5:  # inside the array's map
            target, name = obj[name], self._pick(["dtype", "shape", "data"])
        target[name] = self._pick(list(_WRONG_VALUES))
        return self._pack(obj)

    def schema_version(self) -> bytes:
        obj = copy.deepcopy(self.obj)
        obj["v"] = self._pick([0, 2, 99, -1, "1", 1.0])
        return self._pack(obj)

    def huge_size(self) -> bytes:
        obj = copy.deepcopy(self.obj)
        arrays = _arrays(obj)
        blobs = [k for k, v in obj.items() if isinstance(v, bytes) and len(v) >= 8]
        choice = int(self.rng.integers(3))
        if choice == 0 and arrays:  # an array that declares far more rows or columns
            a = obj[self._pick(arrays)]
            a["shape"] = [2**31] + a["shape"][1:] if self.rng.random() < 0.5 else [2**40, 2**40]
            return self._pack(obj)
        if choice == 1 and blobs:  # a safetensors header length of 2**63 - 1
            name = self._pick(blobs)
            obj[name] = b"\xff" * 7 + b"\x7f" + obj[name][8:]
            return self._pack(obj)
        # msgpack headers that declare 4 G entries / bytes the payload does not hold
        return (
            self._pick([b"\xdf\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff", b"\xdd\xff\xff\xff\xff"])
            + self.valid[1:]
        )

    def not_finite(self) -> bytes:
        obj = copy.deepcopy(self.obj)
        value = self._pick([float("nan"), float("inf"), float("-inf")])
        floats = [k for k in _arrays(obj) if obj[k].get("dtype") in ("<f4", "<f8")]
        if floats and self.rng.random() < 0.7:
            a = obj[self._pick(floats)]
            arr = np.frombuffer(a["data"], a["dtype"]).copy()
            arr[int(self.rng.integers(arr.size))] = value
            a["data"] = arr.tobytes()
        else:
            scalars = [k for k, v in obj.items() if type(v) in (int, float) and k != "v"]
            obj[self._pick(scalars or ["v"])] = value
        return self._pack(obj)

    def wrong_shape(self) -> bytes:
        obj = copy.deepcopy(self.obj)
        arrays = _arrays(obj)
        if not arrays:
            return self.wrong_type()
        a = obj[self._pick(arrays)]
        shape = list(a["shape"])
        a["shape"] = self._pick(
            [[shape[0] + 1, *shape[1:]], [max(0, shape[0] - 1), *shape[1:]], [*shape, 1], [], [0]]
        )
        return self._pack(obj)

    def missing_field(self) -> bytes:
        obj = copy.deepcopy(self.obj)
        del obj[self._pick(sorted(obj))]
        return self._pack(obj)

    def wrong_kind(self) -> bytes:
        obj = copy.deepcopy(self.obj)
        obj["kind"] = self._pick([k for k in m.KINDS if k != obj["kind"]] + ["", "x" * 200, 7])
        return self._pack(obj)


# A CDR payload: the 4-byte encapsulation header, then the message, each field aligned to
# its size from the header's end (common/transport/ros2.py).
_CDR_BODY = 4
_HUGE_U32 = (2**31, 2**32 - 1, 2**24, 0x7FFFFFF0)
_NOT_FINITE = (float("nan"), float("inf"), float("-inf"))


class CdrMutator(ByteMutator):
    """Seeded mutations of one valid ROS 2 message (CDR): the byte-level ones; a huge or
    wrong length (a string's or sequence's declared size, at an aligned 4-byte slot); NaN
    or inf in an aligned float32 / float64 slot; a valid message of another type
    (`others`); and the type's own bad cases, built by the caller with the project's
    encoders (`bad_fields`: a goal in an unknown frame, inconsistent scan angles ...)."""

    mutations = (
        "truncated",
        "bit_flip",
        "huge_size",
        "not_finite",
        "wrong_type",
        "bad_field",
        "empty",
        "random_bytes",
    )

    def __init__(
        self, valid: bytes, seed: int, others: list[bytes], bad_fields: list[bytes]
    ) -> None:
        if len(valid) < _CDR_BODY + 8 or not others:
            raise ValueError("CdrMutator needs a CDR message of 12+ bytes and another type's")
        super().__init__(valid, seed)
        self.others, self.bad_fields = others, bad_fields

    def _slot(self, size: int) -> int:
        """A random `size`-aligned offset of the payload (CDR alignment)."""
        slots = (len(self.valid) - _CDR_BODY) // size
        return _CDR_BODY + size * int(self.rng.integers(slots))

    def huge_size(self) -> bytes:
        data = bytearray(self.valid)
        i = self._slot(4)
        old = int.from_bytes(data[i : i + 4], "little")
        value = self._pick([*_HUGE_U32, old + 1, max(0, old - 1)])
        data[i : i + 4] = int(value).to_bytes(4, "little")
        return bytes(data)

    def not_finite(self) -> bytes:
        data = bytearray(self.valid)
        dtype = self._pick(["<f4", "<f8"])
        size = np.dtype(dtype).itemsize
        i = self._slot(size)
        data[i : i + size] = np.array([self._pick(list(_NOT_FINITE))], dtype).tobytes()
        return bytes(data)

    def wrong_type(self) -> bytes:
        return self._pick(self.others)

    def bad_field(self) -> bytes:
        return self._pick(self.bad_fields) if self.bad_fields else self.not_finite()
