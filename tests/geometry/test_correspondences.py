import numpy as np
import pytest

from psreg_jax.interop.convert import batch_from_stacked
from psreg_jax.geometry.correspondences import check_rigid_transform, node_correspondences, patch_points


def test_ground_truth_node_correspondences_match_reference(parity_inputs, parity_outputs):
    batch = batch_from_stacked(parity_inputs, 4, 1, 64)
    n = batch.lengths
    args = []
    for c in range(2):
        nodes = batch.points[3][c, : n[c, 3]]
        fine = batch.points[1][c, : n[c, 1]]
        knn, mask = batch.node_knn_indices[c, : n[c, 3]], batch.node_knn_masks[c, : n[c, 3]]
        args.append((nodes, patch_points(fine, knn, mask), mask, batch.node_masks[c, : n[c, 3]]))
    (rn, rp, rm, rnm), (sn, sp, sm, snm) = args
    corr = node_correspondences(rn, sn, rp, sp, rm, sm, parity_inputs["transform"], 0.05, rnm, snm)
    want = parity_outputs["gt_node_corr_indices"]
    assert {tuple(x) for x in np.stack([corr.ref_idx, corr.src_idx], 1)} == {tuple(x) for x in want}
    order = np.lexsort((want[:, 1], want[:, 0]))
    np.testing.assert_array_equal(np.stack([corr.ref_idx, corr.src_idx], 1), want[order])
    np.testing.assert_allclose(corr.overlaps, parity_outputs["gt_node_corr_overlaps"][order], atol=1e-6)


@pytest.mark.parametrize(
    "t,match",
    [(np.eye(3), "4x4"), (np.full((4, 4), np.nan), "non-finite"), (np.diag([2.0, 1, 1, 1]), "not rigid"),
     (np.diag([-1.0, 1, 1, 1]), "not rigid"), (np.vstack([np.eye(4)[:3], [1, 0, 0, 1]]), "last row")],
)
def test_non_rigid_transforms_are_rejected(t, match):
    with pytest.raises(ValueError, match=match):
        check_rigid_transform(t, "prior")


def test_sample_node_targets():
    from psreg_jax.geometry.correspondences import NodeCorrespondences, sample_node_targets

    corr = NodeCorrespondences(np.arange(300, dtype=np.int32), np.arange(300, dtype=np.int32) + 1,
                               np.linspace(0.0, 1.0, 300, dtype=np.float32))
    r, s, v = sample_node_targets(corr, np.random.default_rng(0), 128, 0.1)
    assert v.all() and len(set(r.tolist())) == 128 and np.all(s == r + 1)
    assert np.all(corr.overlaps[r] > 0.1)
    few = NodeCorrespondences(corr.ref_idx[:5], corr.src_idx[:5], np.full(5, 0.5, np.float32))
    r, s, v = sample_node_targets(few, np.random.default_rng(0), 128)
    assert v.sum() == 5 and np.all(r[:5] == np.arange(5))
