"""Services refuse what other experience made: real processes on 127.0.0.1.

A mis-configured actor's chunks never enter the replay, and the replay's log names the
field; a learner of other experience refuses the replay's batches and the actors' episodes,
an actor refuses its weights (each naming the field), and `sguide status` flags who
differs from the learner.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from helpers import Stack, make_chunk
from test_services import publish_until_counted

from sguide.common.config import Config
from sguide.common.experience import Experience
from sguide.common.transport import bus, keys
from sguide.common.transport import messages as m

pytestmark = pytest.mark.slow  # several real service processes

QUIET = ["--set", "viz.sink=off", "--set", "replay_service.stats_every_s=0.2"]
FINGERPRINT = Experience.of(Config()).fingerprint


def test_a_misconfigured_actor_is_refused_at_its_first_chunk_and_the_log_names_the_field(
    tmp_path: Path, free_port: int
) -> None:
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()
        stack.start_service("replay", "replay", *QUIET)
        # A chunk of this experience, and one from before fingerprints and per-transition
        # discounts (an older actor's outbox): both go in.
        good = make_chunk(5, 0, 20, 1)
        good.fingerprint = FINGERPRINT
        pub = bus.declare_publisher(stack.session, keys.transitions(stack.run_id, 5))
        publish_until_counted(
            stack, pub, good, lambda: stack.values("replay").get("actor.5.chunks") == 1
        )
        old = msgpack.unpackb(m.encode(make_chunk(6, 0, 20, 2)), raw=False)
        del old["discount"]
        bus.declare_publisher(stack.session, keys.transitions(stack.run_id, 6)).put(
            msgpack.packb(old)
        )
        stack.wait_for("the old chunk", lambda: stack.values("replay").get("actor.6.chunks") == 1)
        # An actor on another laser encoding: the same observation width, other meaning.
        stack.start_service(
            "actor", "actor", "--id", "1", "--steps", "40", "--set", "sim.laser_scale=linear",
            "--set", "actor.chunk=10", "--set", "actor.weights_wait_s=0",
            "--set", "actor.deliver_s=0", "--set", "actor.drain_s=0", *QUIET,
        )  # fmt: skip
        stack.wait_for(
            "its chunks refused",
            lambda: stack.values("replay").get("refused_experience", 0) >= 2,
        )
        r = stack.values("replay")
        assert "actor.1.transitions" not in r and "actor.1.chunks" not in r  # none went in
        assert r["inserted"] == 40 and r["rejected"] == 0  # refused, not malformed
        lines = [line for line in stack.log("replay").splitlines() if "from actor 1" in line]
        assert 1 <= len(lines) <= 2, lines  # one per actor (two if it announced late)
        assert re.search(
            r'fields that differ: sim\.laser_scale \(here "log", there "linear"\)', lines[-1]
        )
    finally:
        stack.close()


def test_a_learner_of_other_experience_refuses_the_replay_and_its_actor_refuses_the_weights(
    tmp_path: Path, free_port: int
) -> None:
    stack = Stack(tmp_path, free_port)
    try:
        stack.start_router()
        stack.start_service("replay", "replay", "--set", "replay.min_size=50", *QUIET)
        stack.start_service(
            "learner", "learner", "--set", "ddpg.n_step=1",
            "--set", "learner.stats_every_s=0.2", *QUIET,
        )  # fmt: skip
        stack.start_service(
            "actor", "actor", "--id", "0", "--set", "actor.stats_every_s=0.2", *QUIET
        )
        stack.wait_for(
            "the learner to refuse batches and episodes, the actor the weights",
            lambda: (
                stack.values("learner").get("refused_experience", 0) >= 2
                and stack.values("actor").get("weights_rejected", 0) >= 1
                and stack.values("actor").get("episodes", 0) >= 1
            ),
        )
        assert stack.values("learner")["step"] == 0  # it learned nothing from the replay
        assert stack.values("actor")["weight_version"] == 0  # its own version-0 weights
        learner_log, actor_log = stack.log("learner"), stack.log("actor")
        assert re.search(
            r"refused sampled batches from the replay .*ddpg\.n_step \(here 1, there 3\)",
            learner_log,
        )
        assert re.search(
            r"weights v\d+ made with other experience .*ddpg\.n_step \(here 3, there 1\)", actor_log
        )
        done = subprocess.run(
            [sys.executable, "-m", "sguide.cli", "status", "--run-id", stack.run_id,
             "--connect", stack.endpoint, "--json", "--timeout", "3"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        snap = json.loads(done.stdout)
        learner_fp = snap["services"]["learner/0"]["fingerprint"]
        assert snap["fingerprint"] == learner_fp != FINGERPRINT
        assert snap["flagged"] == {"replay/0": "other-experience", "actor/0": "other-experience"}
        assert snap["services"]["replay/0"]["fingerprint"] == FINGERPRINT
    finally:
        stack.close()
