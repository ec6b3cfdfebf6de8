"""`sguide bench robot`: the robot-side actor's control loop on loopback against robot-sim.

A Zenoh router in this process (127.0.0.1, a free port), `sguide robot-sim` (open world,
a 360-beam scan at 10 Hz, odom at 25 Hz, goal after goal) and `sguide actor --robot ros2
--controller pid` as processes; or `--policy FILE`: that policy drives (its network's
forward pass in the loop), and with `--plan` robot-sim publishes a plan once a second for a
policy trained with sim.goal_observation = path (the plan's goal vector in the loop too);
``--laser-mount X,Y,YAW[,ROLL]``: robot-sim's laser sits there and says so on tf_static, so
the actor turns every scan into the base frame (services/robot/frames.py, common/mount.py)
before it resamples it. Measured:

- latency inside the actor: a scan taken from the session → the cmd_vel it led to sent
  (p50 / p99, ms; the actor's own figures, in its final JSON line);
- latency on the wire, seen by this process: a scan's arrival here → the next cmd_vel's
  arrival here (p50 / p99, ms; includes two router hops);
- command rate: cmd_vel messages per second while driving (zero Twists at goals included).

Reference (the issue's goals, reported as ratios): p99 <= 20 ms, rate 5 Hz +- 5 %.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from sguide.common.net import free_port
from sguide.common.transport import bus

GOAL_P99_MS = 20.0
GOAL_RATE_HZ = 5.0
# An open room (goals 1-2.5 m away): the loop's figures, not a policy's crashes.
OPEN_WORLD = """name = "bench-open"
[arena]
size = [5.0, 5.0]
[start]
pose = [0.0, 0.0]
[goals]
exclude_center = 1.0
clearance = 0.4
[sensor]
kind = "laser"
"""


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="sguide bench robot",
        description=__doc__.split("\n\n")[0],
        epilog='Last line: {"latency_p50_ms", "latency_p99_ms", "wire_p50_ms", "wire_p99_ms", '
        '"laser_mount", '
        '"command_rate_hz", "commands", "seconds", "goal_p99_ms", "goal_rate_hz", '
        '"p99_to_goal", "rate_to_goal"}',
    )
    ap.add_argument("--seconds", type=float, default=30.0, help="driving time (default 30)")
    ap.add_argument("--world", help="robot-sim's world (default: an open 5 x 5 m room)")
    ap.add_argument("--policy", type=Path, help="a policy file drives (default: PID)")
    ap.add_argument("--plan", action="store_true", help="robot-sim publishes plans (path policies)")
    ap.add_argument(
        "--laser-mount",
        default="0,0,0",
        metavar="X,Y,YAW[,ROLL]",
        help="robot-sim's laser mount (m, m, rad[, pi: upside down]), on its tf_static",
    )
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        ap.error("--seconds must be > 0")
    if args.policy is not None and not args.policy.is_file():
        ap.error(f"--policy {args.policy}: no such file")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sguide = str(Path(sys.executable).with_name("sguide"))
    router = zenoh.open(bus.zenoh_config("router", listen=[endpoint]))
    logs = Path(tempfile.mkdtemp(prefix="bench-robot-"))
    world = args.world
    if world is None:
        world = str(logs / "open.toml")
        Path(world).write_text(OPEN_WORLD)
    procs: list[subprocess.Popen] = []
    scans: list[float] = []
    cmds: list[float] = []
    try:
        scan_in = bus.Inbox.subscribe(router, "scan", capacity=4096)
        cmd_in = bus.Inbox.subscribe(router, "cmd_vel", capacity=4096)
        sim_cmd = [sguide, "robot-sim", "--connect", endpoint, "--world", world]
        sim_cmd += ["--goals", "100", "--goal-timeout", "30", *(["--plan"] if args.plan else [])]
        sim_cmd += [f"--laser-mount={args.laser_mount}"]
        actor_cmd = [sguide, "actor", "--robot", "ros2", "--connect", endpoint]
        if args.policy is None:
            actor_cmd += ["--controller", "pid", "--world", world]
        else:
            actor_cmd += ["--policy", str(args.policy)]
        for name, cmd in (("sim", sim_cmd), ("actor", actor_cmd)):
            out = (logs / f"{name}.log").open("w")
            procs.append(subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT))
        print(f"robot-sim and actor started (logs in {logs}); waiting for the first command")
        deadline = time.monotonic() + 120
        while not cmd_in.drain() and time.monotonic() < deadline:
            time.sleep(0.01)
        scan_in.drain()
        print(f"driving for {args.seconds:g} s")
        started = time.monotonic()
        while time.monotonic() - started < args.seconds:
            for _ in scan_in.drain():
                scans.append(time.monotonic())
            for _ in cmd_in.drain():
                cmds.append(time.monotonic())
            time.sleep(0.0005)
        seconds = time.monotonic() - started
        procs[1].send_signal(signal.SIGTERM)
        procs[1].wait(30)
        actor = json.loads([ln for ln in (logs / "actor.log").read_text().splitlines()
                            if ln.startswith("{")][-1])  # fmt: skip
        scan_in.close()
        cmd_in.close()
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(20)
                except subprocess.TimeoutExpired:
                    proc.kill()
        router.close()
    scan_t = np.asarray(scans)
    wire = []
    for t in cmds:
        i = np.searchsorted(scan_t, t) - 1
        if i >= 0:
            wire.append(t - scan_t[i])
    wire_ms = np.asarray(wire) * 1e3 if wire else np.zeros(1)
    rate = len(cmds) / seconds
    result = {
        "latency_p50_ms": round(actor["latency_p50_ms"], 2),
        "latency_p99_ms": round(actor["latency_p99_ms"], 2),
        "wire_p50_ms": round(float(np.percentile(wire_ms, 50)), 2),
        "wire_p99_ms": round(float(np.percentile(wire_ms, 99)), 2),
        "command_rate_hz": round(rate, 3),
        "commands": len(cmds),
        "seconds": round(seconds, 1),
        "laser_mount": args.laser_mount,
        "goal_p99_ms": GOAL_P99_MS,
        "goal_rate_hz": GOAL_RATE_HZ,
        "p99_to_goal": round(actor["latency_p99_ms"] / GOAL_P99_MS, 3),
        "rate_to_goal": round(rate / GOAL_RATE_HZ, 3),
    }
    print(
        f"scan -> cmd_vel in the actor: p50 {result['latency_p50_ms']} ms, p99 "
        f"{result['latency_p99_ms']} ms; on the wire p50 {result['wire_p50_ms']} ms, p99 "
        f"{result['wire_p99_ms']} ms; {rate:.2f} commands/s"
    )
    shutil.rmtree(logs, ignore_errors=True)  # kept only when the bench failed
    print(json.dumps(result))
    return 0
