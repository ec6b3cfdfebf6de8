"""Rerun and pyarrow, imported on first use.

Importing them costs a process ~0.6 s of CPU. A service whose view is off (viz.sink = off: a
replay or learner beside a remote viewer, the test stacks, `sguide eval`) never touches
them, so the viz modules name them through these stand-ins, which import the real module
at the first attribute read and then keep each attribute read (one dict look-up after).
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any


class LazyModule:
    """Module `name`, imported when an attribute is first read."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._module: ModuleType | None = None

    def __getattr__(self, attr: str) -> Any:  # only for attributes not yet kept
        if self._module is None:
            self._module = importlib.import_module(self._name)
        value = getattr(self._module, attr)
        setattr(self, attr, value)
        return value


rr = LazyModule("rerun")
rrb = LazyModule("rerun.blueprint")
pa = LazyModule("pyarrow")
