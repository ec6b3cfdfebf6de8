"""`sguide bench fuzz`, short: mutated messages on every key of a real training stack and
on the ROS 2 topics of a robot actor (robot-sim behind them) joined to its run."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from sguide.bench.fuzz import ROBOT_ACTOR, run_fuzz
from sguide.bench.fuzz_targets import (
    KEY_NAMES,
    ROS_KEY_NAMES,
    ROS_TOPICS,
    ros_targets,
    targets,
)
from sguide.bench.mutate import CdrMutator, Mutator
from sguide.common.transport import messages as m
from sguide.common.transport import ros2
from sguide.common.transport.messages import ros_rejected_stat

MESSAGES = 40  # per key
LATEST_ONLY = ("weights", "limiter")  # receivers keep the newest few: a pause may drop some


@pytest.mark.slow
def test_fuzzed_keys_are_all_rejected_and_the_stack_keeps_training() -> None:
    result = run_fuzz(MESSAGES, actors=1, seed=3, warmup=150.0, overrides=["replay.min_size=200"])
    assert result["crashes"] == 0, result
    assert result["training_advanced"] is True, result
    assert set(result["per_key"]) == set(KEY_NAMES) | set(ROS_KEY_NAMES)
    for name, r in result["per_key"].items():
        assert r["sent"] == MESSAGES, (name, r)
        assert r["decoder_errors"] == 0, (name, r)
        # every receiver of the key: no more counted than sent (nothing else is rejected)
        assert r["by_receiver"] and max(r["by_receiver"].values()) <= MESSAGES, (name, r)
        if name in LATEST_ONLY:
            assert r["rejected"] >= 0.8 * MESSAGES, (name, r)
        else:
            assert r["rejected"] == MESSAGES, (name, r)
    for name, (topic, _msgtype) in ROS_TOPICS.items():  # the robot actor alone counts them
        counter = f"actor/{ROBOT_ACTOR} {ros_rejected_stat(topic)}"
        assert result["per_key"][name]["by_receiver"] == {counter: MESSAGES}, (name, result)
    assert result["per_key"]["sample"]["sample_ok_replies"] == 0
    # router, replay, learner, evaluator and the actor, all still running; robot-sim and
    # the robot actor too
    assert result["services_alive"] == 7, result


def test_ros_mutations_pass_or_fail_the_robot_actors_own_checks() -> None:
    """Each ROS key's valid message passes the actor's checks (decoder and `refusal`);
    another type's message and the type's bad cases are refused; every mutation is either
    taken (the bench skips it) or refused with a RosDecodeError, never another exception."""
    targets = ros_targets()
    assert [t.name for t in targets] == list(ROS_KEY_NAMES)
    for target in targets:
        target.decode(target.valid)
        mutator = target.mutator(0)
        assert isinstance(mutator, CdrMutator)
        for payload in mutator.others + mutator.bad_fields:
            with pytest.raises(ros2.RosDecodeError):
                target.decode(payload)
        outcomes = mutation_outcomes(mutator, target.decode, ros2.RosDecodeError, 300)
        assert {"truncated", "wrong_type", "empty", "random_bytes"} <= set(outcomes), outcomes
        assert outcomes["taken"] < 150, (target.name, outcomes)


def test_mutations_reach_the_batching_fields_valid_and_invalid() -> None:
    """The sample query asks for 2 batches and the priorities hold 2 updates, so the
    mutations hit `batches` / `updates` too: some stay valid (the bench skips them), others
    are rejected by the decoders naming the field; nothing raises another exception."""
    by_name = {t.name: t for t in targets("fuzz", 124)}
    for name, field in (("sample", "batches"), ("priorities", "updates")):
        target = by_name[name]
        assert getattr(target.decode(target.valid), field) == 2
        outcomes = mutation_outcomes(
            Mutator(target.valid, 0), target.decode, m.MessageError, 400, naming=field
        )
        assert outcomes["taken"] > 0 and outcomes.total() > outcomes["taken"], (name, outcomes)
        assert outcomes[f"rejected naming {field}"] > 0, (name, outcomes)


def mutation_outcomes(
    mutator, decode, error: type[Exception], n: int, naming: str | None = None
) -> Counter[str]:
    """`n` mutations decoded: "taken" for those that decode, else the mutation's name (any
    exception but `error` fails the test); with `naming`, also how many errors name it."""
    outcomes: Counter[str] = Counter()
    for _ in range(n):
        mutation, payload = mutator.mutate()
        try:
            with np.errstate(all="ignore"):
                decode(payload)
            outcomes["taken"] += 1
        except error as e:
            outcomes[mutation] += 1
            if naming is not None:
                outcomes[f"rejected naming {naming}"] += repr(naming) in str(e)
    return outcomes
