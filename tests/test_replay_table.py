"""Replay tables: sampling distributions, importance weights, priority updates, the
stale-index guard, FIFO eviction, checkpoints and input validation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sguide.bench import replay as bench_replay
from sguide.common import tensorfile
from sguide.common.config import ReplayConfig
from sguide.common.interfaces import Table
from sguide.common.types import SampledBatch, TransitionBatch
from sguide.services.replay.table import ProportionalTable, RankTable, UniformTable, make_table

OBS_DIM = 3


def batch(n: int, first_id: int = 0) -> TransitionBatch:
    """n transitions whose reward (and obs[:, 0]) is their id, first_id, first_id + 1, ..."""
    ids = np.arange(first_id, first_id + n, dtype=np.float32)
    obs = np.repeat(ids[:, None], OBS_DIM, axis=1)
    return TransitionBatch(
        obs=obs,
        action=np.stack([ids, -ids], axis=1),
        reward=ids,
        next_obs=obs + 0.5,
        done=(ids % 2).astype(np.float32),
        discount=(0.5 + ids / (2 * ids.max(initial=1.0)) * (1 - ids % 2)).astype(np.float32),
        controller=(ids % 3).astype(np.int8),
    )


def draw_counts(
    table, n_batches: int, rng: np.random.Generator, batch_size: int = 32
) -> np.ndarray:
    counts = np.zeros(table.capacity, dtype=np.int64)
    for _ in range(n_batches):
        np.add.at(counts, table.sample(batch_size, rng).indices, 1)
    return counts


def chi_square(counts: np.ndarray, probs: np.ndarray) -> float:
    expected = counts.sum() * probs
    return float(((counts - expected) ** 2 / expected).sum())


def assert_chi_square_ok(counts: np.ndarray, probs: np.ndarray) -> None:
    # Stratified draws vary less than multinomial ones, so the multinomial bound
    # (mean df, sd sqrt(2 df)) is conservative; a wrong distribution lands far above it.
    df = probs.size - 1
    stat = chi_square(counts, probs)
    assert stat < df + 6 * np.sqrt(2 * df), f"chi-square {stat:.1f} for {df} degrees of freedom"


def rank_probs(n: int, alpha: float) -> np.ndarray:
    p = np.arange(1, n + 1, dtype=np.float64) ** -alpha
    return p / p.sum()


# ----------------------------------------------------------------------------- distributions


def test_rank_sampling_frequencies_follow_rank_power_law():
    n, alpha = 200, 0.7
    table = RankTable(n, OBS_DIM, alpha=alpha)
    rng = np.random.default_rng(1)
    priorities = rng.permutation(n).astype(np.float64) + 1.0  # distinct; slot i has rank n+1-p_i
    table.insert(batch(n), priorities)
    table.resort()
    counts = draw_counts(table, 2000, np.random.default_rng(2))
    by_rank = counts[np.argsort(-priorities)]
    assert_chi_square_ok(by_rank, rank_probs(n, alpha))
    assert by_rank[0] > by_rank[1] > by_rank[10] > by_rank[-1]


def test_rank_sampling_is_stratified():
    # One draw from each equal-mass segment: with 32 segments the first (highest-mass)
    # segment always yields one of the top ranks, whatever the rng does.
    n = 1000
    table = RankTable(n, OBS_DIM, alpha=0.7)
    table.insert(batch(n), np.arange(n, dtype=np.float64))  # slot n-1 is rank 1
    table.resort()
    cum = np.cumsum(rank_probs(n, 0.7))
    last_rank_of_first_segment = int(np.searchsorted(cum, 1 / 32)) + 1
    rng = np.random.default_rng(3)
    for _ in range(200):
        first = table.sample(32, rng).indices[0]
        assert n - first <= last_rank_of_first_segment


def test_proportional_sampling_frequencies_follow_priority_power():
    n, alpha, eps = 60, 0.6, 1e-6
    table = ProportionalTable(n, OBS_DIM, alpha=alpha, eps=eps)
    priorities = np.random.default_rng(4).uniform(0.01, 5.0, n)
    table.insert(batch(n), priorities)
    counts = draw_counts(table, 1500, np.random.default_rng(5))
    mass = (priorities + eps) ** alpha
    assert_chi_square_ok(counts, mass / mass.sum())
    assert counts[np.argmax(priorities)] > counts[np.argmin(priorities)]


def test_uniform_sampling_is_uniform_whatever_the_priorities():
    n = 50
    table = UniformTable(n, OBS_DIM)
    table.insert(batch(n), np.geomspace(1e-3, 1e3, n))
    counts = draw_counts(table, 1500, np.random.default_rng(6))
    assert_chi_square_ok(counts, np.full(n, 1 / n))
    assert np.all(table.sample(32, np.random.default_rng(7)).weights == 1.0)


# ----------------------------------------------------------------------------- weights, beta


def test_rank_importance_weights_equal_the_formula():
    n, alpha, beta = 500, 0.7, 0.6
    table = RankTable(n, OBS_DIM, alpha=alpha)
    priorities = np.random.default_rng(8).permutation(n).astype(np.float64)
    table.insert(batch(n), priorities)
    table.resort()
    rank_of_slot = np.empty(n, dtype=np.int64)
    rank_of_slot[np.argsort(-priorities)] = np.arange(1, n + 1)
    s = table.sample(32, np.random.default_rng(9), beta=beta)
    p = rank_probs(n, alpha)[rank_of_slot[s.indices] - 1]
    w = (n * p) ** -beta
    np.testing.assert_allclose(s.weights, w / w.max(), rtol=1e-5)
    assert s.weights.dtype == np.float32 and s.weights.max() == 1.0


def test_proportional_importance_weights_equal_the_formula():
    n, alpha, eps, beta = 100, 0.6, 1e-6, 0.4
    table = ProportionalTable(n, OBS_DIM, alpha=alpha, eps=eps)
    priorities = np.random.default_rng(10).uniform(0.0, 3.0, n)
    table.insert(batch(n), priorities)
    s = table.sample(32, np.random.default_rng(11), beta=beta)
    mass = (priorities + eps) ** alpha
    w = (n * mass[s.indices] / mass.sum()) ** -beta
    np.testing.assert_allclose(s.weights, w / w.max(), rtol=1e-5)


def test_beta_anneals_with_sample_calls_and_caps_at_one():
    table = RankTable(100, OBS_DIM, beta0=0.5, beta_steps=10)
    table.insert(batch(100))
    rng = np.random.default_rng(12)
    seen = []
    for _ in range(14):
        seen.append(table.beta)
        table.sample(8, rng)
    np.testing.assert_allclose(seen[:11], 0.5 + 0.05 * np.arange(11))
    assert seen[11:] == [1.0, 1.0, 1.0]
    table.sample(8, rng, beta=0.0)  # an explicit beta does not stop the schedule's count
    assert table.samples_drawn == 15


# ----------------------------------------------------------------------------- priority updates


def test_raised_priority_becomes_the_most_sampled_at_once():
    n = 1000
    table = RankTable(n, OBS_DIM)
    rng = np.random.default_rng(13)
    table.insert(batch(n), rng.uniform(0.0, 1.0, n))
    table.resort()
    bottom = int(np.argmin(table.priorities(np.arange(n))))
    key = table.store.keys[bottom]
    assert table.update_priorities(np.array([bottom]), np.array([key]), np.array([2.0])) == 1
    counts = draw_counts(table, 300, rng)  # no re-sort in between: the heap fix-up alone
    assert int(np.argmax(counts)) == bottom
    assert table.priorities(np.array([bottom]))[0] == 2.0


def test_lowered_priority_falls_to_the_bottom_after_resort():
    n = 300
    table = RankTable(n, OBS_DIM)
    table.insert(batch(n), np.arange(n, dtype=np.float64) + 1.0)
    table.resort()
    top = n - 1
    before = draw_counts(table, 300, np.random.default_rng(14))[top]
    table.update_priorities(np.array([top]), table.store.keys[[top]], np.array([0.0]))
    table.resort()
    after = draw_counts(table, 300, np.random.default_rng(14))[top]
    expected_after = 300 * 32 * rank_probs(n, 0.7)[-1]
    assert before > 10 * after and after < 5 * expected_after + 5


def test_heap_order_stays_valid_and_resort_is_exact_under_random_operations():
    cap = 257
    table = RankTable(cap, OBS_DIM, resort_every=7)
    rng = np.random.default_rng(15)
    for step in range(150):
        if step % 3 == 0:
            m = int(rng.integers(1, 40))
            pri = None if step % 2 else rng.exponential(1.0, m).round(1)  # ties on purpose
            table.insert(batch(m, step * 100), pri)
        else:
            s = table.sample(16, rng)
            table.update_priorities(s.indices, s.keys, rng.exponential(1.0, 16).round(1))
        size = len(table)
        heap = table.heap_pri[:size]
        assert (heap[(np.arange(1, size) - 1) // 2] >= heap[1:]).all()
        assert np.array_equal(table.slot_pos[table.heap_slot[:size]], np.arange(size))
    table.resort()
    assert (np.diff(table.heap_pri[: len(table)]) <= 0).all()
    stored = table.priorities(np.arange(len(table)))
    np.testing.assert_array_equal(np.sort(stored)[::-1], table.heap_pri[: len(table)])


@pytest.mark.parametrize("cls", [RankTable, ProportionalTable, UniformTable])
def test_stale_indices_are_ignored_and_counted(cls):
    table = cls(10, OBS_DIM)
    table.insert(batch(10), np.ones(10))
    s = table.sample(10, np.random.default_rng(16))
    table.insert(batch(4, first_id=100), np.ones(4))  # overwrites slots 0..3
    overwritten = s.indices < 4
    applied = table.update_priorities(s.indices, s.keys, np.full(10, 7.0))
    assert applied == int((~overwritten).sum())
    assert table.stale_updates == int(overwritten.sum())
    np.testing.assert_array_equal(table.priorities(np.arange(4)), np.ones(4))
    np.testing.assert_array_equal(table.priorities(np.unique(s.indices[~overwritten])), 7.0)


@pytest.mark.parametrize("cls", [RankTable, ProportionalTable, UniformTable])
def test_fifo_eviction_at_capacity(cls):
    table = cls(10, OBS_DIM)
    table.insert(batch(7))
    table.insert(batch(12, first_id=7))  # ids 0..18 inserted; the last 10 are kept
    assert len(table) == 10
    kept = np.sort(table.store.field("reward"))
    np.testing.assert_array_equal(kept, np.arange(9, 19))
    s = table.sample(64, np.random.default_rng(17))
    assert set(s.transitions.reward.tolist()) <= set(range(9, 19))
    t = s.transitions  # every field of a sampled row belongs to the same transition
    np.testing.assert_array_equal(t.obs[:, 0], t.reward)
    np.testing.assert_array_equal(t.action[:, 1], -t.reward)
    np.testing.assert_array_equal(t.next_obs[:, 2], t.reward + 0.5)
    np.testing.assert_array_equal(t.controller, (t.reward % 3).astype(np.int8))
    np.testing.assert_array_equal(s.keys, t.reward.astype(np.int64))  # keys count insertions


@pytest.mark.parametrize("cls", [RankTable, ProportionalTable, UniformTable])
def test_new_items_enter_at_the_current_max_priority(cls):
    table = cls(10, OBS_DIM)
    assert table.max_priority == 1.0
    table.insert(batch(3), np.array([1.0, 5.0, 3.0]))
    table.insert(batch(1, first_id=3))
    assert table.priorities(np.array([3]))[0] == 5.0


def test_rank_new_item_at_max_is_rank_one():
    table = RankTable(100, OBS_DIM)
    table.insert(batch(99), np.linspace(0.0, 2.0, 99))
    table.insert(batch(1, first_id=99))  # ties with the max climb to the root
    counts = draw_counts(table, 200, np.random.default_rng(18))
    assert int(np.argmax(counts)) == 99


# ----------------------------------------------------------------------------- checkpoint


@pytest.mark.parametrize("kind", ["rank", "proportional", "uniform"])
def test_state_dict_round_trip_gives_identical_samples(kind):
    cfg = ReplayConfig(kind=kind, capacity=64, resort_every=5)
    table = make_table(cfg, OBS_DIM)
    rng = np.random.default_rng(19)
    table.insert(batch(50), rng.uniform(0, 2, 50))
    table.insert(batch(30, first_id=50))
    for _ in range(7):
        s = table.sample(16, rng)
        table.update_priorities(s.indices, s.keys, rng.uniform(0, 2, 16).round(1))
    # Through safetensors bytes, as a checkpoint holds it (the state's arrays are strided
    # views of the table: tensorfile writes them slice by slice).
    state, _ = tensorfile.loads(tensorfile.dumps(table.state_dict()))
    restored = make_table(cfg, OBS_DIM)
    restored.load_state_dict(state)
    rng_a, rng_b = np.random.default_rng(20), np.random.default_rng(20)
    for step in range(12):  # enough updates to cross re-sorts
        a, b = table.sample(16, rng_a), restored.sample(16, rng_b)
        for x, y in zip(a, b, strict=True):
            if isinstance(x, TransitionBatch):
                for u, v in zip(x, y, strict=True):
                    np.testing.assert_array_equal(u, v)
            else:
                np.testing.assert_array_equal(x, y)
        new = np.random.default_rng(step).uniform(0, 2, 16)
        assert table.update_priorities(a.indices, a.keys, new) == restored.update_priorities(
            b.indices, b.keys, new
        )
        if step == 5:
            table.insert(batch(5, first_id=1000))
            restored.insert(batch(5, first_id=1000))


def test_load_state_dict_rejects_another_kind_or_capacity():
    rank = RankTable(20, OBS_DIM)
    rank.insert(batch(5))
    with pytest.raises(ValueError, match="rank"):
        ProportionalTable(20, OBS_DIM).load_state_dict(rank.state_dict())
    with pytest.raises(ValueError, match="capacity"):
        RankTable(30, OBS_DIM).load_state_dict(rank.state_dict())


@pytest.mark.parametrize(
    ("key", "corrupt", "message"),
    [
        ("rank.heap_slot", lambda a: np.zeros_like(a), "permutation"),
        ("rank.heap_pri", lambda a: a[::-1].copy(), "heap order"),
        ("store.reward", lambda a: a[:-1], "store.reward"),
        ("table.kind", None, "lacks"),
    ],
)
def test_load_of_a_corrupt_state_raises_and_leaves_the_table_as_it_was(key, corrupt, message):
    source = RankTable(20, OBS_DIM)
    source.insert(batch(12), np.arange(12, dtype=np.float64))
    state = source.state_dict()
    if corrupt is None:
        del state[key]
    else:
        state[key] = corrupt(state[key])
    target = RankTable(20, OBS_DIM)
    target.insert(batch(5, first_id=50), np.ones(5))
    before = target.state_dict()
    with pytest.raises(ValueError, match=message):
        target.load_state_dict(state)
    after = target.state_dict()
    for k in before:
        np.testing.assert_array_equal(before[k], after[k], err_msg=k)


def test_obs_dim_taken_from_first_insert_and_restored():
    table = RankTable(8)
    table.insert(batch(3))
    assert table.store.obs_dim == OBS_DIM
    restored = RankTable(8)
    restored.load_state_dict(table.state_dict())
    assert restored.store.obs_dim == OBS_DIM and len(restored) == 3


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("cls", [RankTable, ProportionalTable, UniformTable])
@pytest.mark.parametrize(
    ("bad", "message"),
    [(np.nan, "NaN"), (np.inf, "inf"), (-1.0, ">= 0")],
)
def test_bad_priorities_are_rejected_and_the_table_is_intact(cls, bad, message):
    table = cls(16, OBS_DIM)
    table.insert(batch(10), np.arange(10, dtype=np.float64))
    s = table.sample(4, np.random.default_rng(21))
    before = {k: v.copy() for k, v in table.state_dict().items()}
    priorities = np.array([1.0, bad, 2.0, 3.0])
    with pytest.raises(ValueError, match=message):
        table.update_priorities(s.indices, s.keys, priorities)
    with pytest.raises(ValueError, match=message):
        table.insert(batch(4, first_id=10), priorities)
    after = table.state_dict()
    assert before.keys() == after.keys()
    for k in before:
        np.testing.assert_array_equal(before[k], after[k], err_msg=k)


def test_malformed_calls_name_the_problem():
    table = RankTable(16, OBS_DIM)
    with pytest.raises(ValueError, match="empty"):
        table.sample(4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="next_obs"):
        b = batch(4)
        table.insert(
            TransitionBatch(
                b.obs, b.action, b.reward, b.next_obs[:, :2], b.done, b.discount, b.controller
            )
        )
    with pytest.raises(ValueError, match="shape"):
        table.insert(batch(4), np.ones(3))
    table.insert(batch(4))
    with pytest.raises(ValueError, match="indices must be in"):
        table.update_priorities(np.array([16]), np.array([0]), np.array([1.0]))
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        table.update_priorities(np.array([0, 1]), np.array([0]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="float32"):
        table.update_priorities(np.array([0]), np.array([0]), np.array([1e300]))


def test_make_table_builds_each_kind_from_config():
    cfg = ReplayConfig(
        capacity=40, alpha=0.5, alpha_proportional=0.3, beta0_proportional=0.2, eps=0.01
    )
    rank = make_table(cfg, OBS_DIM)
    assert isinstance(rank, RankTable) and rank.alpha == 0.5 and rank.beta == cfg.beta0
    cfg.kind = "proportional"
    prop = make_table(cfg, OBS_DIM)
    assert isinstance(prop, ProportionalTable) and (prop.alpha, prop.beta, prop.eps) == (
        0.3,
        0.2,
        0.01,
    )
    cfg.kind = "uniform"
    assert isinstance(make_table(cfg, OBS_DIM), UniformTable)
    for table in (rank, prop):
        assert isinstance(table, Table)
        table.insert(batch(5))
        assert isinstance(table.sample(4, np.random.default_rng(0)), SampledBatch)
    cfg.kind = "lifo"
    with pytest.raises(ValueError, match="lifo"):
        make_table(cfg, OBS_DIM)


# ----------------------------------------------------------------------------- benchmark CLI


def test_bench_replay_prints_one_json_line_with_nulls_for_skipped(capsys):
    rc = bench_replay.main(
        ["--capacity", "3000", "--seconds", "0.05", "--repeats", "1", "--only", "rank,proportional"]
    )
    assert rc == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    figures = json.loads(last)
    assert set(figures) == {
        "rank_batches_per_s",
        "proportional_batches_per_s",
        "cpprb_batches_per_s",
        "torchrl_batches_per_s",
        "ratio_to_cpprb",
        "capacity",
        "batch",
    }
    assert figures["rank_batches_per_s"] > 0 and figures["proportional_batches_per_s"] > 0
    assert figures["cpprb_batches_per_s"] is None and figures["ratio_to_cpprb"] is None
    assert (figures["capacity"], figures["batch"]) == (3000, 32)


# ----------------------------------------------------------------------------- obs precision


def depth_like(n: int, dim: int, seed: int) -> TransitionBatch:
    """n transitions with observations in [0, 1] (depth scaled by its range) plus the
    velocities and goal, which may exceed 1."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(0.0, 1.0, (n, dim)).astype(np.float32)
    obs[:, -4:] = rng.uniform(-8.0, 8.0, (n, 4))
    ids = np.arange(n, dtype=np.float32)
    return TransitionBatch(
        obs=obs,
        action=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        reward=ids * 0.001 - 0.0123,  # rewards keep float32 whatever the obs precision
        next_obs=np.roll(obs, 1, axis=0),
        done=(ids % 2).astype(np.float32),
        discount=(0.97 * (1 - ids % 2)).astype(np.float32),
        controller=(ids % 3).astype(np.int8),
    )


def test_depth_worlds_store_observations_in_float16_and_hand_out_float32():
    dim = 200
    cfg = ReplayConfig(capacity=64)
    depth, laser = make_table(cfg, dim, "depth"), make_table(cfg, dim, "laser")
    assert depth.store.rows.dtype["obs"].base == np.float16
    assert laser.store.rows.dtype["obs"].base == np.float32
    # Half the bytes per slot: the two observations dominate a slot.
    assert depth.store.rows.dtype.itemsize < 0.52 * laser.store.rows.dtype.itemsize
    b = depth_like(40, dim, 0)
    for table in (depth, laser):
        table.insert(b)
    slots = np.arange(40)
    got16, got32 = depth.store.gather(slots), laser.store.gather(slots)
    assert got16.obs.dtype == np.float32 and got16.next_obs.dtype == np.float32
    np.testing.assert_array_equal(got32.obs, b.obs)  # float32: exact
    # float16: within half a step (2^-11 relative), never exact for these uniform draws
    np.testing.assert_allclose(got16.obs, b.obs, rtol=2**-11, atol=0)
    np.testing.assert_allclose(got16.next_obs, b.next_obs, rtol=2**-11, atol=0)
    assert not np.array_equal(got16.obs, b.obs)
    for name in ("action", "reward", "done", "discount", "controller"):  # only observations
        np.testing.assert_array_equal(getattr(got16, name), getattr(b, name))
    forced = make_table(ReplayConfig(capacity=64, obs_dtype="float32"), dim, "depth")
    assert forced.store.rows.dtype["obs"].base == np.float32


def test_a_value_float16_cannot_hold_is_refused_and_nothing_is_stored():
    table = make_table(ReplayConfig(capacity=64), 10, "depth")
    table.insert(depth_like(5, 10, 1))
    bad = depth_like(5, 10, 2)
    bad.next_obs[3, 2] = 1e6
    with pytest.raises(ValueError, match=r"next_obs holds \|values\| above 65504.*obs_dtype"):
        table.insert(bad)
    assert len(table) == 5
    ok = depth_like(5, 10, 3)
    ok.obs[0, 0] = np.inf  # not finite: kept as it is (the sensor's own business)
    table.insert(ok)
    assert len(table) == 10


def test_a_float16_table_checkpoint_round_trips_and_a_float32_one_loads_into_it(tmp_path):
    dim = 50
    cfg = ReplayConfig(capacity=64)
    table = make_table(cfg, dim, "depth")
    table.insert(depth_like(60, dim, 4))
    table.insert(depth_like(30, dim, 5))  # wraps the ring
    tensorfile.save(tmp_path / "c.st", "replay", table.state_dict(), {})
    arrays, _ = tensorfile.load(tmp_path / "c.st", "replay")
    assert arrays["store.obs"].dtype == np.float16  # saved as stored: half the bytes
    restored = make_table(cfg, dim, "depth")
    restored.load_state_dict(arrays)
    slots = np.arange(64)
    for u, v in zip(table.store.gather(slots), restored.store.gather(slots), strict=True):
        np.testing.assert_array_equal(u, v)
    # A float32 table's checkpoint (an older depth run) loads into the float16 table.
    wide = make_table(ReplayConfig(capacity=64, obs_dtype="float32"), dim, "depth")
    wide.insert(depth_like(20, dim, 6))
    narrow = make_table(cfg, dim, "depth")
    narrow.load_state_dict(tensorfile.loads(tensorfile.dumps(wide.state_dict()))[0])
    np.testing.assert_allclose(
        narrow.store.gather(np.arange(20)).obs,
        wide.store.gather(np.arange(20)).obs,
        rtol=2**-11,
    )
