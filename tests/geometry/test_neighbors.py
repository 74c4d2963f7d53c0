import numpy as np
import pytest

from psreg_jax.geometry import calibrate_neighbor_limits, radius_neighbors
from psreg_jax.geometry.grid import grid_subsample
from psreg_jax.geometry.neighbors import histogram_size


def brute_force_neighbors(q, s, r, k):
    d2 = ((q[:, None, :].astype(np.float32) - s[None].astype(np.float32)) ** 2).sum(-1)
    out = np.full((len(q), k), len(s), dtype=np.int64)
    for i in range(len(q)):
        idx = np.flatnonzero(d2[i] < np.float32(r) * np.float32(r))
        idx = idx[np.lexsort((idx, d2[i, idx]))][:k]
        out[i, : len(idx)] = idx
    return out


@pytest.mark.parametrize("k", [1, 5, 40])
def test_matches_brute_force_sorted_truncated_shadow(k):
    rng = np.random.default_rng(k)
    s = rng.uniform(0, 1, size=(400, 3)).astype(np.float32)
    q = rng.uniform(-0.2, 1.2, size=(150, 3)).astype(np.float32)
    got = radius_neighbors(q, s, 0.15, k)
    assert got.dtype == np.int32 and got.shape == (150, k)
    np.testing.assert_array_equal(got, brute_force_neighbors(q, s, 0.15, k))


def test_bound_is_strict_and_far_queries_get_shadow():
    s = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0]])
    got = radius_neighbors(np.vstack([s, [[50.0, 50, 50]]]), s, 1.0, 3)
    np.testing.assert_array_equal(got, [[0, 3, 3], [1, 3, 3], [2, 3, 3], [3, 3, 3]])


def test_rejects_bad_radius_and_limit():
    s = np.zeros((4, 3))
    with pytest.raises(ValueError, match="radius"):
        radius_neighbors(s, s, 0.0, 3)
    with pytest.raises(ValueError, match="limit"):
        radius_neighbors(s, s, 1.0, 0)


def reference_calibration(clouds, num_stages, v, r, keep_ratio=0.8, threshold=2000):
    """A literal transcription of GeoTransformer's calibrate_neighbors_stack_mode on brute force."""
    hist_n = int(np.ceil(4 / 3 * np.pi * (r / v + 1) ** 3))
    hists = np.zeros((num_stages, hist_n), dtype=np.int64)
    for pair in clouds:
        for cloud in pair:
            pts, vs, rs = cloud.astype(np.float32), v, r
            for s in range(num_stages):
                if s > 0:
                    vs *= 2
                    pts = grid_subsample(pts, vs)
                table = brute_force_neighbors(pts, pts, rs, hist_n)
                counts = (table < len(pts)).sum(1)
                hists[s] += np.bincount(counts, minlength=hist_n)[:hist_n]
                rs *= 2
        if hists.sum(1).min() > threshold:
            break
    cum = np.cumsum(hists.T, axis=0)
    return list(np.sum(cum < keep_ratio * cum[hist_n - 1, :], axis=0))


def test_calibration_equals_reference_algorithm(small_pair):
    ref, src, _ = small_pair
    pairs = [(ref[:900], src[:900]), (ref[900:], src[900:])]
    got = calibrate_neighbor_limits(pairs, 3, 0.025, 0.0625, progress=False)
    want = reference_calibration(pairs, 3, 0.025, 0.0625)
    assert got == [int(w) for w in want]
    assert histogram_size(0.025, 0.0625) == 180


def test_calibration_never_returns_zero_for_tiny_clouds():
    # 300 points in a 3 cm ball: every point sees more than h = 180 neighbours at stage 0, so the
    # reference's histogram stays empty and it returns 0 (GeoTransformer issue #52)
    rng = np.random.default_rng(0)
    clouds = [(rng.uniform(-0.017, 0.017, size=(300, 3)),) for _ in range(3)]
    want = reference_calibration(clouds, 4, 0.025, 0.0625)
    assert 0 in want  # the reference bug reproduces on this input
    got = calibrate_neighbor_limits(clouds, 4, 0.025, 0.0625, progress=False)
    assert min(got) >= 1
    assert got[0] == 180  # saturated stage: everything is kept
    assert got[1:] == [int(w) for w in want[1:]]  # unaffected stages agree with the reference


def test_the_parallel_search_prints_no_threading_layer_warning():
    """numba would try an old TBB first and warn in every process; the search asks for OpenMP first."""
    import subprocess
    import sys

    code = ("import numpy as np, numba; from psreg_jax.geometry.neighbors import radius_neighbors; "
            "p = np.random.default_rng(0).random((3000, 3), dtype=np.float32); radius_neighbors(p, p, 0.1, 8); "
            "print(numba.threading_layer())")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "TBB" not in proc.stderr and "NumbaWarning" not in proc.stderr, proc.stderr
    assert proc.stdout.strip() in ("omp", "workqueue", "tbb")
