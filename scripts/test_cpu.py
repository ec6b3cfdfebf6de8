"""Sum a `SGUIDE_TEST_CPU=FILE make test` record: total wall and CPU seconds, and the tests
that took the most CPU (their own process and the children they reaped).

    python scripts/test_cpu.py FILE [--top 25] [--durations tests/durations.json]

`--durations`: write each test's wall and CPU seconds (rounded) where tests/conftest.py
reads them to group the slow tests over their workers.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("file", type=Path)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--durations", type=Path, help="write {test: [wall, CPU s]} here (JSON)")
    args = p.parse_args()
    rows = [json.loads(line) for line in args.file.read_text().splitlines() if line.strip()]
    cpu, wall = sum(r["cpu_s"] for r in rows), sum(r["wall_s"] for r in rows)
    print(f"{len(rows)} tests: {cpu:.0f} CPU-s, {wall:.0f} s of test wall time summed")
    for r in sorted(rows, key=lambda r: -r["cpu_s"])[: args.top]:
        print(f"{r['cpu_s']:8.1f} CPU-s {r['wall_s']:8.1f} s  {r['test']}")
    if args.durations:
        # Only the tests worth balancing: a second or more (conftest counts a missing one 1 s).
        times = {
            r["test"]: [round(r["wall_s"], 1), round(r["cpu_s"], 1)]
            for r in rows
            if r["wall_s"] >= 1.0
        }
        lines = ",\n".join(f"{json.dumps(t)}: {json.dumps(v)}" for t, v in sorted(times.items()))
        args.durations.write_text("{\n" + lines + "\n}\n")  # one test a line: a record diffs
        print(f"wrote {len(times)} tests' wall and CPU seconds to {args.durations}")


if __name__ == "__main__":
    main()
