"""`sguide bench fuzz`, short: mutated messages on every key of a real training stack."""

from __future__ import annotations

import pytest

from sguide.bench.fuzz import KEY_NAMES, run_fuzz

MESSAGES = 40  # per key
LATEST_ONLY = ("weights", "limiter")  # receivers keep the newest few: a pause may drop some


@pytest.mark.slow
def test_fuzzed_keys_are_all_rejected_and_the_stack_keeps_training() -> None:
    result = run_fuzz(MESSAGES, actors=1, seed=3, warmup=150.0, overrides=["replay.min_size=200"])
    assert result["crashes"] == 0, result
    assert result["training_advanced"] is True, result
    assert set(result["per_key"]) == set(KEY_NAMES)
    for name, r in result["per_key"].items():
        assert r["sent"] == MESSAGES, (name, r)
        assert r["decoder_errors"] == 0, (name, r)
        # every receiver of the key: no more counted than sent (nothing else is rejected)
        assert r["by_receiver"] and max(r["by_receiver"].values()) <= MESSAGES, (name, r)
        if name in LATEST_ONLY:
            assert r["rejected"] >= 0.8 * MESSAGES, (name, r)
        else:
            assert r["rejected"] == MESSAGES, (name, r)
    assert result["per_key"]["sample"]["sample_ok_replies"] == 0
    # router, replay, learner, evaluator and the actor, all still running
    assert result["services_alive"] == 5, result
