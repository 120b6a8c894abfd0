"""The sum tree against a naive reference: a plain array, its cumulative sum and brute force."""

import numpy as np
import pytest

from dhc_ros.training.dqn.sumtree import SumTree


def naive_find(priorities: np.ndarray, prefix: np.ndarray) -> np.ndarray:
    return np.searchsorted(np.cumsum(priorities), prefix, side="right")


@pytest.mark.parametrize("capacity", [1, 2, 3, 7, 8, 100, 1000])
def test_totals_min_and_find_match_naive_after_many_updates(capacity):
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    ref = np.zeros(capacity)
    for _ in range(200):
        k = int(rng.integers(1, 20))
        idx = rng.integers(0, capacity, k)
        # Multiples of 1/8 keep every partial sum exact, so the comparison can be exact too.
        values = rng.integers(0, 40, k) / 8.0
        tree.update(idx, values)
        for i, v in zip(idx, values, strict=True):  # the sequential meaning of a batch update
            ref[i] = v
        assert tree.total == ref.sum()
        nonzero = ref[ref > 0]
        assert tree.min == (nonzero.min() if nonzero.size else np.inf)
        assert tree.count == np.count_nonzero(ref)
        np.testing.assert_array_equal(tree.priorities(), ref)
        if ref.sum() > 0:
            prefix = rng.random(50) * ref.sum()
            np.testing.assert_array_equal(tree.find(prefix), naive_find(ref, prefix))
            # Boundaries: exactly at each cumulative sum the next slot starts.
            cums = np.cumsum(ref)[:-1]
            cums = cums[cums < ref.sum()]
            np.testing.assert_array_equal(tree.find(cums), naive_find(ref, cums))


def test_never_samples_empty_slots_and_handles_the_top_end():
    tree = SumTree(10)
    tree.update([2, 5, 9], [1.0, 0.0, 3.0])
    tree.update([5], [0.0])
    got = tree.find([0.0, 0.999, 1.0, 3.999, 4.0, 100.0])
    np.testing.assert_array_equal(got, [2, 2, 9, 9, 9, 9])
    assert tree.get([2, 5, 9]).tolist() == [1.0, 0.0, 3.0]


def test_sampling_frequencies_follow_priorities():
    rng = np.random.default_rng(0)
    tree = SumTree(6)
    p = np.array([1.0, 0.0, 2.0, 3.0, 0.5, 3.5])
    tree.update(np.arange(6), p)
    draws = np.concatenate([tree.sample(64, rng) for _ in range(500)])
    freq = np.bincount(draws, minlength=6) / draws.size
    np.testing.assert_allclose(freq, p / p.sum(), atol=0.01)
    assert freq[1] == 0


def test_float_priorities_agree_with_naive_sampling():
    rng = np.random.default_rng(1)
    tree = SumTree(513)
    ref = np.zeros(513)
    for _ in range(300):
        idx = rng.integers(0, 513, 32)
        values = rng.random(32) ** 3
        tree.update(idx, values)
        for i, v in zip(idx, values, strict=True):
            ref[i] = v
    np.testing.assert_allclose(tree.total, ref.sum(), rtol=1e-12)
    assert tree.min == ref[ref > 0].min()
    prefix = rng.random(2000) * ref.sum()
    got, want = tree.find(prefix), naive_find(ref, prefix)
    # Float sums in a different order may move a draw across a boundary by one rounding error.
    cum = np.cumsum(ref)
    differ = got != want
    assert np.all(np.abs(cum[np.minimum(got, want)][differ] - prefix[differ]) < 1e-9)
    assert differ.mean() < 0.01


def test_bad_input_is_refused():
    tree = SumTree(4)
    with pytest.raises(IndexError, match="out of range"):
        tree.update([4], [1.0])
    with pytest.raises(ValueError, match="finite"):
        tree.update([0], [np.nan])
    with pytest.raises(ValueError, match="empty"):
        tree.find([0.0])
    with pytest.raises(ValueError, match="capacity"):
        SumTree(0)
