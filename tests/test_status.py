"""`sguide status` against a real stack (supervisord, router, replay, learner, one actor on a
free loopback port), and with nothing to answer it. Every wait is bounded."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator

import pytest
from helpers import free_port

from sguide.common.transport.messages import StatsMessage
from sguide.services.stack import Stack, stack_pids
from sguide.services.stack_watch import connect_watch
from sguide.services.status import Seen, StackWatch, one_line, report, weight_lags
from sguide.services.supervisor_conf import StackOptions


def status(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sguide.cli", "status", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """A learning stack with one actor; stopped (and checked for leftovers) afterwards."""
    run_id = f"st-{uuid.uuid4().hex[:8]}"
    opts = StackOptions(
        run_id=run_id,
        run_dir=tmp_path_factory.mktemp("status") / run_id,
        port=free_port(),
        actors=1,
        overrides=["replay.min_size=200", "viz.sink=off"],
    )
    s = Stack(opts)
    s.start()
    opened = None
    try:
        deadline = time.monotonic() + 150
        while True:
            assert s.running() and time.monotonic() < deadline, (
                f"stack did not start learning; logs {s.log_dir}"
            )
            if opened is None:
                opened = connect_watch(opts.endpoint, run_id)
            else:
                opened[1].update()
                snap = opened[1].snapshot()
                if (
                    snap["actors_alive"] == 1
                    and (snap["learner_step"] or 0) > 0
                    and snap["replay_alive"]
                ):
                    break
            time.sleep(0.2)
        opened[1].close()
        opened[0].close()
        opened = None
        yield s
    finally:
        if opened is not None:
            opened[1].close()
            opened[0].close()
        leftovers = s.stop()
        assert leftovers == [] and stack_pids(s.mark) == []


@pytest.mark.slow
def test_status_json_reports_the_running_stack(stack: Stack) -> None:
    opts = stack.opts
    done = status("--run-id", opts.run_id, "--connect", opts.endpoint, "--json")
    assert done.returncode == 0, done.stderr
    snap = json.loads(done.stdout.strip().splitlines()[-1])
    assert snap["run_id"] == opts.run_id
    assert snap["actors_alive"] == 1 and snap["alive"]["actor"] == ["0"]
    assert snap["alive"]["replay"] and snap["alive"]["learner"]
    assert (
        isinstance(snap["replay_size"], int) and snap["replay_size"] >= 200
    )  # past min_size: learning
    assert isinstance(snap["learner_step"], int) and snap["learner_step"] > 0
    assert isinstance(snap["weight_version"], int) and snap["weight_version"] >= 0
    assert snap["env_steps"] > 0 and snap["env_steps_per_s"] >= 0
    assert snap["learner_updates_per_s"] >= 0 and snap["replay_insert_per_s"] >= 0
    assert snap["actors"]["0"]["alive"] and snap["actors"]["0"]["env_step"] > 0
    assert snap["weight_lag_mean"] is None or snap["weight_lag_mean"] >= 0
    assert snap["guided_success"] is None or 0.0 <= snap["guided_success"] <= 1.0
    assert snap["evaluator_alive"] and "policy_success" in snap  # None before its first evaluation


@pytest.mark.slow
def test_status_text_names_the_parts(stack: Stack) -> None:
    done = status("--run-id", stack.opts.run_id, "--connect", stack.opts.endpoint)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert f"run {stack.opts.run_id}" in out and "actors     1 alive" in out
    assert "replay     size" in out and "learner    step" in out and "weights    version" in out
    assert re.search(r"success    guided success (-|\d\.\d\d) .*policy success (-|\d\.\d\d)", out)


@pytest.mark.slow
def test_status_of_another_run_on_a_live_router_says_nobody_answered(stack: Stack) -> None:
    done = status("--run-id", "nobody-here", "--connect", stack.opts.endpoint, "--timeout", "1")
    assert done.returncode == 1
    assert "no service of run 'nobody-here' answered" in done.stderr and done.stdout == ""


@pytest.mark.slow
def test_status_with_no_router_says_so() -> None:
    port = free_port()
    done = status("--connect", f"tcp/127.0.0.1:{port}", "--timeout", "1")
    assert done.returncode == 1
    assert f"no Zenoh router answered at tcp/127.0.0.1:{port}" in done.stderr and done.stdout == ""


def test_status_refuses_a_bad_run_id() -> None:
    done = status("--run-id", "a/b", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert done.returncode == 2 and "--run-id" in done.stderr


# ----------------------------------------------------------------------------- weight lag


def test_weight_lag_is_measured_from_the_latest_announced_version_never_negative() -> None:
    # The learner's stats said 100, but an actor already holds 300: the learner announced
    # at least 300 by now (its stats were older than the actor's).
    latest, lags = weight_lags(100, {"0": 300, "1": 200, "2": None})
    assert latest == 300 and lags == {"0": 0, "1": 100, "2": None}
    assert weight_lags(400, {"0": 300}) == (400, {"0": 100})
    assert weight_lags(None, {"0": 5}) == (5, {"0": 0})  # no learner stats: the actors' newest
    assert weight_lags(None, {"0": None}) == (None, {"0": None})
    assert weight_lags(-1, {"0": -1}) == (-1, {"0": 0})  # nothing broadcast yet


def test_snapshot_reports_no_negative_lag_when_the_learner_stats_are_stale() -> None:
    watch = StackWatch.__new__(StackWatch)  # the summary only: no session
    now = time.monotonic()
    watch.run_id = "lag"
    watch.beats, watch.started = {}, now
    watch.alive = {("learner", "0"), ("actor", "0"), ("actor", "1")}
    watch.seen = {
        ("learner", "0"): Seen(
            StatsMessage("learner", "0", 1.0, {"step": 120, "weight_version": 100}), now - 1
        ),
        ("actor", "0"): Seen(
            StatsMessage("actor", "0", 2.0, {"env_step": 9, "weight_version": 200}), now
        ),
        ("actor", "1"): Seen(
            StatsMessage("actor", "1", 2.0, {"env_step": 9, "weight_version": 150}), now
        ),
    }
    snap = watch.snapshot()
    assert snap["weight_version"] == 200
    assert snap["actors"]["0"]["weight_lag"] == 0 and snap["actors"]["1"]["weight_lag"] == 50
    assert snap["actor_weight_lag_max"] == 50


def test_guided_and_policy_success_come_from_the_learner_and_the_evaluator() -> None:
    watch = StackWatch.__new__(StackWatch)  # the summary only: no session
    now = time.monotonic()
    watch.run_id = "both"
    watch.beats, watch.started = {}, now
    watch.alive = {("learner", "0"), ("evaluator", "0"), ("actor", "0")}
    watch.seen = {
        ("learner", "0"): Seen(StatsMessage("learner", "0", 1.0, {"success_rate": 0.9}), now),
        ("actor", "0"): Seen(StatsMessage("actor", "0", 1.0, {"success_rate": 0.8}), now),
        ("evaluator", "0"): Seen(
            StatsMessage(
                "evaluator",
                "0",
                1.0,
                {"policy_success": 0.42, "policy_best_success": 0.6, "eval_learner_step": 5000},
            ),
            now,
        ),
    }
    snap = watch.snapshot()
    assert snap["guided_success"] == 0.9 and snap["actors"]["0"]["guided_success"] == 0.8
    assert snap["policy_success"] == 0.42 and snap["policy_best_success"] == 0.6
    assert snap["policy_eval_learner_step"] == 5000
    assert one_line(snap).endswith("| guided success 0.90 | policy success 0.42")
    text = report(snap, ["tcp/127.0.0.1:7447"])
    assert "guided success 0.90" in text and "policy success 0.42 (DDPG alone, best 0.60" in text
    del watch.seen[("evaluator", "0")]  # no evaluation heard yet: a dash, not a zero
    assert one_line(watch.snapshot()).endswith("| policy success -")
