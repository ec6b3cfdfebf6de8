"""`sguide bench NAME [options]`."""

from __future__ import annotations

import importlib
import sys

from sguide.bench import NAMES


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: sguide bench NAME [options]\n\nbenchmarks: " + ", ".join(NAMES))
        print("Each prints progress lines and, last, one JSON object with its figures.")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in NAMES:
        print(
            f"sguide bench: unknown benchmark {name!r}; choose from {', '.join(NAMES)}",
            file=sys.stderr,
        )
        return 2
    module = importlib.import_module(f"sguide.bench.{name.replace('-', '_')}")
    return int(module.main(rest) or 0)
