"""Every service exits 0 within STOP_WITHIN_S of SIGTERM, in every state it can wait in,
with the machine loaded.

Each test starts the real service processes (`python -m sguide.cli SERVICE`, explicit
endpoints on a free port) and brings one of them into a state -- waiting for its router,
for the replay, for weights, throttled by the limiter, mid-broadcast, serving -- then
starts one CPU burner per core (each ends by itself), sends SIGTERM and reads the exit
code. A stopped service closes its session and ends without the interpreter's teardown
(services/service_common.py `serve`): under load that teardown alone took seconds.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import REPO, START_TIMEOUT, Stack, cpu_burner, small_stack_sets, wait_until

pytestmark = pytest.mark.slow

STOP_WITHIN_S = 5.0
BURN_S = 60.0  # the burners' own end, should a test die before it kills them
MIN_SIZE, BUFFER = 200, 30
SETS = small_stack_sets(MIN_SIZE, 1.0, BUFFER, "actor.chunk=10")


def stops_under_load(stack: Stack, name: str) -> None:
    """SIGTERM `name` while the CPU burners run: exit code 0 within STOP_WITHIN_S."""
    with cpu_burner(BURN_S):
        code = stack.stop(name, timeout=STOP_WITHIN_S)
    assert code == 0, stack.all_logs()


@pytest.mark.parametrize("service", ["replay", "learner", "actor"])
def test_service_waiting_for_its_router_stops(tmp_path: Path, free_port: int, service: str) -> None:
    stack = Stack(tmp_path, free_port)  # no router is ever started on this port
    try:
        stack.start_service(service, service, *SETS)
        wait_until(
            f"{service} to wait for its router",
            lambda: "connecting to" in stack.log(service),
            START_TIMEOUT,
            details=lambda: stack.log(service),
        )
        stops_under_load(stack, service)
        assert "stopped before connecting" in stack.log(service)
    finally:
        stack.close()


def test_router_with_clients_stops(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()  # the test's own session is a client of it
        stops_under_load(stack, "router")
        assert "sguide router: stopped" in stack.log("router")
    finally:
        stack.close()


def test_actor_waiting_for_the_replay_stops(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()
        stack.start_service("actor", "actor", *SETS, "--set", "actor.replay_wait_s=600")
        stack.wait_for(
            "the actor to wait for a replay",
            lambda: (
                stack.values("actor").get("starting") == 1
                and stack.values("actor").get("replay_subscribed") == 0
            ),
        )
        stops_under_load(stack, "actor")
    finally:
        stack.close()


def test_actor_waiting_for_weights_stops(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()
        # No replay wait: its only wait is the one for the learner's weights.
        stack.start_service(
            "actor",
            "actor",
            *SETS,
            "--set",
            "actor.replay_wait_s=0",
            "--set",
            "actor.weights_wait_s=600",
        )
        stack.wait_for(
            "the actor to wait for weights", lambda: stack.values("actor").get("starting") == 1
        )
        stops_under_load(stack, "actor")
        assert "final:" not in stack.log("actor")  # it never stepped
    finally:
        stack.close()


def test_throttled_actor_and_its_replay_stop(tmp_path: Path, free_port: int) -> None:
    """No learner: the actor fills min_size plus the error buffer, then the limiter holds it."""
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *SETS)
        stack.start_service("actor", "actor", *SETS, "--set", "actor.weights_wait_s=0")
        stack.wait_for(
            "the actor to be held by the limiter",
            lambda: (
                stack.values("actor").get("throttle_waits", 0) > 0
                and stack.values("actor").get("paced") == 1
                and stack.values("replay").get("inserted", 0) >= MIN_SIZE
            ),
        )
        stops_under_load(stack, "actor")
        assert "final:" in stack.log("actor")
        stops_under_load(stack, "replay")
        assert "final:" in stack.log("replay")
    finally:
        stack.close()


def test_learner_waiting_for_the_replay_stops(tmp_path: Path, free_port: int) -> None:
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()
        stack.start_service("learner", "learner", *SETS)
        stack.wait_for(
            "the learner to ask a replay that is not there",
            lambda: stack.values("learner").get("unanswered", 0) > 0,
        )
        stops_under_load(stack, "learner")
    finally:
        stack.close()


def test_broadcasting_learner_and_a_busy_stack_stop(tmp_path: Path, free_port: int) -> None:
    """The learner broadcasts weights after every update to an actor stepping flat out;
    then the replay, busy with that actor's chunks, and the actor itself stop."""
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *SETS)
        stack.start_service(
            "actor",
            "actor",
            *SETS,
            "--set",
            "actor.weights_wait_s=0",
            "--set",
            "actor.throttle=false",
        )
        stack.start_service("learner", "learner", *SETS, "--set", "learner.broadcast_every=1")
        stack.wait_for(
            "the learner to broadcast and the actor to take the weights",
            lambda: (
                stack.values("learner").get("weight_version", 0) >= 50
                and stack.values("actor").get("weights_received", 0) >= 2
            ),
        )
        stops_under_load(stack, "learner")
        assert "final:" in stack.log("learner")
        stops_under_load(stack, "replay")
        stops_under_load(stack, "actor")
        stops_under_load(stack, "router")
    finally:
        stack.close()


def test_replay_compiles_its_table_kernels_before_it_serves() -> None:
    """The replay runs every table kernel once while it is built (where a stop ends it at
    once), so no stop waits on a numba compile in the serving loop: in a fresh
    interpreter, warming the three table kinds leaves no public kernel uncompiled."""
    code = (
        "import json\n"
        "from numba.core.registry import CPUDispatcher\n"
        "from sguide.common.config import load_config\n"
        "from sguide.services.replay import kernels\n"
        "from sguide.services.replay.service import warm_table_kernels\n"
        "for kind in ('rank', 'proportional', 'uniform'):\n"
        "    warm_table_kernels(load_config(None, [f'replay.kind={kind}']).replay, 124)\n"
        "public = {n: f for n, f in vars(kernels).items()\n"
        "          if isinstance(f, CPUDispatcher) and not n.startswith('_')}\n"
        "print(json.dumps([sorted(public), sorted(n for n, f in public.items() if not f.signatures)]))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    kernel_names, uncompiled = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(kernel_names) >= 5 and uncompiled == [], done.stdout
