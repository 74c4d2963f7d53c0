import numpy as np

from psreg_jax.config import config_with
from psreg_jax.data.pipeline import augment, make_dataset
from psreg_jax.data.synthetic import SyntheticPairs

PYR = ("pyramid.patch_size=32", "pyramid.bucket_multiple=64")


def _take(it, n):
    return [next(it) for _ in range(n)]


def test_deterministic_and_resumable():
    src = SyntheticPairs(6, points=800)
    cfg = config_with(*PYR, "data.batch_size=2", "seed=3", "prior.train_source='gt'")
    a = _take(iter(make_dataset(src, cfg)), 3)
    b = _take(iter(make_dataset(src, cfg)), 3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.index, y.index)
        np.testing.assert_array_equal(x.batch.pyramid.points[0], y.batch.pyramid.points[0])
        np.testing.assert_array_equal(x.batch.targets.target_ref_idx, y.batch.targets.target_ref_idx)
    it = iter(make_dataset(src, cfg))
    _take(it, 1)
    state = it.get_state()
    expected = _take(it, 2)
    resumed = iter(make_dataset(src, cfg))
    resumed.set_state(state)
    for x, y in zip(expected, _take(resumed, 2)):
        np.testing.assert_array_equal(x.index, y.index)
        np.testing.assert_array_equal(x.batch.pyramid.points[1], y.batch.pyramid.points[1])
    other = _take(iter(make_dataset(src, config_with(*PYR, "data.batch_size=2", "seed=4"))), 1)[0]
    assert not np.array_equal(other.batch.pyramid.points[0], a[0].batch.pyramid.points[0])


def test_batch_contents():
    cfg = config_with(*PYR, "data.batch_size=2", "seed=0", "prior.train_source='gt'", "data.num_targets=16")
    loaded = next(iter(make_dataset(SyntheticPairs(4, points=800), cfg)))
    pyr, t, prior = loaded.batch.pyramid, loaded.batch.targets, loaded.batch.prior
    assert pyr.points[0].shape[:2] == (2, 2) and t.transform.shape == (2, 4, 4)
    assert t.target_ref_idx.shape == (2, 16) and t.gt_mask.any(axis=1).all()
    assert prior.mask.any(axis=1).all() and prior.anchor_masks.shape[:2] == (2, 2)
    assert loaded.index.shape == (2,) and not loaded.prior_replaced.any()  # a gt prior is never replaced
    # ground truth consistent with the augmented clouds: gt pairs' superpoints are close after T
    for b in range(2):
        tb = t.transform[b]
        m = t.gt_mask[b] & (t.gt_overlaps[b] > 0.3)
        r = pyr.points[-1][b, 0][t.gt_ref_idx[b][m]]
        s = pyr.points[-1][b, 1][t.gt_src_idx[b][m]] @ tb[:3, :3].T + tb[:3, 3]
        assert np.median(np.linalg.norm(r - s, axis=1)) < 0.3


def test_augmentation_keeps_the_ground_truth_consistent():
    sample = SyntheticPairs(1, points=600)[0]
    out = augment(sample, np.random.default_rng(0), 1.0, 0.0)
    t0, t1 = sample["transform"], out["transform"]
    # the same physical src point maps to the same ref point before and after
    before = sample["src_points"][:5] @ t0[:3, :3].T + t0[:3, 3]
    after = out["src_points"][:5] @ t1[:3, :3].T + t1[:3, 3]
    ref_changed = not np.allclose(out["ref_points"], sample["ref_points"])
    if ref_changed:  # ref was rotated by R_aug: after = R_aug before
        r_aug = out["ref_points"][:3].T @ np.linalg.pinv(sample["ref_points"][:3].T)
        np.testing.assert_allclose(after, before @ r_aug.T, atol=1e-6)
    else:
        np.testing.assert_allclose(after, before, atol=1e-6)


class _CountingPairs(SyntheticPairs):
    """Counts the pairs the pipeline has read (from any reader thread)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.reads = 0

    def __getitem__(self, i):
        self.reads += 1
        return super().__getitem__(i)


def test_the_pipeline_reads_only_data_prefetch_batches_ahead():
    """grain's own defaults (16 threads, 500 elements) would preprocess the whole epoch ahead here,
    contending with the training step for the cores and holding every batch in memory."""
    import time

    for threads, prefetch in ((1, 2), (0, 0)):
        src = _CountingPairs(40, points=800)
        cfg = config_with(*PYR, "data.batch_size=1", "seed=0", "prior.train_source='gt'",
                          f"data.read_threads={threads}", f"data.prefetch={prefetch}")
        it = iter(make_dataset(src, cfg))
        _take(it, 3)
        time.sleep(1.0)  # time for reader threads to run ahead if they were allowed to
        assert 3 <= src.reads <= 3 + prefetch + threads, (threads, prefetch, src.reads)
    wide = _CountingPairs(40, points=800)
    it = iter(make_dataset(wide, config_with(*PYR, "data.batch_size=1", "seed=0", "prior.train_source='gt'",
                                             "data.read_threads=2", "data.prefetch=12")))
    _take(it, 1)
    deadline = time.time() + 30
    while wide.reads < 10 and time.time() < deadline:  # and the setting is what bounds it
        time.sleep(0.1)
    assert 10 <= wide.reads <= 1 + 12 + 2
