"""Learner checkpoints: one safetensors file of named tensors plus string metadata.

Written atomically (temp file in the same directory, fsync, os.replace, then fsync of
the directory) so a crash mid-write leaves the previous checkpoint intact. Nothing is
unpickled on load.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from sguide.common.atomic import atomic_write_bytes


class CheckpointError(RuntimeError):
    """A checkpoint that is missing, unreadable or malformed; the message names the file."""


def save_checkpoint(
    path: str | Path, tensors: dict[str, torch.Tensor | np.ndarray], meta: dict[str, str]
) -> Path:
    """Write `tensors` and `meta` to `path` atomically; returns the path."""
    path = Path(path)
    bad_meta = [k for k, v in meta.items() if not isinstance(k, str) or not isinstance(v, str)]
    if bad_meta:
        raise TypeError(
            f"save_checkpoint({path}): metadata keys and values must be str: {bad_meta}"
        )
    out: dict[str, torch.Tensor] = {}
    for name, value in tensors.items():
        t = torch.from_numpy(np.asarray(value)) if isinstance(value, np.ndarray) else value
        if not isinstance(t, torch.Tensor):
            raise TypeError(
                f"save_checkpoint({path}): {name!r} is a {type(value).__name__}, not a tensor"
            )
        out[name] = t.detach().cpu().contiguous()
    return atomic_write_bytes(path, st_save(out, metadata=dict(meta)))


def load_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Read a checkpoint written by `save_checkpoint`: (tensors, metadata)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: file not found")
    try:
        data = path.read_bytes()
        tensors = st_load(data)
        meta = _read_metadata(data)
    except (SafetensorError, ValueError, OSError) as e:
        raise CheckpointError(f"checkpoint {path}: not a readable safetensors file ({e})") from None
    return tensors, meta


def _read_metadata(data: bytes) -> dict[str, str]:
    """The `__metadata__` of a safetensors blob (its JSON header; no code is run)."""
    import json

    if len(data) < 8:
        raise ValueError("file shorter than the safetensors header")
    n = int.from_bytes(data[:8], "little")
    if n > len(data) - 8:
        raise ValueError("header length beyond the end of the file")
    header = json.loads(data[8 : 8 + n])
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise ValueError("metadata is not a map of strings")
    return dict(meta)
