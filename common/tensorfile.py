"""Safetensors I/O, in one place: named arrays plus string metadata, as bytes or as files.

Every file the project writes with tensors in it (policy files, learner and replay
checkpoints, the in-process trainer's state) and the weights inside a network message go
through here. Files are written atomically (temp file, fsync, rename, fsync of the folder:
`common.atomic`), so a crash mid-write leaves the previous file intact. Reading never
unpickles or evaluates anything: safetensors is a JSON header and raw little-endian bytes.

A file records what it is in its metadata (``sguide_format = "<kind>/<version>"``);
`load(path, kind)` refuses a file of another kind or an older layout with an error that
names the file and what it holds, so a checkpoint is never half-read.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.numpy

from sguide.common.atomic import atomic_write_bytes

FORMAT_KEY = "sguide_format"

# The layouts this version reads and writes. A change that older readers would misread
# bumps the version; `load` then refuses the old files with a clear error.
FORMATS = {
    "policy": 1,  # the DDPG policy (+ switch) weights and the config that built them
    "learner": 2,  # learner/checkpoint.safetensors: networks, targets, optimisers, steps
    "replay": 2,  # replay/checkpoint.safetensors: table contents, limiter books, sequences
    "trainer": 2,  # train/checkpoint.safetensors: the in-process actor's state (sguide train)
}


class TensorFileError(ValueError):
    """A tensor file or blob that is missing, unreadable, of another kind or layout."""


def _contiguous(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor, without importing torch here
        value = value.detach().cpu().numpy()
    if isinstance(value, np.generic):
        value = np.asarray(value)
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{type(value).__name__} is not an array")
    return np.require(value, requirements="C")  # keeps 0-d arrays 0-d (ascontiguousarray does not)


def dumps(arrays: Mapping[str, Any], meta: Mapping[str, str] | None = None) -> bytes:
    """Safetensors bytes of `arrays` (numpy arrays or torch tensors) with string `meta`."""
    bad = [k for k, v in (meta or {}).items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad:
        raise TypeError(f"metadata keys and values must be str: {bad}")
    out = {}
    for name, value in arrays.items():
        try:
            out[str(name)] = _contiguous(value)
        except TypeError as e:
            raise TypeError(f"tensor {name!r}: {e}") from None
    return safetensors.numpy.save(out, metadata=dict(meta) if meta else None)


def loads(data: bytes, source: str = "data") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(arrays, metadata) of safetensors bytes; TensorFileError naming `source` if malformed."""
    data = bytes(data)
    try:
        arrays = safetensors.numpy.load(data)
        meta = _metadata(data)
    except Exception as e:  # safetensors raises its own error types and ValueErrors
        raise TensorFileError(
            f"{source}: not valid safetensors data ({type(e).__name__}: {e})"
        ) from None
    return arrays, meta


def _metadata(data: bytes) -> dict[str, str]:
    """The `__metadata__` map of a safetensors blob (its JSON header; no code is run)."""
    if len(data) < 8:
        raise ValueError("shorter than the safetensors header")
    n = int.from_bytes(data[:8], "little")
    if n > len(data) - 8:
        raise ValueError("header length beyond the end of the data")
    meta = json.loads(data[8 : 8 + n]).get("__metadata__") or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise ValueError("metadata is not a map of strings")
    return dict(meta)


def save(path: str | Path, kind: str, arrays: Mapping[str, Any], meta: Mapping[str, str]) -> Path:
    """Write a `kind` file (one of FORMATS) atomically; returns the path."""
    if kind not in FORMATS:
        raise ValueError(f"unknown tensor file kind {kind!r}; known: {sorted(FORMATS)}")
    stamped = {**meta, FORMAT_KEY: f"{kind}/{FORMATS[kind]}"}
    return atomic_write_bytes(Path(path), dumps(arrays, stamped))


def load(path: str | Path, kind: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a `kind` file written by `save` (this layout version only)."""
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: file not found")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise TensorFileError(f"{path}: cannot read ({e})") from None
    arrays, meta = loads(data, str(path))
    _check_kind(path, meta, kind)
    return arrays, meta


def load_meta(path: str | Path, kind: str) -> dict[str, str]:
    """The metadata of a `kind` file, reading only its header (not the tensors)."""
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: file not found")
    try:
        with path.open("rb") as f:
            head = f.read(8)
            n = int.from_bytes(head, "little") if len(head) == 8 else 0
            meta = _metadata(head + f.read(n))
    except (OSError, ValueError) as e:
        raise TensorFileError(f"{path}: not a valid safetensors file ({e})") from None
    _check_kind(path, meta, kind)
    return meta


def _check_kind(path: Path, meta: dict[str, str], kind: str) -> None:
    want = f"{kind}/{FORMATS[kind]}"
    got = meta.get(FORMAT_KEY)
    if got != want:
        held = f"a {got!r} file" if got else "a file of an older sguide layout (no format stamp)"
        raise TensorFileError(
            f"{path}: expected a {want!r} file but it is {held}; it cannot be read by this version "
            "(move it away to start afresh)"
        )
