import numpy as np
import pytest

from psreg_jax.geometry import grid_subsample


def brute_force_subsample(points, v):
    origin = np.floor(points.min(0) / v) * v
    keys = np.floor((points - origin) / v).astype(np.int64)
    out = {}
    for k, p in zip(map(tuple, keys), points):
        out.setdefault(k, []).append(p)
    return np.array([np.mean(ps, axis=0) for _, ps in sorted(out.items())])


def test_barycentres_match_brute_force():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1.3, 2.1, size=(500, 3))
    got = grid_subsample(pts, 0.37)
    want = brute_force_subsample(pts, 0.37)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_origin_is_floor_of_min_over_voxel():
    # two points 0.3 apart straddle the voxel boundary at 1.0 (origin floor(0.85/0.5)*0.5 = 0.5)
    pts = np.array([[0.85, 0.0, 0.0], [1.15, 0.0, 0.0]])
    assert grid_subsample(pts, 0.5).shape[0] == 2
    # with the origin at min itself they would share the voxel [0.85, 1.35)
    assert grid_subsample(pts, 0.5)[0, 0] == pytest.approx(0.85)


def test_inverse_maps_points_to_their_voxel():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(300, 3))
    centres, inv = grid_subsample(pts, 0.5, return_inverse=True)
    for j in range(centres.shape[0]):
        np.testing.assert_allclose(centres[j], pts[inv == j].mean(0), atol=1e-6)


@pytest.mark.parametrize("voxel", [0.0, -1.0, float("nan"), float("inf")])
def test_rejects_bad_voxel_size(voxel):
    with pytest.raises(ValueError, match="voxel_size"):
        grid_subsample(np.zeros((3, 3)), voxel)
