"""Seeded mutations of valid bus messages, for `sguide bench fuzz` (sguide/bench/fuzz.py).

Each mutation starts from one valid encoded message (msgpack, our own bytes: unpacking
it here is safe) and breaks it one way: truncated, bit-flipped, a field of a wrong type, a
wrong schema version, huge declared sizes (array shapes, a safetensors header length,
msgpack headers declaring 4 G entries), NaN/inf, wrong array shapes, a missing field, a
wrong kind, empty, random bytes. Some mutations still decode (a flipped bit in float
data); the caller tells them apart with the project's decoder.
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


class Mutator:
    """Seeded mutations of one valid encoded message (msgpack, our own bytes)."""

    def __init__(self, valid: bytes, seed: int) -> None:
        self.valid = valid
        self.obj = msgpack.unpackb(valid, raw=False)
        self.rng = np.random.default_rng(seed)

    def _pick(self, items: list) -> Any:
        return items[int(self.rng.integers(len(items)))]

    def mutate(self) -> tuple[str, bytes]:
        """(mutation name, payload)."""
        name = self._pick(list(MUTATIONS))
        return name, getattr(self, name)()

    def _pack(self, obj: dict) -> bytes:
        return msgpack.packb(obj, use_bin_type=True)

    def truncated(self) -> bytes:
        return self.valid[: int(self.rng.integers(len(self.valid)))]

    def bit_flip(self) -> bytes:
        data = bytearray(self.valid)
        for _ in range(int(self.rng.integers(1, 9))):
            i = int(self.rng.integers(len(data)))
            data[i] ^= 1 << int(self.rng.integers(8))
        return bytes(data)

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

    def empty(self) -> bytes:
        return b""

    def random_bytes(self) -> bytes:
        return self.rng.bytes(int(self.rng.integers(1, 2048)))
