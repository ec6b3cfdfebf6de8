"""Two evaluations on the goals both reached: their time to goal, path length and clearance.

    python scripts/compare_episodes.py A.jsonl B.jsonl

A and B are `sguide eval --episodes-out` files of the same episodes (the same goals file,
or the same worlds, --episodes and --seed); episodes are matched by world and index, and
must have the same start, heading and goal. Prints, for A and B, the figures of
`EvalResult.drive` over the episodes both reached, then one JSON line: {"both_reached",
"only_a", "only_b", "episodes", "a": {...}, "b": {...}}.
"""

from __future__ import annotations

import argparse
import json
import sys

from sguide.common.evaluate import Episode, from_episodes


def read_lines(path: str) -> dict[tuple[str, int], Episode]:
    episodes = {}
    with open(path) as f:
        for n, text in enumerate(f, 1):
            try:
                world, index, episode = Episode.from_line(json.loads(text))
            except (ValueError, KeyError, TypeError, IndexError) as e:
                raise SystemExit(f"{path}:{n}: not an --episodes-out line ({e!r})") from None
            episodes[world, index] = episode
    return episodes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="an --episodes-out file")
    ap.add_argument("b", help="an --episodes-out file of the same episodes")
    args = ap.parse_args()
    a, b = read_lines(args.a), read_lines(args.b)
    if set(a) != set(b):
        print(f"{args.a} and {args.b} hold different episodes", file=sys.stderr)
        return 2
    for key in a:
        x, y = a[key], b[key]
        if (x.start, x.yaw, x.goal) != (y.start, y.yaw, y.goal):
            print(f"episode {key}: another start, heading or goal in {args.b}", file=sys.stderr)
            return 2
    reached_a = {k for k in a if a[k].event == "reach"}
    reached_b = {k for k in b if b[k].event == "reach"}
    both = sorted(reached_a & reached_b)
    summary: dict = {
        "both_reached": len(both),
        "only_a": len(reached_a - reached_b),
        "only_b": len(reached_b - reached_a),
        "episodes": len(a),
    }
    for name, episodes, path in (("a", a, args.a), ("b", b, args.b)):
        drive = from_episodes([episodes[k] for k in both]).drive() if both else {}
        print(f"{name} ({path}): " + ", ".join(f"{k} {v:.3f}" for k, v in drive.items()))
        summary[name] = drive
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
