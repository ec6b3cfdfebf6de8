"""`sguide bench transport`: the Zenoh transport on this machine, through a router.

(a) Ingest: 4 spawned publisher processes each send transition chunks (our codec: 50
    transitions of 124-dim observations, re-encoded every time with a new sequence number,
    BLOCK congestion control) to one subscriber process that does what the replay service
    does before inserting: decode + validate every chunk, then copy it into a preallocated
    numpy ring that stands for the table. Reference, in the same run: the same publishers
    put the same bytes raw (encoded once) and the subscriber only counts them (no codec,
    no validation, no copy). The two modes alternate in 4 rounds (--rounds) on the same processes,
    so that load from other programs hits both alike. Figures: transitions/s received, the
    ratio of the totals, and the median over rounds of codec / the raw round before it.
(b) Weights: the full weight set the actors need (actor + switch of the laser nets,
    ~180 KB of safetensors) is broadcast through the latest-value publisher to 8 spawned
    subscriber processes, which decode and validate it; latency = receive time minus the
    send timestamp in the message (taken before encoding; one machine, one clock); p99
    over the broadcasts.

All processes are started with `spawn`; the router is a process of its own on a free
127.0.0.1 port, multicast scouting off. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import queue
import time
import uuid
from typing import Any

import numpy as np

from sguide.common import processes
from sguide.common.config import BusConfig
from sguide.common.net import free_port
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m
from sguide.common.types import TransitionBatch

OBS_DIM = 124
CHUNK = 50
PUBLISHERS = 4
WEIGHT_SUBSCRIBERS = 8
RING_CAPACITY = 100_000


def _bus(endpoint: str, run: str) -> BusConfig:
    return BusConfig(run_id=run, mode="client", connect=[endpoint], connect_timeout_ms=30_000)


def _router(endpoint: str, stop: Any) -> None:
    import zenoh

    session = zenoh.open(bus.zenoh_config("router", listen=[endpoint]))
    try:
        stop.wait(600)
    finally:
        session.close()


def _chunk_batch(seed: int) -> TransitionBatch:
    rng = np.random.default_rng(seed)
    n = CHUNK
    return TransitionBatch(
        obs=rng.uniform(-0.5, 0.5, (n, OBS_DIM)).astype(np.float32),
        action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        reward=rng.normal(0, 0.1, n).astype(np.float32),
        next_obs=rng.uniform(-0.5, 0.5, (n, OBS_DIM)).astype(np.float32),
        done=np.zeros(n, np.float32),
        discount=np.full(n, 0.99**3, np.float32),
        controller=rng.integers(0, 3, n).astype(np.int8),
    )


# ----------------------------------------------------------------------------- (a) ingest


RAW, CODEC = 1, 2  # ingest modes; 0 = paused


def _raw_key(run: str, actor: int | None = None) -> str:
    """The reference's key: same route and size as transitions, not a project key."""
    return f"{keys.prefix(run)}/bench/raw/{'*' if actor is None else actor}"


def _ingest_publisher(endpoint: str, run: str, actor: int, mode: Any, stop: Any) -> None:
    batch = _chunk_batch(actor)
    with bus.open_session(_bus(endpoint, run)) as s:
        codec_pub = bus.declare_publisher(s, keys.transitions(run, actor))
        raw_pub = bus.declare_publisher(s, _raw_key(run, actor))
        fixed = m.encode(m.TransitionChunk(actor, 0, 0, 1, batch))  # the same bytes, encoded once
        seq = 0
        while not stop.is_set():
            current = mode.value
            if current == RAW:
                raw_pub.put(fixed)
            elif current == CODEC:
                codec_pub.put(m.encode(m.TransitionChunk(actor, seq, seq * CHUNK, 1, batch)))
                seq += 1
            else:
                time.sleep(0.01)


class _Ring:
    """A preallocated FIFO table stand-in: the copy a replay insert costs."""

    def __init__(self, capacity: int, dim: int) -> None:
        self.obs = np.zeros((capacity, dim), np.float32)
        self.next_obs = np.zeros((capacity, dim), np.float32)
        self.action = np.zeros((capacity, 2), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.discount = np.zeros(capacity, np.float32)
        self.controller = np.zeros(capacity, np.int8)
        self.capacity, self.head = capacity, 0

    def insert(self, b: TransitionBatch) -> None:
        n, start = b.size, self.head
        first = min(n, self.capacity - start)  # slices, not fancy indexing: wrap in two parts
        for name in ("obs", "next_obs", "action", "reward", "done", "discount", "controller"):
            dst, src = getattr(self, name), getattr(b, name)
            dst[start : start + first] = src[:first]
            if first < n:
                dst[: n - first] = src[first:]
        self.head = (start + n) % self.capacity


def _ingest_subscriber(
    endpoint: str, run: str, window: Any, ack: Any, ready: Any, stop: Any, results: Any
) -> None:
    """Receives both modes; while `window` is non-zero (RAW or CODEC), counts that mode's
    transitions (and acknowledges the start in `ack`, so that a window is never missed on
    a loaded machine); when it returns to 0, reports (mode, transitions, seconds, cpu, rejected)."""
    ring = _Ring(RING_CAPACITY, OBS_DIM)
    rejects = m.Rejects("bench-ingest")
    with bus.open_session(_bus(endpoint, run)) as s:
        codec_in = bus.Inbox.subscribe(s, keys.transitions(run), capacity=256)
        raw_in = bus.Inbox.subscribe(s, _raw_key(run), capacity=256)
        token = bus.declare_token(s, keys.alive(run, "bench-ingest", 0))  # noqa: F841 (kept)
        ready.set()
        measuring, t0, cpu0, counts = 0, 0.0, 0.0, {RAW: 0, CODEC: 0}
        while not stop.is_set():
            w = window.value
            if w != measuring:
                now, cpu = time.perf_counter(), time.process_time()
                if measuring:
                    results.put((measuring, counts[measuring], now - t0, cpu - cpu0, rejects.total))
                measuring, t0, cpu0, counts = w, now, cpu, {RAW: 0, CODEC: 0}
                ack.value = w
            raw_items = raw_in.drain(64)
            counts[RAW] += CHUNK * len(raw_items)  # the reference: count only
            codec_items = codec_in.drain(64)
            for key, payload in codec_items:
                chunk = rejects.decode(
                    m.decode_transition_chunk, payload, sender=key, obs_dim=OBS_DIM
                )
                if chunk is not None:
                    ring.insert(chunk.batch)
                    counts[CODEC] += chunk.batch.size
            if not raw_items and not codec_items:
                time.sleep(0.0002)
        codec_in.close()
        raw_in.close()


def _wait_for(condition: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise RuntimeError(what)
        time.sleep(0.005)


def run_ingest(
    endpoint: str, publishers: int, seconds: float, rounds: int = 4
) -> tuple[dict[int, float], float]:
    """Alternate raw and codec phases on the same processes (`rounds` of each, `seconds`
    in total per mode), so a change of machine load hits both alike. Returns transitions/s
    by mode and the median over rounds of codec / raw (each codec round against the raw
    round just before it): less swayed than the totals by one round that other programs'
    load slowed or sped up."""
    ctx = processes.spawn_context()
    run = f"bench-{uuid.uuid4().hex[:6]}"
    mode, window, ack = ctx.Value("i", 0), ctx.Value("i", 0), ctx.Value("i", 0)
    ready, stop, results = ctx.Event(), ctx.Event(), ctx.Queue()
    sub = ctx.Process(
        target=_ingest_subscriber, args=(endpoint, run, window, ack, ready, stop, results)
    )
    pubs = [
        ctx.Process(target=_ingest_publisher, args=(endpoint, run, i, mode, stop))
        for i in range(publishers)
    ]
    totals = {RAW: [0, 0.0], CODEC: [0, 0.0]}
    round_rates: dict[int, list[float]] = {RAW: [], CODEC: []}
    sub.start()
    try:
        if not ready.wait(60):
            raise RuntimeError("ingest subscriber did not start")
        for p in pubs:
            p.start()
        for phase in [RAW, CODEC] * rounds:
            mode.value = phase
            time.sleep(
                1.0 if phase == RAW and not any(totals[RAW]) else 0.5
            )  # settle: sessions up, old mode flushed
            window.value = phase
            _wait_for(
                lambda p=phase: ack.value == p, 120, "the ingest subscriber did not start a window"
            )
            time.sleep(seconds / rounds)
            window.value = 0
            try:
                got, transitions, elapsed, cpu, rejected = results.get(timeout=120)
            except queue.Empty:
                raise RuntimeError("the ingest subscriber reported no figures") from None
            print(
                f"  {'raw  ' if got == RAW else 'codec'} round: {transitions / elapsed:12,.0f} transitions/s, "
                f"subscriber CPU {cpu / elapsed:.0%}",
                flush=True,
            )
            if rejected:
                raise RuntimeError(f"{rejected} chunks were rejected in the ingest benchmark")
            totals[got][0] += transitions
            totals[got][1] += elapsed
            round_rates[got].append(transitions / elapsed if elapsed > 0 else 0.0)
    finally:
        mode.value = 0
        stop.set()
        for p in [*pubs, sub]:
            p.join(15)
            if p.is_alive():
                p.terminate()
                p.join(5)
    pairs = [c / r for r, c in zip(round_rates[RAW], round_rates[CODEC], strict=False) if r > 0]
    median = float(np.median(pairs)) if pairs else 0.0
    return {k: n / t if t > 0 else 0.0 for k, (n, t) in totals.items()}, median


# ----------------------------------------------------------------------------- (b) weights


def laser_weights(seed: int = 0) -> dict[str, np.ndarray]:
    """The tensors an actor needs: DDPG actor 124-100-100-2 and the switch 124-100-100-3."""
    rng = np.random.default_rng(seed)
    shapes = {
        "actor.l1.weight": (100, OBS_DIM),
        "actor.l1.bias": (100,),
        "actor.l2.weight": (100, 100),
        "actor.l2.bias": (100,),
        "actor.out.weight": (2, 100),
        "actor.out.bias": (2,),
        "switch.l1.weight": (100, OBS_DIM),
        "switch.l1.bias": (100,),
        "switch.l2.weight": (100, 100),
        "switch.l2.bias": (100,),
        "switch.out.weight": (3, 100),
        "switch.out.bias": (3,),
    }
    return {k: rng.normal(0, 0.1, v).astype(np.float32) for k, v in shapes.items()}


def _weights_subscriber(endpoint: str, run: str, index: int, broadcasts: int, results: Any) -> None:
    expected = {k: v.shape for k, v in laser_weights().items()}
    latencies: dict[int, float] = {}
    with bus.open_session(_bus(endpoint, run)) as s:
        inbox = bus.Inbox.latest(s, keys.weights(run), capacity=16)
        token = bus.declare_token(s, keys.alive(run, "bench-weights", index))  # noqa: F841 (kept)
        deadline = time.monotonic() + 60 + broadcasts
        while len(latencies) < broadcasts and time.monotonic() < deadline:
            item = inbox.recv(0.5)
            if item is None:
                continue
            msg = m.decode_weights(item.payload)
            m.check_weights(msg.weights, expected)
            received = time.time()
            if msg.version > 0:
                latencies[msg.version] = received - msg.time
    results.put(("weights", index, list(latencies.values())))


def run_weights(
    endpoint: str, subscribers: int, broadcasts: int, interval: float
) -> tuple[list[float], int]:
    ctx = processes.spawn_context()
    run = f"bench-{uuid.uuid4().hex[:6]}"
    results = ctx.Queue()
    procs = [
        ctx.Process(target=_weights_subscriber, args=(endpoint, run, i, broadcasts, results))
        for i in range(subscribers)
    ]
    weights = laser_weights()
    size = len(m.weights_to_bytes(weights))
    with bus.open_session(_bus(endpoint, run)) as s:
        watch = bus.AliveWatch(s, keys.alive(run, "bench-weights"))
        for p in procs:
            p.start()
        try:
            if not watch.wait_for(lambda alive: len(alive) >= subscribers, timeout=120):
                raise RuntimeError("weight subscribers did not come up")
            pub = bus.LatestPublisher(s, keys.weights(run))
            pub.put(m.encode(m.WeightsMessage(0, 0, time.time(), weights)))  # warm-up, not timed
            time.sleep(1.0)
            for version in range(1, broadcasts + 1):
                pub.put(m.encode(m.WeightsMessage(version, version * 100, time.time(), weights)))
                time.sleep(interval)
            lat: list[float] = []
            for _ in procs:
                try:
                    lat += results.get(timeout=120)[2]
                except queue.Empty:
                    raise RuntimeError("a weight subscriber reported no latencies") from None
            pub.close()
        finally:
            for p in procs:
                p.join(10)
                if p.is_alive():
                    p.terminate()
                    p.join(5)
    return lat, size


# ----------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sguide bench transport", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--seconds",
        type=float,
        default=3.0,
        help="measured ingest seconds per mode, split over the alternating rounds (default 3)",
    )
    p.add_argument("--rounds", type=int, default=4, help="alternating raw/codec rounds (default 4)")
    p.add_argument("--publishers", type=int, default=PUBLISHERS, help="ingest publisher processes")
    p.add_argument(
        "--subscribers", type=int, default=WEIGHT_SUBSCRIBERS, help="weight subscriber processes"
    )
    p.add_argument("--broadcasts", type=int, default=100, help="weight broadcasts timed")
    p.add_argument("--interval", type=float, default=0.02, help="seconds between weight broadcasts")
    args = p.parse_args(argv)
    if (
        args.seconds <= 0
        or min(args.rounds, args.publishers, args.subscribers, args.broadcasts) < 1
    ):
        p.error(
            "--seconds, --rounds, --publishers, --subscribers and --broadcasts must be positive"
        )
    ctx = processes.spawn_context()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop_router = ctx.Event()
    router = ctx.Process(target=_router, args=(endpoint, stop_router))
    router.start()
    try:
        print(
            f"router on {endpoint}; chunk = {CHUNK} transitions x {OBS_DIM}-dim obs, "
            f"{args.publishers} publishers, {args.seconds:g} s per mode",
            flush=True,
        )
        rates, round_ratio = run_ingest(endpoint, args.publishers, args.seconds, args.rounds)
        raw, ours = rates[RAW], rates[CODEC]
        if raw <= 0 or ours <= 0:
            raise RuntimeError(f"no transitions received (raw {raw:.0f}/s, codec {ours:.0f}/s)")
        print(f"raw zenoh puts (no codec):       {raw:12,.0f} transitions/s", flush=True)
        print(
            f"codec + validation + ring copy:  {ours:12,.0f} transitions/s  ({ours / raw:.2f} of raw; "
            f"median of the {args.rounds} round pairs {round_ratio:.2f})",
            flush=True,
        )
        lat, size = run_weights(endpoint, args.subscribers, args.broadcasts, args.interval)
        if not lat:
            raise RuntimeError("no weight broadcast was received")
        ms = np.array(lat) * 1000
        p50, p99 = (float(x) for x in np.percentile(ms, [50, 99]))
        print(
            f"weights: {size / 1024:.0f} KB to {args.subscribers} subscribers, {len(lat)}/"
            f"{args.subscribers * args.broadcasts} received; latency p50 {p50:.1f} ms, p99 {p99:.1f} ms",
            flush=True,
        )
    finally:
        stop_router.set()
        router.join(10)
        if router.is_alive():
            router.terminate()
    print(
        json.dumps(
            {
                "transitions_per_s": round(ours),
                "raw_zenoh_transitions_per_s": round(raw),
                "ratio_to_raw": round(ours / raw, 3),
                "ratio_median_of_rounds": round(round_ratio, 3),
                "publishers": args.publishers,
                "weights_p99_ms": round(p99, 2),
                "weight_subscribers": args.subscribers,
            }
        )
    )
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
