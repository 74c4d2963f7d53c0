"""Spectral-consistency registration (SC2-PCR's estimator) on generated correspondences."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from psreg_jax.geometry.consistency import spectral_consistency_registration, weighted_kabsch
from psreg_jax.metrics import rotation_error_deg


def _pair(seed: int, m: int = 400, inlier_share: float = 0.1, noise: float = 0.005):
    rng = np.random.default_rng(seed)
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-2, 2, 3)
    src = rng.uniform(-1.5, 1.5, (m, 3))
    ref = src @ t[:3, :3].T + t[:3, 3] + rng.normal(0, noise, (m, 3))
    outliers = rng.random(m) >= inlier_share
    ref[outliers] = rng.uniform(-1.5, 1.5, (int(outliers.sum()), 3)) + t[:3, 3]
    return src, ref, t, ~outliers


@given(st.integers(0, 10_000))
@settings(max_examples=8, deadline=None)
def test_recovers_the_motion_among_nine_outliers_in_ten(seed):
    src, ref, t, inlier = _pair(seed)
    est, count = spectral_consistency_registration(src, ref, 0.05)
    assert rotation_error_deg(est[:3, :3], t[:3, :3]) < 1.0
    assert np.linalg.norm(est[:3, 3] - t[:3, 3]) < 0.02
    assert count >= 0.9 * inlier.sum()


def test_deterministic_and_independent_of_the_order():
    src, ref, t, _ = _pair(3)
    a, _ = spectral_consistency_registration(src, ref, 0.05)
    b, _ = spectral_consistency_registration(src, ref, 0.05)
    np.testing.assert_array_equal(a, b)
    perm = np.random.default_rng(0).permutation(len(src))
    c, _ = spectral_consistency_registration(src[perm], ref[perm], 0.05)
    assert rotation_error_deg(c[:3, :3], a[:3, :3]) < 0.2 and np.linalg.norm(c[:3, 3] - a[:3, 3]) < 0.005


def test_weighted_kabsch_is_exact_on_clean_points_and_ignores_zero_weights():
    src, ref, t, _ = _pair(5, m=50, inlier_share=1.0, noise=0.0)
    ref[:10] += 5.0  # corrupted, weight 0
    w = np.ones(50)
    w[:10] = 0.0
    est = weighted_kabsch(src[None], ref[None], w[None])[0]
    np.testing.assert_allclose(est, t, atol=1e-9)


def test_few_or_malformed_correspondences():
    assert spectral_consistency_registration(np.zeros((2, 3)), np.zeros((2, 3)), 0.05)[1] == 0
    with pytest.raises(ValueError, match="two \\[M, 3\\] arrays of one shape"):
        spectral_consistency_registration(np.zeros((5, 3)), np.zeros((4, 3)), 0.05)
