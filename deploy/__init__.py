"""Deployment files shipped as package data: the supervisord template, systemd units and
Zenoh router configs. `sguide.deploy.path(name)` finds one in a checkout or an installed wheel."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent


def path(name: str) -> Path:
    """The shipped deployment file `name` (e.g. ``supervisord.conf.template``)."""
    p = ROOT / name
    if not p.exists():
        raise FileNotFoundError(f"deployment file {name!r} is not shipped in {ROOT}")
    return p
