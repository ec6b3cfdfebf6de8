"""Safetensors I/O, in one place: named arrays plus string metadata, as bytes or as files.

Every file the project writes with tensors in it (policy files, learner and replay
checkpoints, the in-process trainer's state) and the weights inside a network message go
through here. Files are written atomically (temp file, fsync, rename, fsync of the folder:
`common.atomic`), so a crash mid-write leaves the previous file intact. Reading never
unpickles or evaluates anything: safetensors is a JSON header and raw little-endian bytes.

A file records what it is in its metadata (``sguide_format = "<kind>/<version>"``);
`load(path, kind)` refuses a file of another kind or an older layout with an error that
names the file and what it holds, so a checkpoint is never half-read.

Files are streamed, not built in memory: `save` writes each array in slices of
`CHUNK_BYTES` (a replay checkpoint of a depth world is several GB, and its arrays are
strided views of the table), and `load` maps large arrays from the file (copy-on-write)
instead of reading them whole. Network blobs (`dumps`, `loads`) are small; they are parsed
by the safetensors library, which also checks every file before `load` maps it.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import safetensors
import safetensors.numpy

from sguide.common.atomic import atomic_write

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


# numpy dtype <-> the safetensors dtype code of the header
DTYPE_CODES = {
    np.dtype(np.bool_): "BOOL",
    np.dtype(np.uint8): "U8",
    np.dtype(np.int8): "I8",
    np.dtype(np.uint16): "U16",
    np.dtype(np.int16): "I16",
    np.dtype(np.float16): "F16",
    np.dtype(np.uint32): "U32",
    np.dtype(np.int32): "I32",
    np.dtype(np.float32): "F32",
    np.dtype(np.uint64): "U64",
    np.dtype(np.int64): "I64",
    np.dtype(np.float64): "F64",
}
CODE_DTYPES = {code: dtype for dtype, code in DTYPE_CODES.items()}
CHUNK_BYTES = 64 << 20  # bytes of an array written (or copied to be written) at a time
MAP_BYTES = 1 << 20  # arrays at least this big are mapped from the file by `load`


def _as_array(name: str, value: Any) -> np.ndarray:
    """`value` as a little-endian numpy array of a dtype safetensors has (not made contiguous:
    `_write_array` copies slices of a strided view, never the whole)."""
    if hasattr(value, "detach"):  # a torch tensor, without importing torch here
        value = value.detach().cpu().numpy()
    if isinstance(value, np.generic):
        value = np.asarray(value)
    if not isinstance(value, np.ndarray):
        raise TypeError(f"tensor {name!r}: {type(value).__name__} is not an array")
    if value.dtype.byteorder == ">":
        value = value.astype(value.dtype.newbyteorder("<"))
    if value.dtype not in DTYPE_CODES:
        raise TypeError(f"tensor {name!r}: dtype {value.dtype} has no safetensors code")
    return value


def _write(f: BinaryIO, arrays: Mapping[str, Any], meta: Mapping[str, str] | None) -> None:
    """Stream `arrays` and `meta` to `f` in the safetensors layout: the header's length (8
    bytes, little-endian), the JSON header (each tensor's dtype, shape and byte range;
    `__metadata__`), padded to 8 bytes, then the tensors' bytes in that order (widest
    dtypes first, so every tensor starts aligned to its item size)."""
    bad = [k for k, v in (meta or {}).items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad:
        raise TypeError(f"metadata keys and values must be str: {bad}")
    items = sorted(
        ((str(k), _as_array(str(k), v)) for k, v in arrays.items()),
        key=lambda kv: (-kv[1].dtype.itemsize, kv[0]),
    )
    header: dict[str, Any] = {"__metadata__": dict(meta)} if meta else {}
    offset = 0
    for name, a in items:
        end = offset + a.size * a.dtype.itemsize
        header[name] = {
            "dtype": DTYPE_CODES[a.dtype],
            "shape": list(a.shape),
            "data_offsets": [offset, end],
        }
        offset = end
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    f.write(len(blob).to_bytes(8, "little"))
    f.write(blob)
    for _, a in items:
        _write_array(f, a)


def _write_array(f: BinaryIO, a: np.ndarray) -> None:
    if a.ndim == 0 or a.flags.c_contiguous:
        f.write(np.ascontiguousarray(a).reshape(-1).view(np.uint8).data)
        return
    rows = max(1, CHUNK_BYTES // max(1, a[0].nbytes))
    for i in range(0, a.shape[0], rows):
        f.write(np.ascontiguousarray(a[i : i + rows]).reshape(-1).view(np.uint8).data)


def dumps(arrays: Mapping[str, Any], meta: Mapping[str, str] | None = None) -> bytes:
    """Safetensors bytes of `arrays` (numpy arrays or torch tensors) with string `meta`."""
    buf = io.BytesIO()
    _write(buf, arrays, meta)
    return buf.getvalue()


def loads(data: bytes, source: str = "data") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(arrays, metadata) of safetensors bytes; TensorFileError naming `source` if malformed."""
    data = bytes(data)
    try:
        arrays = safetensors.numpy.load(data)
        meta = _meta_of(_header(data))
    except Exception as e:  # safetensors raises its own error types and ValueErrors
        raise TensorFileError(
            f"{source}: not valid safetensors data ({type(e).__name__}: {e})"
        ) from None
    return arrays, meta


def _header(data: bytes) -> dict[str, Any]:
    """The JSON header at the start of safetensors bytes (at least the header's bytes)."""
    if len(data) < 8:
        raise ValueError("shorter than the safetensors header")
    n = int.from_bytes(data[:8], "little")
    if n > len(data) - 8:
        raise ValueError("header length beyond the end of the data")
    return json.loads(data[8 : 8 + n])


def _meta_of(header: dict[str, Any]) -> dict[str, str]:
    """The `__metadata__` map of a safetensors header (plain JSON: no code is run)."""
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise ValueError("metadata is not a map of strings")
    return dict(meta)


def _file_header(path: Path) -> tuple[int, dict[str, Any]]:
    """(where the tensor data starts, the JSON header) of a safetensors file, reading only
    the header."""
    with path.open("rb") as f:
        head = f.read(8)
        n = int.from_bytes(head, "little") if len(head) == 8 else 0
        return 8 + n, _header(head + f.read(n))


def save(path: str | Path, kind: str, arrays: Mapping[str, Any], meta: Mapping[str, str]) -> Path:
    """Write a `kind` file (one of FORMATS) atomically, streamed; returns the path."""
    if kind not in FORMATS:
        raise ValueError(f"unknown tensor file kind {kind!r}; known: {sorted(FORMATS)}")
    stamped = {**meta, FORMAT_KEY: f"{kind}/{FORMATS[kind]}"}
    # A bad array raises inside the write: atomic_write removes the temp file, the previous
    # file stays as it was.
    return atomic_write(Path(path), lambda f: _write(f, arrays, stamped))


def load(path: str | Path, kind: str) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Read a `kind` file written by `save` (this layout version only). Arrays of
    `MAP_BYTES` or more are copy-on-write maps of the file: writable, paged in as read,
    and never written back."""
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: file not found")
    try:
        with safetensors.safe_open(str(path), framework="numpy"):  # validates the whole layout
            pass
        data_start, header = _file_header(path)
        meta = _meta_of(header)
    except OSError as e:
        raise TensorFileError(f"{path}: cannot read ({e})") from None
    except Exception as e:  # safetensors raises its own error types
        raise TensorFileError(
            f"{path}: not valid safetensors data ({type(e).__name__}: {e})"
        ) from None
    _check_kind(path, meta, kind)
    arrays = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype, shape = CODE_DTYPES.get(info["dtype"]), tuple(info["shape"])
        if dtype is None:
            raise TensorFileError(
                f"{path}: tensor {name!r} has dtype {info['dtype']}, not read here"
            )
        start = data_start + int(info["data_offsets"][0])
        count = math.prod(shape)
        if count * dtype.itemsize >= MAP_BYTES:
            arrays[name] = np.memmap(path, dtype=dtype, mode="c", offset=start, shape=shape)
        else:
            arrays[name] = np.fromfile(path, dtype=dtype, count=count, offset=start).reshape(shape)
    return arrays, meta


def load_meta(path: str | Path, kind: str) -> dict[str, str]:
    """The metadata of a `kind` file, reading only its header (not the tensors)."""
    path = Path(path)
    if not path.is_file():
        raise TensorFileError(f"{path}: file not found")
    try:
        meta = _meta_of(_file_header(path)[1])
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
