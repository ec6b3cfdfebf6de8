"""`sguide bench learner`: learner updates per second, fused vs plain eager on one core, or
on a GPU against the CPU default.

A "full update" here is what the learner does per DDPG step, with the switch's share
amortised: a critic step (TD loss at the executed action, importance-weighted), an
actor step, the soft target updates, and, once every `--switch-every` DDPG updates,
one REINFORCE switch step plus the b(x)/b^c regression on `--decisions` switch decisions
(one 200-step episode has 40). Laser observations (dim 124), default config, one torch
thread. The reference is the plain eager engine (autograd, torch.optim.Adam) on the
same data in the same run; each figure is the median over `--repeats` alternating runs.
`--set SECTION.KEY=VALUE` changes the config (e.g. ddpg.hidden=256, what `--world random`
trains). The last line is one JSON object: updates_per_s, plain_updates_per_s, speedup,
batch, hidden, device ("cpu"), engine ("fused").

`--device cuda` (or auto on a machine with a GPU): the plain engine on the GPU (the fused
one is CPU-only) against the CPU default, the fused engine on one core, in the same run.
Each update copies its numpy batch to the GPU and reads its priorities and losses back,
as the learner service does. JSON: updates_per_s (GPU), cpu_updates_per_s, speedup,
batch, hidden, device (e.g. "cuda:0"), engine ("plain"), gpu (its name).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from sguide.common.config import PRESETS, ConfigError, load_config, preset_overrides
from sguide.common.sim import layout_for
from sguide.common.types import SampledBatch, SwitchEpisode, TransitionBatch
from sguide.services.learner.learner import Learner, resolve_device


def _batches(rng: np.random.Generator, n: int, b: int, dim: int) -> list[SampledBatch]:
    out = []
    for _ in range(n):
        done = (rng.random(b) < 0.05).astype(np.float32)
        t = TransitionBatch(
            obs=rng.uniform(-0.5, 0.5, (b, dim)).astype(np.float32),
            action=np.stack([rng.uniform(0.05, 0.5, b), rng.uniform(-1.0, 1.0, b)], 1).astype(
                np.float32
            ),
            reward=rng.normal(0.0, 0.1, b).astype(np.float32),
            next_obs=rng.uniform(-0.5, 0.5, (b, dim)).astype(np.float32),
            done=done,
            discount=np.float32(0.99**3) * (1 - done),
            controller=rng.integers(0, 3, b).astype(np.int8),
        )
        out.append(
            SampledBatch(t, np.arange(b), np.arange(b), rng.uniform(0.3, 1.0, b).astype(np.float32))
        )
    return out


def _episodes(rng: np.random.Generator, n: int, decisions: int, dim: int) -> list[SwitchEpisode]:
    return [
        SwitchEpisode(
            obs=rng.uniform(-0.5, 0.5, (decisions, dim)).astype(np.float32),
            decision=rng.integers(0, 3, decisions).astype(np.int8),
            ret=np.full(decisions, rng.normal(0.0, 3.0), dtype=np.float32),
            episode_return=0.0,
            event="timeout",
        )
        for _ in range(n)
    ]


def _run(
    learner: Learner, batches, episodes, switch_every: int, updates: int | None, seconds: float
) -> tuple[float, float]:
    """(full updates per wall second, per CPU second of this process) over `updates`
    updates, or for about `seconds`. CPU time shows what other load on the machine hides."""
    done, k = 0, 0
    start, cpu_start = time.perf_counter(), time.process_time()
    while True:
        learner.update(batches[done % len(batches)])
        done += 1
        if done % switch_every == 0:
            learner.update_switch([episodes[k % len(episodes)]])
            k += 1
        if updates is not None:
            if done >= updates:
                break
        elif done % switch_every == 0 and time.perf_counter() - start >= seconds:
            break
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    return done / wall, done / max(cpu, 1e-9)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="sguide bench learner",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, default=1.0, help="Seconds per timed run (default 1).")
    p.add_argument(
        "--updates", type=int, default=None, help="Updates per timed run instead of --seconds."
    )
    p.add_argument(
        "--repeats", type=int, default=5, help="Timed runs per engine; the median is reported."
    )
    p.add_argument(
        "--batch", type=int, default=32, help="Transitions per DDPG update (default 32)."
    )
    p.add_argument(
        "--switch-every", type=int, default=5, help="DDPG updates per switch update (default 5)."
    )
    p.add_argument(
        "--decisions", type=int, default=40, help="Switch decisions per switch update (default 40)."
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--device",
        default="auto",
        help="auto | cpu | cuda | cuda:N (learner.device; default auto: cuda if torch sees a GPU)",
    )
    p.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="the update of a named configuration (paper: one critic, an actor step every update)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override after --preset, e.g. ddpg.hidden=256 (the --world random size)",
    )
    args = p.parse_args(argv)
    if (
        args.seconds <= 0
        or args.repeats < 1
        or args.batch < 1
        or args.switch_every < 1
        or args.decisions < 1
    ):
        p.error("--seconds, --repeats, --batch, --switch-every and --decisions must be positive")
    if args.updates is not None and args.updates < 1:
        p.error("--updates must be positive")
    try:
        device = resolve_device(args.device, "--device", args.batch)
    except ConfigError as e:
        p.error(str(e))

    try:
        cfg = load_config(None, preset_overrides(args.preset) + args.overrides)
    except ConfigError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    cfg.ddpg.batch_size = args.batch
    layout = layout_for(cfg.sim, "stage")  # the laser network, as the config shapes it
    rng = np.random.default_rng(args.seed)
    batches = _batches(rng, 64, args.batch, layout.dim)
    episodes = _episodes(rng, 16, args.decisions, layout.dim)
    print(f"learner bench: laser obs dim {layout.dim}, batch {args.batch}, 1 torch thread, "
          f"switch update ({args.decisions} decisions) every {args.switch_every} DDPG updates, "
          f"on {device}")  # fmt: skip
    # name -> (engine, device); the first is the one measured, the second its reference
    setups = (
        {"fused": ("fused", "cpu"), "plain": ("plain", "cpu")}
        if device.type == "cpu"
        else {"gpu": ("plain", str(device)), "cpu": ("fused", "cpu")}
    )
    learners = {
        name: Learner(layout, cfg, args.seed, impl=impl, device=dev)
        for name, (impl, dev) in setups.items()
    }
    for learner in learners.values():  # warm-up: allocation, first-call dispatch
        _ = _run(learner, batches, episodes, args.switch_every, 50, 0.0)
    rates: dict[str, list[float]] = {impl: [] for impl in learners}
    cpu_rates: dict[str, list[float]] = {impl: [] for impl in learners}
    for r in range(args.repeats):  # alternate engines so that load changes hit both alike
        for impl, learner in learners.items():
            rate, cpu_rate = _run(
                learner, batches, episodes, args.switch_every, args.updates, args.seconds
            )
            rates[impl].append(rate)
            cpu_rates[impl].append(cpu_rate)
            print(
                f"  run {r + 1}/{args.repeats} {impl:5s}: {rate:8.1f} full updates/s"
                f" ({cpu_rate:.1f} per CPU-second)"
            )
    if device.type != "cpu":
        return _report_gpu(device, rates, args.batch, cfg.ddpg.hidden)
    fused, plain = statistics.median(rates["fused"]), statistics.median(rates["plain"])
    cpu_f, cpu_p = statistics.median(cpu_rates["fused"]), statistics.median(cpu_rates["plain"])
    print(
        f"median per CPU-second: fused {cpu_f:.1f}, plain {cpu_p:.1f}, ratio {cpu_f / cpu_p:.2f}x"
    )
    print(f"median: fused {fused:.1f}/s, plain eager {plain:.1f}/s, speedup {fused / plain:.2f}x")
    print(
        json.dumps(
            {
                "updates_per_s": round(fused, 1),
                "plain_updates_per_s": round(plain, 1),
                "speedup": round(fused / plain, 3),
                "batch": args.batch,
                "hidden": cfg.ddpg.hidden,
                "device": str(device),
                "engine": "fused",
            }
        )
    )
    return 0


def _report_gpu(
    device: torch.device, rates: dict[str, list[float]], batch: int, hidden: int
) -> int:
    """The GPU run's summary and JSON line (the plain engine there, the fused one on a core)."""
    gpu, cpu = statistics.median(rates["gpu"]), statistics.median(rates["cpu"])
    name = torch.cuda.get_device_name(device)
    print(f"median: {device} ({name}) plain {gpu:.1f}/s, cpu fused {cpu:.1f}/s, {gpu / cpu:.2f}x")
    print(
        json.dumps(
            {
                "updates_per_s": round(gpu, 1),
                "cpu_updates_per_s": round(cpu, 1),
                "speedup": round(gpu / cpu, 3),
                "batch": batch,
                "hidden": hidden,
                "device": str(device),
                "engine": "plain",
                "gpu": name,
            }
        )
    )
    return 0
