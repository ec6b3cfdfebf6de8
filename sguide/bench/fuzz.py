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
subscribers (weights: a ring of 16, services/weights.py; limiter: 64,
services/actor/transport.py) get at most half their ring of uncounted messages at a time, so
none is overwritten unseen; the queued ones at most `WINDOW_QUEUED`.

The robot phase (off with ``--no-robot``): `sguide robot-sim` in the stack's world and a
robot actor (``sguide actor --robot ros2 --live``, id `ROBOT_ACTOR`) join the run as soon as
the stack is warm; once it drives, each ROS 2 topic it subscribes to (`ROS_TOPICS`: scan,
odom, goal_pose, amcl_pose and the depth image, bridge keys) gets `--messages` mutations
(`CdrMutator`) of a valid CDR message of its type. Valid is what the actor takes: the
project's ROS 2 decoder and the actor's own checks (services/robot/inputs.py `refusal`).
The robot actor alone counts them (its ``ros_rejected.<topic>``, messages.ros_rejected_stat),
a quarter of its subscription's ring at a time (robot-sim publishes there too).

The last line is one JSON object: ``{"sent", "rejected", "crashes", "services_alive",
"training_advanced", "valid_skipped", "rss_growth_max_mb", "per_key": {key: {"sent",
"rejected", "not_counted", "by_receiver", "valid_skipped", "decoder_errors",
"sample_ok_replies" (sample only)}}}``. Per key, `rejected` is the least any receiver
counted and `not_counted` the rest of `sent`: 0 on the queued keys; on the latest-only ones
(weights, limiter, the ROS keys) what a receiver's ring replaced before it looked (see
`STALL_S`). The ROS keys are named ``ros_scan``, ``ros_odom``, ... (`ROS_KEY_NAMES`).
`crashes`: service processes (robot-sim and the robot actor included) that exited or were
restarted by supervisord during the fuzzing; `services_alive`: those still running;
`training_advanced`: the learner's step grew meanwhile; `rss_growth_max_mb`: the largest
growth of a stack service's resident memory meanwhile (training grows it too).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sguide.bench.fuzz_targets import (
    Target,
    ros_targets,
    targets,
)
from sguide.bench.mutate import Mutator
from sguide.bench.soak import rss_mb, service_pids
from sguide.bench.stack import warm_stack
from sguide.common.transport import bus

ROBOT_ACTOR = 9998  # the robot actor's id in the run (none of the stack's actors has it)
ROBOT_INSTANCE = ("actor", str(ROBOT_ACTOR))  # as the stats name it
# No counter progress this long: stop waiting, report the shortfall as not counted. A
# latest-only ring is refilled by the real senders within ~0.2 s (limiter every 50 ms)
# whenever its reader pauses (an actor's episode reset): a fuzz message in it then is
# replaced unseen, by design of newest-only delivery.
# The robot actor drains its subscriptions every few ms but can be held off the CPU (a
# learner's weights loading, a loaded machine): its rings (WINDOW_ROS) are deep enough for
# that, so it is waited for longer.
STALL_S = {"queued": 10.0, "latest": 1.5, "robot": 5.0}
STATS_EVERY_S = 0.05  # the services' stats interval during the bench (the counters' feedback)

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


def _counts(watch: Any, target: Target) -> dict[str, float]:
    """{"service/id counter": value} of every receiving instance's newest stats (the robot
    actor's alone for a ROS key; every other instance for the rest)."""
    watch.update()
    return {
        f"{svc}/{i} {name}": s.message.values.get(name, 0.0)
        for (svc, i), s in watch.seen.items()
        for service, name in target.counters
        if svc == service and ((svc, i) == ROBOT_INSTANCE) == target.robot
    }


def fuzz_key(session: Any, watch: Any, target: Target, n: int, seed: int) -> KeyResult:
    """Send `n` invalid mutations of `target`'s message; wait until each receiver counts them."""
    res = KeyResult()
    base = _counts(watch, target)
    mutator = target.mutator(seed) if target.mutator else Mutator(target.valid, seed)
    pub = None if target.query else bus.declare_publisher(session, target.key)
    pending: list[bus.PendingQuery] = []
    stall_s = STALL_S["robot" if target.robot else "latest" if target.latest_only else "queued"]

    def progress() -> int:
        now = _counts(watch, target)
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
            except target.invalid:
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


# ----------------------------------------------------------------------------- the robot


@dataclass
class Robot:
    """`sguide robot-sim` and a robot actor (`--live`) joined to the stack's run."""

    procs: dict[str, subprocess.Popen]  # "robot-sim", "robot-actor"
    logs: Path

    def alive(self) -> list[str]:
        return [name for name, proc in self.procs.items() if proc.poll() is None]

    def tail(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")[-2000:]


@contextlib.contextmanager
def robot_joined(cfg: Any, endpoint: str, run_id: str, seed: int) -> Iterator[Robot]:
    """robot-sim in the stack's world (amcl_pose on, goal after goal) and the robot actor
    ROBOT_ACTOR of run `run_id`, driving with the learner's step-0 policy until the
    learner's weights come (as tests/test_robot_e2e.py runs them); stopped on the way out.
    The logs stay in a temp folder when a process ended early."""
    from sguide.common.nets import initial_policy_weights
    from sguide.common.policy_file import save_policy_file
    from sguide.common.sim import layout_for

    logs = Path(tempfile.mkdtemp(prefix="sguide-fuzz-robot-"))
    policy = logs / "policy.safetensors"
    save_policy_file(
        policy, initial_policy_weights(layout_for(cfg.sim, cfg.sim.world), cfg, 0), cfg
    )
    sguide = [sys.executable, "-m", "sguide.cli"]
    commands = {
        "robot-sim": [*sguide, "robot-sim", "--connect", endpoint, "--world", cfg.sim.world,
                      "--goals", "100000", "--goal-timeout", "30", "--amcl", "--seed", str(seed)],
        "robot-actor": [*sguide, "actor", "--robot", "ros2", "--connect", endpoint,
                        "--policy", str(policy), "--live", "--run-id", run_id,
                        "--id", str(ROBOT_ACTOR), "--run-dir", str(logs / "run"),
                        "--set", f"actor.stats_every_s={STATS_EVERY_S}",
                        # a loaded machine holds processes off the CPU: no watchdog stops
                        "--set", "actor.ros_watchdog_s=1.5"],
    }  # fmt: skip
    robot = Robot({}, logs)
    try:
        for name, cmd in commands.items():
            with (logs / f"{name}.log").open("w") as out:
                robot.procs[name] = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        yield robot
    finally:
        for proc in robot.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in robot.procs.values():
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        if all(proc.returncode == 0 for proc in robot.procs.values()):
            shutil.rmtree(logs, ignore_errors=True)
        else:
            print(f"  robot logs kept in {logs}", flush=True)


def wait_for_robot(watch: Any, robot: Robot, timeout: float) -> None:
    """Until the robot actor drives (its first episode began: past the start-up checks,
    services/robot/inputs.py) and reports its stats; RuntimeError naming why not."""
    deadline = time.monotonic() + timeout
    while True:
        watch.update()
        seen = watch.seen.get(ROBOT_INSTANCE)
        values = seen.message.values if seen is not None else {}
        if values.get("robot") == 1 and values.get("commands", 0) > 0:
            return
        ended = [name for name in robot.procs if name not in robot.alive()]
        if ended or time.monotonic() > deadline:
            name = ended[0] if ended else "robot-actor"
            why = f"{name} exited" if ended else f"the robot actor did not drive in {timeout:g} s"
            raise RuntimeError(f"{why}; its log ends:\n{robot.tail(name)}")
        time.sleep(0.1)


# ----------------------------------------------------------------------------- the stack


def run_fuzz(
    messages: int,
    actors: int,
    seed: int,
    warmup: float,
    overrides: list[str],
    robot: bool = True,
) -> dict[str, Any]:
    """Start the stack (and, with `robot`, robot-sim and a robot actor joined to its run),
    fuzz every key while it trains, stop it (always); the figures."""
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

    with (
        warm_stack("fuzz", actors, overrides, warmup, ready) as (stack, run_id, session, watch),
        contextlib.ExitStack() as robot_stack,
    ):
        snap = watch.snapshot()
        pids = service_pids(stack)
        rss0 = {name: rss_mb(pid) for name, pid in pids.items()}
        step0 = snap["learner_step"]
        # the robot starts now and warms up while the stack's keys are fuzzed
        bot = (
            robot_stack.enter_context(robot_joined(cfg, stack.opts.endpoint, run_id, seed))
            if robot
            else None
        )
        per_key: dict[str, KeyResult] = {}
        stack_keys = targets(run_id, obs_dim)
        for i, target in enumerate(stack_keys + (ros_targets() if robot else [])):
            if target.robot and bot is not None and i == len(stack_keys):
                wait_for_robot(watch, bot, warmup)
                print(f"  robot actor {ROBOT_ACTOR} driving; its ROS 2 topics:", flush=True)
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
        robot_alive = bot.alive() if bot is not None else []
        robot_ended = sorted(set(bot.procs) - set(robot_alive)) if bot is not None else []
        for name in robot_ended:
            print(f"  {name} ended; its log ends:\n{bot.tail(name)}", flush=True)
    crashed = sorted(name for name, pid in pids.items() if after.get(name) != pid) + robot_ended
    if crashed:
        print(f"  exited or restarted during the fuzzing: {', '.join(crashed)}", flush=True)
    print(f"  learner step {step0} -> {step1}", flush=True)
    grew = ", ".join(f"{k} {v:+.0f}" for k, v in sorted(rss_growth.items()))
    print(f"  resident memory growth (MiB) during the fuzzing: {grew}", flush=True)
    return {
        "sent": sum(r.sent for r in per_key.values()),
        "rejected": sum(r.rejected for r in per_key.values()),
        "crashes": len(crashed),
        "services_alive": sum(name in after for name in pids) + len(robot_alive),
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
    p.add_argument(
        "--no-robot",
        action="store_true",
        help="skip the robot phase (robot-sim and a robot actor joined to the run, its ROS 2 "
        "topics fuzzed): to fuzz the stack's keys alone, sooner and without the robot's two "
        "processes (a real-time pybullet sim among them) on a loaded machine",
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
        result = run_fuzz(
            args.messages, args.actors, args.seed, args.warmup, args.set, robot=not args.no_robot
        )
    except RuntimeError as e:
        print(f"sguide bench fuzz: {e}", file=sys.stderr)
        return 1
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
