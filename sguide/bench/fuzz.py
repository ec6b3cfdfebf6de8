"""`sguide bench fuzz`: mutated messages on every key a service subscribes to or answers.

Runs the real stack (router, replay, learner, evaluator, `--actors` actors under supervisord,
as `sguide up` does, on a free loopback port, viz off), waits until the learner updates, then
sends `--messages` mutated messages on each key in turn: transitions and episodes (of an
actor id no real actor has), priorities, sample queries (a `get` with the mutated payload),
weights and the limiter. Each is built from a valid message by a seeded `Mutator`
(truncated, bit-flipped, wrong types, wrong schema version, huge declared sizes, NaN/inf,
wrong shapes, missing fields, wrong kind, empty, random bytes) and first decoded here with
the project's own decoder: a mutation that still decodes is valid, counted apart and not
sent. Every one sent must show in the reject counters of every service that receives it
(the replay's and learner's ``rejected``, the actors' and evaluator's
``weights_rejected``, the actors' ``limiter_rejected``, from their stats). The latest-only
subscribers (weights: a ring of 16, limiter: 64, services/actor/transport.py) get at most
half their ring of uncounted messages at a time, so none is overwritten unseen; the queued
ones at most `WINDOW_QUEUED`.

The last line is one JSON object: ``{"sent", "rejected", "crashes", "services_alive",
"training_advanced", "valid_skipped", "rss_growth_max_mb", "per_key": {key: {"sent",
"rejected", "not_counted", "by_receiver", "valid_skipped", "decoder_errors",
"sample_ok_replies" (sample only)}}}``. Per key, `rejected` is the least any receiver
counted and `not_counted` the rest of `sent`: 0 on the queued keys; on the latest-only ones
(weights, limiter) what a receiver's ring replaced before it looked (see `STALL_S`).
`crashes`: service processes that exited or were restarted by supervisord during the
fuzzing; `training_advanced`: the learner's step grew meanwhile; `rss_growth_max_mb`: the
largest growth of a service's resident memory meanwhile (training grows it too).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sguide.bench.mutate import Mutator
from sguide.bench.soak import rss_mb, service_pids
from sguide.bench.stack import warm_stack
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.services.actor.transport import LIMITER_RING, WEIGHTS_RING

FUZZ_ACTOR = 9999  # an actor id no real actor of the stack has
KEY_NAMES = ("transitions", "episodes", "priorities", "sample", "weights", "limiter")
WINDOW_QUEUED = 256  # uncounted messages in flight to a FIFO subscriber / queryable
# ... to a latest-only one: half its ring (real messages arrive there too).
WINDOW_WEIGHTS = WEIGHTS_RING // 2
WINDOW_LIMITER = LIMITER_RING // 2
# No counter progress this long: stop waiting, report the shortfall as not counted. A
# latest-only ring is refilled by the real senders within ~0.2 s (limiter every 50 ms)
# whenever its reader pauses (an actor's episode reset): a fuzz message in it then is
# replaced unseen, by design of newest-only delivery.
STALL_S = {"queued": 10.0, "latest": 1.5}
STATS_EVERY_S = 0.05  # the services' stats interval during the bench (the counters' feedback)

# ----------------------------------------------------------------------------- targets


@dataclass
class Target:
    """One key: a valid message, the project's decoder for it, and who counts its rejects:
    (service, counter) -- every live instance of that service must count each one."""

    name: str
    key: str
    valid: bytes
    decode: Callable[[bytes], Any]
    counters: list[tuple[str, str]]
    window: int
    latest_only: bool = False  # its receivers keep only the newest few (a ring)
    query: bool = False  # a `get` with the payload instead of a put


def targets(run_id: str, obs_dim: int) -> list[Target]:
    """The keys services subscribe to or answer, each with a valid message of its kind."""
    rng = np.random.default_rng(0)
    n = 8
    f32 = np.float32
    batch = m.TransitionBatch(
        rng.standard_normal((n, obs_dim)).astype(f32),
        rng.uniform(-1, 1, (n, 2)).astype(f32),
        rng.standard_normal(n).astype(f32),
        rng.standard_normal((n, obs_dim)).astype(f32),
        np.zeros(n, f32),
        rng.integers(0, 3, n).astype(np.int8),
    )
    chunk = m.TransitionChunk(FUZZ_ACTOR, 0, 0, 0, batch, np.ones(n, f32), incarnation=1)
    episode = m.EpisodeMessage(
        FUZZ_ACTOR,
        0,
        0,
        m.SwitchEpisode(
            rng.standard_normal((4, obs_dim)).astype(f32),
            np.array([0, 1, 2, 0], np.int8),
            np.ones(4, f32),
            1.0,
            "reach",
        ),
    )
    idx = np.arange(n, dtype=np.int64)
    prio = m.PriorityUpdate(idx, idx.copy(), np.ones(n, f32), step=1)
    weights = m.WeightsMessage(1, 1, time.time(), {"w": np.ones((2, 3), f32)}, generation=0)
    limiter = m.LimiterMessage(
        1, time.time(), 100, 10.0, 1.0, 100.0, 50, 1, 10.0, {"0": 10}, 1, {"0-1": 1}
    )
    actor = [("actor", "weights_rejected")]
    return [
        Target(
            "transitions",
            keys.transitions(run_id, FUZZ_ACTOR),
            m.encode(chunk),
            lambda p: m.decode_transition_chunk(p, obs_dim=obs_dim),
            [("replay", "rejected")],
            WINDOW_QUEUED,
        ),
        Target(
            "episodes",
            keys.episodes(run_id, FUZZ_ACTOR),
            m.encode(episode),
            lambda p: m.decode_episode(p, obs_dim=obs_dim),
            [("learner", "rejected")],
            WINDOW_QUEUED,
        ),
        Target(
            "priorities",
            keys.replay_priorities(run_id),
            m.encode(prio),
            m.decode_priority_update,
            [("replay", "rejected")],
            WINDOW_QUEUED,
        ),
        Target(
            "sample",
            keys.replay_sample(run_id),
            m.encode(m.SampleRequest(32, 1)),
            m.decode_sample_request,
            [("replay", "rejected")],
            32,
            query=True,
        ),
        Target(
            "weights",
            keys.weights(run_id),
            m.encode(weights),
            m.decode_weights,
            [*actor, ("evaluator", "weights_rejected")],
            WINDOW_WEIGHTS,
            latest_only=True,
        ),
        Target(
            "limiter",
            keys.replay_limiter(run_id),
            m.encode(limiter),
            m.decode_limiter,
            [("actor", "limiter_rejected")],
            WINDOW_LIMITER,
            latest_only=True,
        ),
    ]


# ----------------------------------------------------------------------------- fuzzing


@dataclass
class KeyResult:
    sent: int = 0
    rejected: int = 0  # the least any receiver counted
    valid_skipped: int = 0
    by_receiver: dict[str, int] = field(default_factory=dict)
    not_counted: int = 0  # sent, but some receiver did not count it within STALL_S
    sample_ok_replies: int = 0  # a mutated sample query answered with a batch (must be 0)
    decoder_errors: list[str] = field(default_factory=list)  # not a MessageError: a bug


def _counts(watch: Any, counters: list[tuple[str, str]]) -> dict[str, float]:
    """{"service/id counter": value} of every instance's newest stats."""
    watch.update()
    return {
        f"{svc}/{i} {name}": s.message.values.get(name, 0.0)
        for (svc, i), s in watch.seen.items()
        for service, name in counters
        if svc == service
    }


def fuzz_key(session: Any, watch: Any, target: Target, n: int, seed: int) -> KeyResult:
    """Send `n` invalid mutations of `target`'s message; wait until each receiver counts them."""
    res = KeyResult()
    base = _counts(watch, target.counters)
    mutator = Mutator(target.valid, seed)
    pub = None if target.query else bus.declare_publisher(session, target.key)
    pending: list[bus.PendingQuery] = []
    stall_s = STALL_S["latest" if target.latest_only else "queued"]

    def progress() -> int:
        now = _counts(watch, target.counters)
        res.by_receiver = {k: int(now.get(k, 0) - v) for k, v in base.items()}
        return min(res.by_receiver.values(), default=0)

    def wait_until(done: int) -> int:
        """Until the receivers counted `done` (less what stalls gave up on); the count."""
        last, since = progress() + res.not_counted, time.monotonic()
        while last < done:
            if time.monotonic() - since > stall_s:  # never seen by a receiver: go on
                res.not_counted += done - last
                return done
            time.sleep(0.01)
            now = progress() + res.not_counted
            if now > last:
                last, since = now, time.monotonic()
        return last

    def collect() -> None:
        for q in pending:
            res.sample_ok_replies += sum(r.ok for r in q.result())
        pending.clear()

    counted = 0
    try:
        while res.sent < n:
            mutation, payload = mutator.mutate()
            try:
                with np.errstate(all="ignore"):  # the finiteness check meets NaN/inf on purpose
                    target.decode(payload)
                res.valid_skipped += 1
                continue
            except m.MessageError:
                pass
            except Exception as e:  # the service's decode would raise it too: report, send
                res.decoder_errors.append(f"{mutation}: {type(e).__name__}: {e}"[:200])
            if res.sent - counted >= target.window:
                collect()
                counted = wait_until(res.sent - target.window + 1)
            if pub is None:
                pending.append(bus.start_query(session, target.key, payload, timeout=5.0))
            else:
                pub.put(payload)
            res.sent += 1
        collect()
        wait_until(res.sent)
        res.rejected = progress()
        res.not_counted = res.sent - res.rejected  # a late count, if any, is counted
    finally:
        if pub is not None:
            pub.undeclare()
    return res


# ----------------------------------------------------------------------------- the stack


def run_fuzz(
    messages: int, actors: int, seed: int, warmup: float, overrides: list[str]
) -> dict[str, Any]:
    """Start the stack, fuzz every key while it trains, stop it (always); the figures."""
    from sguide.common.config import load_config
    from sguide.common.sim import layout_for

    stats = [f"{s}.stats_every_s={STATS_EVERY_S}" for s in ("replay_service", "learner")]
    stats += [f"{s}.stats_every_s={STATS_EVERY_S}" for s in ("actor", "evaluator")]
    overrides = ["viz.sink=off", *stats, *overrides]
    cfg = load_config(None, overrides)
    obs_dim = layout_for(cfg.sim, cfg.sim.world).dim

    def ready(watch, snap: dict) -> bool:
        reporting = [svc for svc, _ in watch.seen]  # every receiver's counters known
        return (
            reporting.count("actor") == actors
            and "evaluator" in reporting
            and (snap["learner_step"] or 0) > 0
        )

    with warm_stack("fuzz", actors, overrides, warmup, ready) as (stack, run_id, session, watch):
        snap = watch.snapshot()
        pids = service_pids(stack)
        rss0 = {name: rss_mb(pid) for name, pid in pids.items()}
        step0 = snap["learner_step"]
        per_key: dict[str, KeyResult] = {}
        for i, target in enumerate(targets(run_id, obs_dim)):
            t0 = time.monotonic()
            per_key[target.name] = r = fuzz_key(session, watch, target, messages, seed + i)
            print(
                f"  {target.name:12s} sent {r.sent}, rejected {r.rejected} "
                f"({', '.join(f'{k}: {v}' for k, v in sorted(r.by_receiver.items()))}), "
                f"valid skipped {r.valid_skipped}, {time.monotonic() - t0:.1f} s",
                flush=True,
            )
            for line in r.decoder_errors[:5]:
                print(f"    decoder error: {line}", flush=True)
        time.sleep(3 * STATS_EVERY_S)
        watch.update()
        step1 = watch.snapshot()["learner_step"] or 0
        after = service_pids(stack)
        rss_growth = {name: rss_mb(pid) - rss0[name] for name, pid in pids.items()}
    crashed = sorted(name for name, pid in pids.items() if after.get(name) != pid)
    if crashed:
        print(f"  exited or restarted during the fuzzing: {', '.join(crashed)}", flush=True)
    print(f"  learner step {step0} -> {step1}", flush=True)
    grew = ", ".join(f"{k} {v:+.0f}" for k, v in sorted(rss_growth.items()))
    print(f"  resident memory growth (MiB) during the fuzzing: {grew}", flush=True)
    return {
        "sent": sum(r.sent for r in per_key.values()),
        "rejected": sum(r.rejected for r in per_key.values()),
        "crashes": len(crashed),
        "services_alive": sum(name in after for name in pids),
        "training_advanced": step1 > step0,
        "valid_skipped": sum(r.valid_skipped for r in per_key.values()),
        "rss_growth_max_mb": round(max(rss_growth.values(), default=0.0), 1),
        "per_key": {
            name: {
                "sent": r.sent,
                "rejected": r.rejected,
                "valid_skipped": r.valid_skipped,
                "not_counted": r.not_counted,
                "by_receiver": r.by_receiver,
                "decoder_errors": len(r.decoder_errors),
                **({"sample_ok_replies": r.sample_ok_replies} if name == "sample" else {}),
            }
            for name, r in per_key.items()
        },
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sguide bench fuzz",
        description="Mutated messages on every key the services subscribe to or answer, while "
        "the real stack trains; every one must be counted as rejected, no service may crash.",
    )
    p.add_argument("--messages", type=int, default=10_000, help="per key (default 10000)")
    p.add_argument("--actors", type=int, default=2, help="actors in the stack (default 2)")
    p.add_argument("--seed", type=int, default=0, help="the mutator's seed (default 0)")
    p.add_argument(
        "--warmup",
        type=float,
        default=180.0,
        help="longest wait for the stack to start learning (default 180)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="config override for the stack (repeatable)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.messages < 1 or args.actors < 1 or not args.warmup > 0:
        print(
            "sguide bench fuzz: --messages and --actors must be >= 1, --warmup > 0", file=sys.stderr
        )
        return 2
    print(
        f"bench fuzz: {args.messages} mutated messages per key, {args.actors} actor(s)", flush=True
    )
    try:
        result = run_fuzz(args.messages, args.actors, args.seed, args.warmup, args.set)
    except RuntimeError as e:
        print(f"sguide bench fuzz: {e}", file=sys.stderr)
        return 1
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
