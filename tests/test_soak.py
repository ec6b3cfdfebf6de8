"""`sguide bench soak`, short: a real stack trains one minute while its services' memory and
file descriptors are sampled from /proc; nothing is lost, nothing restarts."""

from __future__ import annotations

import subprocess
import sys

import pytest

from sguide.bench.soak import run_soak

SERVICES = {"router", "replay", "learner", "evaluator", "actor_00"}


@pytest.mark.slow
def test_a_one_minute_soak_samples_every_service_and_loses_nothing() -> None:
    result = run_soak(
        1.0,
        actors=1,
        warmup_minutes=0.25,
        every_s=2.0,
        overrides=["replay.min_size=300", "replay.capacity=1000", "viz.sink=off"],
    )
    assert set(result["per_service"]) == SERVICES, result
    # Counting began after the warm-up minutes and once the table was full (1000 rows,
    # reached in seconds), well before the half-run limit.
    assert 0.25 <= result["warmup_minutes"] < 0.5, result
    for name, s in result["per_service"].items():
        assert s["samples"] >= 15, (name, s)  # >= 30 s after the warm-up, every 2 s
        assert s["rss_mb_start"] > 10 and s["rss_mb_end"] > 10, (name, s)  # python + zenoh
        assert s["fds_start"] > 3 and s["fds_end"] > 3, (name, s)  # stdio + sockets
    growths = [s["rss_growth"] for s in result["per_service"].values()]
    assert result["rss_growth_max"] == max(growths)
    fds = [s["fds_end"] - s["fds_start"] for s in result["per_service"].values()]
    assert result["fds_growth_max"] == max(fds)
    assert result["restarts"] == 0, result
    assert result["learner_step"] > 0 and result["env_steps"] > 0
    assert result["chunks_stored"] == result["chunks_sent"] > 0
    assert result["transitions_lost"] == 0 and result["duplicates_stored"] == 0


def test_soak_refuses_a_warm_up_as_long_as_the_run() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "bench", "soak", "--minutes", "1",
         "--warmup-minutes", "1"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert "--warmup-minutes must be >= 0 and below --minutes" in done.stderr
