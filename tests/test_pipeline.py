import numpy as np

from psreg_jax.data.pipeline import PipelineConfig, SyntheticPairs, augment, make_dataset
from psreg_jax.geometry import BucketRule, PyramidConfig

PYR = PyramidConfig(patch_size=32)


def _take(it, n):
    return [next(it) for _ in range(n)]


def test_deterministic_and_resumable():
    src = SyntheticPairs(6, points=800)
    cfg = PipelineConfig(batch_size=2, seed=3, prior="gt")
    a = _take(iter(make_dataset(src, PYR, BucketRule(64), cfg)), 3)
    b = _take(iter(make_dataset(src, PYR, BucketRule(64), cfg)), 3)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x["index"], y["index"])
        np.testing.assert_array_equal(x["points"][0], y["points"][0])
        np.testing.assert_array_equal(x["target_ref_idx"], y["target_ref_idx"])
    it = iter(make_dataset(src, PYR, BucketRule(64), cfg))
    _take(it, 1)
    state = it.get_state()
    expected = _take(it, 2)
    resumed = iter(make_dataset(src, PYR, BucketRule(64), cfg))
    resumed.set_state(state)
    for x, y in zip(expected, _take(resumed, 2)):
        np.testing.assert_array_equal(x["index"], y["index"])
        np.testing.assert_array_equal(x["points"][1], y["points"][1])
    other = _take(iter(make_dataset(src, PYR, BucketRule(64), PipelineConfig(batch_size=2, seed=4))), 1)[0]
    assert not np.array_equal(other["points"][0], a[0]["points"][0])


def test_batch_contents():
    cfg = PipelineConfig(batch_size=2, seed=0, prior="gt", num_targets=16)
    batch = next(iter(make_dataset(SyntheticPairs(4, points=800), PYR, BucketRule(64), cfg)))
    assert batch["points"][0].shape[:2] == (2, 2) and batch["transform"].shape == (2, 4, 4)
    assert batch["target_ref_idx"].shape == (2, 16) and batch["gt_mask"].any(axis=1).all()
    assert batch["prior_mask"].any(axis=1).all() and batch["anchor_masks"].shape[:2] == (2, 2)
    # ground truth consistent with the augmented clouds: gt pairs' superpoints are close after T
    for b in range(2):
        t = batch["transform"][b]
        m = batch["gt_mask"][b] & (batch["gt_overlaps"][b] > 0.3)
        r = batch["points"][-1][b, 0][batch["gt_ref_idx"][b][m]]
        s = batch["points"][-1][b, 1][batch["gt_src_idx"][b][m]] @ t[:3, :3].T + t[:3, 3]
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
