"""Policies shipped with sguide: `--policy NAME` takes one by name wherever a policy file goes.

Each shipped policy is `<name>.safetensors` (a policy file, common/policy_file.py) beside its
model card `<name>.md`: prose for people, and one fenced ```toml block that the code reads —
the file's sha256, the command and commit that trained it, its sensor and observation
layout, its action bounds and its evaluation table. `shipped_policy(name)` refuses a file
whose hash is not its card's, naming both, so a card never describes other weights.
"""

from __future__ import annotations

import hashlib
import re
import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

POLICIES_DIR = Path(__file__).resolve().parent
_CARD_BLOCK = re.compile(r"^```toml\n(.*?)^```", re.S | re.M)


class ShippedPolicyError(ValueError):
    """A shipped policy that is missing, or whose file does not match its card."""


def shipped_names() -> list[str]:
    """The names of the shipped policies (a card and a file each)."""
    return sorted(
        p.stem for p in POLICIES_DIR.glob("*.md") if p.with_suffix(".safetensors").is_file()
    )


def card_path(name: str) -> Path:
    return POLICIES_DIR / f"{name}.md"


def read_card(name: str) -> dict[str, Any]:
    """The machine-readable part of policy `name`'s model card (its ```toml block)."""
    path = card_path(name)
    if not path.is_file():
        raise ShippedPolicyError(f"{path}: no model card for shipped policy {name!r}")
    match = _CARD_BLOCK.search(path.read_text())
    if match is None:
        raise ShippedPolicyError(f"{path}: the model card has no ```toml block")
    try:
        return tomllib.loads(match.group(1))
    except tomllib.TOMLDecodeError as e:
        raise ShippedPolicyError(f"{path}: the card's toml block is not valid TOML: {e}") from None


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def shipped_policy(name: str) -> Path:
    """The file of shipped policy `name`, checked against its card's sha256."""
    path = POLICIES_DIR / f"{name}.safetensors"
    if not path.is_file():
        raise ShippedPolicyError(
            f"shipped policy {name!r}: {path} is missing (shipped: {', '.join(shipped_names())})"
        )
    card = read_card(name)
    digest = file_sha256(path)
    if card.get("sha256") != digest:
        raise ShippedPolicyError(
            f"shipped policy {name!r}: {path} has sha256 {digest}, but its model card "
            f"{card_path(name)} says {card.get('sha256')!r}: the file is not the one the card "
            "describes"
        )
    return path


def resolve_policy(text: str | Path) -> Path:
    """`text` as a policy file: an existing path as it is, else a shipped policy's name."""
    path = Path(text)
    if path.exists() or str(text) not in shipped_names():
        return path
    return shipped_policy(str(text))
