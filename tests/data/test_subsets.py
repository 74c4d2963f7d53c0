"""Scene-stratified pair subsets: seeded, nested, every scene its share."""

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from psreg_jax.data.subsets import pair_subset


class Source:
    def __init__(self, sizes):
        self.pairs = [SimpleNamespace(scene=f"scene_{k}") for k, m in enumerate(sizes) for _ in range(m)]

    def __len__(self):
        return len(self.pairs)


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.integers(1, 40), min_size=1, max_size=8), frac=st.floats(0.0, 1.0), seed=st.integers(0, 5))
def test_each_scene_gets_its_share_to_within_one_pair(sizes, frac, seed):
    src = Source(sizes)
    n = int(round(frac * len(src)))
    idx = pair_subset(src, n, seed)
    assert len(idx) == n and len(set(idx.tolist())) == n and np.all(np.diff(idx) > 0)
    scenes = np.array([p.scene for p in src.pairs])[idx]
    for k, m in enumerate(sizes):
        share = m * n / len(src)
        assert np.floor(share) - 1 <= np.sum(scenes == f"scene_{k}") <= np.ceil(share) + 1


@settings(max_examples=30, deadline=None)
@given(sizes=st.lists(st.integers(1, 30), min_size=1, max_size=6), seed=st.integers(0, 5))
def test_a_larger_subset_holds_every_pair_of_a_smaller_one(sizes, seed):
    src = Source(sizes)
    previous: set[int] = set()
    for n in range(len(src) + 1):
        now = set(pair_subset(src, n, seed).tolist())
        assert previous <= now
        previous = now


def test_the_draw_is_seeded_and_not_evenly_spaced():
    src = Source([48, 48])
    a, b = pair_subset(src, 24, 0), pair_subset(src, 24, 0)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, pair_subset(src, 24, 1))
    # evenly spaced indices would take every fourth pair; the draw does not alias with the ordering
    assert len(set(np.diff(a).tolist())) > 2


def test_all_pairs_without_a_limit_and_a_source_without_scenes():
    assert pair_subset(range(7), None).tolist() == list(range(7))
    assert pair_subset(range(7), 100).tolist() == list(range(7))
    assert len(pair_subset(range(50), 10)) == 10
    with pytest.raises(ValueError, match="n >= 0"):
        pair_subset(range(5), -1)
