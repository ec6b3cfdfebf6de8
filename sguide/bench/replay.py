"""`sguide bench replay`: sample + update-priorities throughput of the replay tables.

Each buffer is filled to capacity with 124-dim observation transitions at random
priorities (not timed), then timed in a loop of: sample one batch, update the batch's
priorities to fresh random values. Implementations: our rank table, our proportional
table, cpprb's PrioritizedReplayBuffer (proportional, C++ sum tree) and TorchRL's
PrioritizedReplayBuffer over a LazyTensorStorage (its standard prioritized buffer).
The buffers take turns, `--repeats` rounds of `--seconds` each, so machine noise hits
all of them alike; the figures are the medians over rounds.

cpprb and TorchRL are the `bench` extra (`pip install cpprb torchrl`). One that is
missing or fails to build (TorchRL's prioritized sampler needs its C++ extension built
for the installed torch) is reported as null. The last line is one JSON object:
{"rank_batches_per_s", "proportional_batches_per_s", "cpprb_batches_per_s",
"torchrl_batches_per_s", "ratio_to_cpprb" (rank / cpprb), "capacity", "batch"}.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np

from sguide.common.types import TransitionBatch

IMPLEMENTATIONS = ("rank", "proportional", "cpprb", "torchrl")
FILL_CHUNK = 10_000
Step = Callable[[np.random.Generator], None]


def _chunks(capacity: int, obs_dim: int, rng: np.random.Generator):
    """Transitions in chunks up to capacity, with random priorities."""
    for start in range(0, capacity, FILL_CHUNK):
        n = min(FILL_CHUNK, capacity - start)
        obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
        done = (rng.random(n) < 0.01).astype(np.float32)
        yield (
            TransitionBatch(
                obs=obs,
                action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
                reward=rng.standard_normal(n, dtype=np.float32),
                next_obs=obs + np.float32(0.01),
                done=done,
                discount=np.float32(0.99**3) * (1 - done),
                controller=rng.integers(0, 3, n).astype(np.int8),
            ),
            rng.random(n),
        )


def _ours(kind: str, capacity: int, obs_dim: int, batch: int, rng: np.random.Generator) -> Step:
    from sguide.services.replay.table import ProportionalTable, RankTable

    table = RankTable(capacity, obs_dim) if kind == "rank" else ProportionalTable(capacity, obs_dim)
    for chunk, priorities in _chunks(capacity, obs_dim, rng):
        table.insert(chunk, priorities)
    if isinstance(table, RankTable):
        table.resort()  # the first sort after filling is fill cost

    def step(rng: np.random.Generator) -> None:
        s = table.sample(batch, rng)
        table.update_priorities(s.indices, s.keys, rng.random(batch))

    return step


def _cpprb(capacity: int, obs_dim: int, batch: int, rng: np.random.Generator) -> Step:
    from cpprb import PrioritizedReplayBuffer

    buffer = PrioritizedReplayBuffer(
        capacity,
        {
            "obs": {"shape": obs_dim},
            "act": {"shape": 2},
            "rew": {},
            "next_obs": {"shape": obs_dim},
            "done": {},
            "discount": {},
            "controller": {"dtype": np.int8},
        },
        alpha=0.6,
    )
    for c, priorities in _chunks(capacity, obs_dim, rng):
        buffer.add(
            obs=c.obs,
            act=c.action,
            rew=c.reward,
            next_obs=c.next_obs,
            done=c.done,
            discount=c.discount,
            controller=c.controller,
            priorities=priorities,
        )

    def step(rng: np.random.Generator) -> None:
        s = buffer.sample(batch, beta=0.4)
        buffer.update_priorities(s["indexes"], rng.random(batch))

    return step


def _torchrl(capacity: int, obs_dim: int, batch: int, rng: np.random.Generator) -> Step:
    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, PrioritizedReplayBuffer

    buffer = PrioritizedReplayBuffer(
        alpha=0.6, beta=0.4, storage=LazyTensorStorage(capacity), batch_size=batch
    )
    for c, priorities in _chunks(capacity, obs_dim, rng):
        td = TensorDict(
            {name: torch.from_numpy(np.asarray(v)) for name, v in c._asdict().items()},
            batch_size=[c.size],
        )
        index = buffer.extend(td)
        buffer.update_priority(index, torch.from_numpy(priorities.astype(np.float32)))

    def step(rng: np.random.Generator) -> None:
        _, info = buffer.sample(return_info=True)
        buffer.update_priority(info["index"], torch.from_numpy(rng.random(batch, dtype=np.float32)))

    return step


def _build(name: str, capacity: int, obs_dim: int, batch: int, seed: int) -> Step | None:
    rng = np.random.default_rng(seed)
    try:
        if name in ("rank", "proportional"):
            return _ours(name, capacity, obs_dim, batch, rng)
        if name == "cpprb":
            return _cpprb(capacity, obs_dim, batch, rng)
        return _torchrl(capacity, obs_dim, batch, rng)
    except ImportError as e:
        print(
            f"{name}: not installed ({e}); reported as null. Install the bench extra: pip install cpprb torchrl"
        )
    except RuntimeError as e:
        print(f"{name}: unavailable ({str(e).splitlines()[0]}); reported as null")
    return None


def _rate(step: Step, seconds: float, rng: np.random.Generator) -> float:
    """Batches per second of `step` over about `seconds`."""
    for _ in range(20):  # warm caches and any lazy initialisation
        step(rng)
    n = 0
    start = time.perf_counter()
    while True:
        step(rng)
        n += 1
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            return n / elapsed


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="sguide bench replay", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument(
        "--capacity", type=int, default=1_000_000, help="transitions in each buffer"
    )
    parser.add_argument("--batch", type=int, default=32, help="transitions per sample")
    parser.add_argument(
        "--seconds", type=float, default=0.5, help="timed seconds per buffer per round"
    )
    parser.add_argument("--repeats", type=int, default=9, help="rounds; figures are medians")
    parser.add_argument("--obs-dim", type=int, default=124, help="observation size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--only",
        default=",".join(IMPLEMENTATIONS),
        help=f"comma-separated subset of {','.join(IMPLEMENTATIONS)}; the rest are null",
    )
    args = parser.parse_args(argv)
    chosen = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = sorted(set(chosen) - set(IMPLEMENTATIONS))
    if unknown:
        parser.error(
            f"--only: unknown implementation(s) {', '.join(unknown)}; choose from {', '.join(IMPLEMENTATIONS)}"
        )
    if args.capacity < args.batch or args.batch <= 0 or args.seconds <= 0 or args.repeats <= 0:
        parser.error("need capacity >= batch > 0, seconds > 0 and repeats > 0")

    try:
        import torch

        torch.set_num_threads(1)  # one thread for every implementation
    except ImportError:
        pass

    print(
        f"replay bench: capacity {args.capacity}, batch {args.batch}, obs dim {args.obs_dim}, "
        f"{args.repeats} rounds of {args.seconds:g} s per buffer; step = sample + update_priorities"
    )
    steps: dict[str, Step] = {}
    for name in chosen:
        t0 = time.perf_counter()
        step = _build(name, args.capacity, args.obs_dim, args.batch, args.seed)
        if step is not None:
            steps[name] = step
            print(f"{name}: filled in {time.perf_counter() - t0:.1f} s (not timed)")

    rates: dict[str, list[float]] = {name: [] for name in steps}
    rng = np.random.default_rng(args.seed + 1)
    for round_ in range(args.repeats):
        order = (
            list(steps)[round_ % max(1, len(steps)) :] + list(steps)[: round_ % max(1, len(steps))]
        )
        for name in order:
            rates[name].append(_rate(steps[name], args.seconds, rng))
        print(f"round {round_ + 1}: " + ", ".join(f"{n} {rates[n][-1]:,.0f}/s" for n in steps))

    median = {
        name: statistics.median(rates[name]) if name in rates else None for name in IMPLEMENTATIONS
    }
    for name, value in median.items():
        print(
            f"{name:>12}: "
            + (f"{value:,.0f} batches/s (median)" if value is not None else "not measured")
        )
    ratio = None
    if median["rank"] is not None and median["cpprb"]:
        ratio = median["rank"] / median["cpprb"]
        print(f"rank / cpprb = {ratio:.2f}")
    print(
        json.dumps(
            {
                "rank_batches_per_s": median["rank"],
                "proportional_batches_per_s": median["proportional"],
                "cpprb_batches_per_s": median["cpprb"],
                "torchrl_batches_per_s": median["torchrl"],
                "ratio_to_cpprb": ratio,
                "capacity": args.capacity,
                "batch": args.batch,
            }
        )
    )
    return 0
