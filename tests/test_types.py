"""TransitionBatch: namedtuple helpers work (no __len__ override), size and concat."""

import numpy as np

from sguide.common.types import TransitionBatch


def make_batch(n: int, dim: int = 4, start: float = 0.0) -> TransitionBatch:
    obs = (start + np.arange(n * dim, dtype=np.float32)).reshape(n, dim)
    return TransitionBatch(
        obs=obs,
        action=np.full((n, 2), start, np.float32),
        reward=start + np.arange(n, dtype=np.float32),
        next_obs=obs + 1,
        done=np.zeros(n, np.float32),
        discount=np.full(n, 0.97, np.float32),
        controller=np.arange(n, dtype=np.int8) % 3,
    )


def test_replace_swaps_one_field_and_keeps_the_rest():
    b = make_batch(32)
    reward = -np.ones(32, np.float32)
    r = b._replace(reward=reward)
    assert isinstance(r, TransitionBatch)
    assert r.reward is reward and r.size == 32
    for name in ("obs", "action", "next_obs", "done", "discount", "controller"):
        assert getattr(r, name) is getattr(b, name)
    assert b.reward[0] == 0  # the original is untouched


def test_make_and_len_are_namedtuple_ones():
    b = make_batch(7)
    assert len(b) == len(TransitionBatch._fields) == 7
    assert TransitionBatch._make(list(b)).size == 7


def test_size_counts_transitions():
    assert make_batch(1).size == 1 and make_batch(50).size == 50


def test_concat_concatenates_every_field_in_order():
    a, b = make_batch(3, start=0.0), make_batch(5, start=100.0)
    c = TransitionBatch.concat([a, b])
    assert c.size == 8 and c.obs.shape == (8, 4)
    for name in TransitionBatch._fields:
        got = getattr(c, name)
        assert got.dtype == getattr(a, name).dtype
        np.testing.assert_array_equal(got[:3], getattr(a, name))
        np.testing.assert_array_equal(got[3:], getattr(b, name))
