"""The maths on their own: Sinkhorn marginals, Procrustes, the tabulated embedding, the KPConv shadow
row, LGR. Each property is checked on small generated inputs (hypothesis where it ranges)."""

import functools
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from conftest import REPO
from psreg_jax.model.embedding import make_row_embedding
from psreg_jax.model.kpconv import kpconv, max_pool
from psreg_jax.model.registration import local_to_global_registration, weighted_procrustes
from psreg_jax.model.sinkhorn import _marginals, log_optimal_transport


# ---------------------------------------------------------------- Sinkhorn


_sinkhorn = jax.jit(lambda s, r, c: log_optimal_transport(s, r, c, 1.0, 200))


@settings(max_examples=15, deadline=None)
@given(m=st.integers(1, 6), n=st.integers(1, 6), seed=st.integers(0, 10**6))
def test_sinkhorn_marginals_with_padding(m, n, seed):
    """Valid rows and columns carry mass 1 each, the dustbin row n and the dustbin column m
    (SuperGlue's marginals scaled by m + n); padded slots carry none."""
    rng = np.random.default_rng(seed)
    k = 6
    scores = jnp.asarray(rng.normal(size=(1, k, k)) * 2, jnp.float32)
    rows, cols = jnp.arange(k)[None] < m, jnp.arange(k)[None] < n
    p = np.exp(np.asarray(_sinkhorn(scores, rows, cols), np.float64))[0]
    np.testing.assert_allclose(p[:m].sum(1), 1.0, atol=1e-4)  # valid rows (converged)
    np.testing.assert_allclose(p[:, :n].sum(0), 1.0, atol=1e-5)  # valid columns (exact after the last step)
    assert p[-1].sum() == pytest.approx(n, abs=1e-4) and p[:, -1].sum() == pytest.approx(m, abs=1e-3)
    assert np.all(p[m:k] == 0.0) and np.all(p[:, n:k] == 0.0)  # padding is inert


@settings(max_examples=10, deadline=None)
@given(m=st.integers(1, 6), n=st.integers(1, 6), seed=st.integers(0, 10**6), domain=st.sampled_from(["scaling", "log"]))
def test_sinkhorn_padding_does_not_change_the_valid_slots(m, n, seed, domain):
    """An m x n patch alone and padded to 8 x 8 (garbage in the padded scores) give the same
    log-assignment on its valid slots and dustbins."""
    rng = np.random.default_rng(seed)
    small = rng.normal(size=(1, m, n)).astype(np.float32) * 3
    big = rng.normal(size=(1, 8, 8)).astype(np.float32) * 50
    big[:, :m, :n] = small
    alone = np.asarray(log_optimal_transport(jnp.asarray(small), jnp.ones((1, m), bool), jnp.ones((1, n), bool),
                                             0.5, 50, domain=domain))[0]
    padded = np.asarray(log_optimal_transport(jnp.asarray(big), jnp.arange(8)[None] < m, jnp.arange(8)[None] < n,
                                              0.5, 50, domain=domain))[0]
    rows, cols = list(range(m)) + [8], list(range(n)) + [8]
    np.testing.assert_allclose(padded[np.ix_(rows, cols)], alone, rtol=0, atol=2e-5)


def test_sinkhorn_prefers_the_high_scores():
    scores = jnp.asarray(np.eye(4) * 10.0, jnp.float32)[None]
    ones = jnp.ones((1, 4), bool)
    p = np.exp(np.asarray(log_optimal_transport(scores, ones, ones, 1.0, 100)))[0]
    assert np.all(np.argmax(p[:4, :4], axis=1) == np.arange(4)) and np.diag(p)[:4].min() > 0.9


@functools.partial(jax.jit, static_argnums=(0, 6, 7))
def _sinkhorn_loss_grads(backward, scores, rows, cols, weights, alpha, domain="log", iterations=30):
    def loss(s, a):
        out = log_optimal_transport(s, rows, cols, a, iterations, backward=backward, domain=domain)
        valid = jnp.pad(rows, ((0, 0), (0, 1)), constant_values=True)[:, :, None] \
            & jnp.pad(cols, ((0, 0), (0, 1)), constant_values=True)[:, None, :]
        return jnp.sum(jnp.where(valid, out * weights, 0.0))  # the losses read valid slots only

    return jax.value_and_grad(loss, argnums=(0, 1))(scores, alpha)


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10**6), scale=st.sampled_from([0.5, 3.0, 10.0]))
def test_sinkhorn_custom_vjp_equals_autodiff(seed, scale):
    """Both domains' hand-written backwards (and reverse mode through the scaling iterations)
    give the log domain's reverse-mode gradients (scores and the dustbin score) on padded
    patches, including one with no valid row; padded scores get none."""
    rng = np.random.default_rng(seed)
    p, k = 4, 7
    scores = jnp.asarray(rng.normal(size=(p, k, k)) * scale, jnp.float32)
    rows = jnp.asarray(rng.random((p, k)) < 0.7).at[0].set(False)
    cols = jnp.asarray(rng.random((p, k)) < 0.8)
    weights = jnp.asarray(rng.normal(size=(p, k + 1, k + 1)), jnp.float32)
    alpha = jnp.float32(rng.normal())
    (ref_loss, (ref_ds, ref_da)) = _sinkhorn_loss_grads("autodiff", scores, rows, cols, weights, alpha)
    # 30 iterations span a full absorption block and a partial one in the scaling domain
    for backward, domain in (("custom", "log"), ("remat", "log"), ("custom", "scaling"), ("autodiff", "scaling")):
        loss, (ds, da) = _sinkhorn_loss_grads(backward, scores, rows, cols, weights, alpha, domain)
        # the scaling domain rounds differently (same iterations): loss within 1e-5 relative
        assert float(loss) == pytest.approx(float(ref_loss), rel=1e-6 if domain == "log" else 1e-5, abs=1e-5)
        # float32 noise of the reverse-mode reference at score scale 10 reaches 1.2e-5 of the largest
        # gradient for the log domain's hand-written backward (42 seeds measured); 3e-5 leaves room
        tol = 3e-5 * max(float(jnp.max(jnp.abs(ref_ds))), 1.0)
        np.testing.assert_allclose(np.asarray(ds), np.asarray(ref_ds), rtol=0, atol=tol)
        assert float(da) == pytest.approx(float(ref_da), rel=1e-4, abs=1e-4)
    pad = ~(np.asarray(rows)[:, :, None] & np.asarray(cols)[:, None, :])
    assert np.all(np.asarray(ds)[pad] == 0.0) and float(jnp.max(jnp.abs(ref_ds))) > 0


def test_sinkhorn_rejects_an_unknown_backward():
    ones = jnp.ones((1, 2), bool)
    with pytest.raises(ValueError, match="backward = 'fast'"):
        log_optimal_transport(jnp.zeros((1, 2, 2)), ones, ones, 1.0, 3, backward="fast")
    with pytest.raises(ValueError, match="domain = 'exp'"):
        log_optimal_transport(jnp.zeros((1, 2, 2)), ones, ones, 1.0, 3, domain="exp")


def _sinkhorn_float64(scores, rows, cols, alpha, iterations):
    """The log-domain iterations in float64 NumPy (the reference both float32 domains approximate)."""
    from scipy.special import logsumexp

    log_mu, log_nu, norm, pad_row, pad_col = (np.asarray(x, np.float64) for x in
                                              _marginals(jnp.asarray(rows), jnp.asarray(cols)))
    p, m, n = scores.shape
    z = np.concatenate([scores.astype(np.float64), np.full((p, m, 1), alpha)], 2)
    z = np.concatenate([z, np.full((p, 1, n + 1), alpha)], 1)
    z = np.where(pad_row[:, :, None].astype(bool) | pad_col[:, None, :].astype(bool), -1e12, z)
    u, v = np.zeros_like(log_mu), np.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - logsumexp(z + v[:, None, :], axis=2)
        v = log_nu - logsumexp(z + u[:, :, None], axis=1)
    return z + u[:, :, None] + v[:, None, :] - norm[:, None, None]


@pytest.mark.parametrize("scale,alpha", [(1.0, 1.0), (10.0, -5.0), (30.0, 20.0), (300.0, 1.0)])
def test_sinkhorn_scaling_domain_matches_a_float64_reference(scale, alpha):
    """The scaling domain (mat-vecs on an absorbed kernel) stays as close to float64 as the
    float32 log domain, on score ranges far beyond a trained model's (|scores| up to ~1000, so
    the first kernel spans e^-2000), with padded rows, an empty patch and a patch with 4 valid
    columns; its log-assignment is finite and padded slots stay at -1e12."""
    rng = np.random.default_rng(int(scale))
    p, k, iterations = 6, 24, 100
    scores = (rng.normal(size=(p, k, k)) * scale).astype(np.float32)
    rows, cols = rng.random((p, k)) < 0.85, rng.random((p, k)) < 0.85
    rows[0], cols[0], cols[2, 4:] = False, False, False
    exact = _sinkhorn_float64(scores, rows, cols, alpha, iterations)
    valid = np.pad(rows, ((0, 0), (0, 1)), constant_values=True)[:, :, None] \
        & np.pad(cols, ((0, 0), (0, 1)), constant_values=True)[:, None, :]
    significant = valid & (exact > -30.0)
    err = {}
    for domain in ("log", "scaling"):
        out = np.asarray(log_optimal_transport(jnp.asarray(scores), jnp.asarray(rows), jnp.asarray(cols), alpha,
                                               iterations, domain=domain), np.float64)
        assert np.all(np.isfinite(out)) and np.all(out[~valid] < -1e11)
        err[domain] = np.abs(out - exact)[significant].max()
        np.testing.assert_allclose(np.exp(out)[valid], np.exp(exact)[valid], rtol=0, atol=5e-4)
    assert err["scaling"] <= max(2.0 * err["log"], 1e-4), err


# ---------------------------------------------------------------- Procrustes and LGR


def _motion(rng):
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-2, 2, 3)
    return t


_procrustes = jax.jit(weighted_procrustes)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10**6), outliers=st.integers(0, 20))
def test_weighted_procrustes_recovers_a_known_motion(seed, outliers):
    """Exact correspondences with positive weights give T exactly; zero-weight outliers change nothing."""
    rng = np.random.default_rng(seed)
    t = _motion(rng)
    src = rng.normal(size=(30, 3))
    ref = src @ t[:3, :3].T + t[:3, 3]
    w = rng.uniform(0.1, 1.0, 30)
    src = np.concatenate([src, rng.normal(size=(outliers, 3)) * 5])
    ref = np.concatenate([ref, rng.normal(size=(outliers, 3)) * 5])
    w = np.concatenate([w, np.zeros(outliers)])
    est = np.asarray(_procrustes(jnp.asarray(src, jnp.float32), jnp.asarray(ref, jnp.float32),
                                 jnp.asarray(w, jnp.float32)))
    np.testing.assert_allclose(est, t, atol=2e-4)


def test_weighted_procrustes_returns_a_rotation_for_a_reflection():
    """Mirror-image correspondences: the fit is still a proper rotation (det +1), not the reflection."""
    src = np.random.default_rng(0).normal(size=(20, 3)).astype(np.float32)
    ref = src * np.array([1, 1, -1], np.float32)
    est = np.asarray(weighted_procrustes(jnp.asarray(src), jnp.asarray(ref), jnp.ones(20)))
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0, abs=1e-5)


def test_lgr_picks_the_hypothesis_with_most_inliers():
    """Three patches: two agree on T, one on another motion; LGR returns T and counts its inliers."""
    rng = np.random.default_rng(1)
    t, other = _motion(rng), _motion(rng)
    src = rng.normal(size=(3, 8, 3))
    ref = np.stack([src[0] @ t[:3, :3].T + t[:3, 3], src[1] @ t[:3, :3].T + t[:3, 3],
                    src[2] @ other[:3, :3].T + other[:3, 3]])
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    est, ok, overflow = local_to_global_registration(
        f(ref), f(src), jnp.ones((3, 8)), jnp.ones((3, 8), bool), acceptance_radius=0.1,
        correspondence_threshold=3, num_refinement_steps=5, max_correspondences=None)
    assert bool(ok) and not bool(overflow)
    np.testing.assert_allclose(np.asarray(est), t, atol=1e-3)


# ---------------------------------------------------------------- embedding


def test_tabulated_embedding_matches_the_exact_one():
    """The table mode interpolates the sinusoid + linear map between 8192 samples; it must agree with
    the exact embedding far below the parity tolerance (2e-3)."""
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.uniform(0, 3, (2, 40, 3)), jnp.float32)
    mask = jnp.arange(40)[None].repeat(2, 0) < jnp.array([[40], [33]])
    d = 32
    proj_d = (jnp.asarray(rng.normal(size=(d, d)) / np.sqrt(d), jnp.float32), jnp.zeros(d))
    proj_a = (jnp.asarray(rng.normal(size=(d, d)) / np.sqrt(d), jnp.float32), jnp.zeros(d))
    kw = dict(hidden_dim=d, sigma_d=0.2, sigma_a=15.0, angle_k=3)
    exact = make_row_embedding(pts, mask, proj_d, proj_a, mode="exact", **kw)(jnp.arange(40))
    table = make_row_embedding(pts, mask, proj_d, proj_a, mode="table", table_size=8192, **kw)(jnp.arange(40))
    valid = np.asarray(mask)[:, :, None, None] & np.asarray(mask)[:, None, :, None]
    err = np.abs(np.asarray(exact) - np.asarray(table)) * valid
    assert err.max() < 5e-4
    coarse = make_row_embedding(pts, mask, proj_d, proj_a, mode="table", table_size=64, **kw)(jnp.arange(40))
    assert (np.abs(np.asarray(exact) - np.asarray(coarse)) * valid).max() > 10 * err.max()  # the table matters


# ---------------------------------------------------------------- KPConv


def test_kpconv_shadow_neighbours_are_inert():
    """Extra neighbour columns that point at the shadow index change neither the output nor the
    neighbour-count normalisation; a real neighbour in their place does."""
    rng = np.random.default_rng(0)
    n, m, h, c, o, k = 30, 12, 5, 4, 6, 15
    s_pts = jnp.asarray(rng.uniform(0, 0.2, (2, n, 3)), jnp.float32)
    q_pts = s_pts[:, :m]
    feats = jnp.asarray(rng.uniform(0.1, 1.0, (2, n, c)), jnp.float32)
    nbrs = rng.integers(0, n, (2, m, h)).astype(np.int32)
    kernel = jnp.asarray(rng.normal(size=(k, 3)) * 0.03, jnp.float32)
    w = jnp.asarray(rng.normal(size=(k, c, o)), jnp.float32)
    base = kpconv(q_pts, s_pts, feats, jnp.asarray(nbrs), kernel, w, 0.05)
    padded = np.concatenate([nbrs, np.full((2, m, 3), n, np.int32)], axis=-1)
    np.testing.assert_allclose(np.asarray(kpconv(q_pts, s_pts, feats, jnp.asarray(padded), kernel, w, 0.05)),
                               np.asarray(base), atol=1e-6)
    real = padded.copy()
    real[..., h] = (nbrs[..., 0] + 1) % n
    assert not np.allclose(np.asarray(kpconv(q_pts, s_pts, feats, jnp.asarray(real), kernel, w, 0.05)),
                           np.asarray(base), atol=1e-4)


def test_max_pool_values_and_first_maximum_gradient():
    """max_pool gives jnp.max of the gathered rows (the shadow row counting as 0) and sends each
    output's gradient to the first neighbour holding the maximum, as torch's max(dim) does, even
    on exact ties; the shadow row receives nothing."""
    rng = np.random.default_rng(1)
    n, m, h, c = 9, 7, 4, 3
    feats = rng.normal(size=(2, n, c)).astype(np.float32)
    feats[0, 3] = feats[0, 5] = np.abs(feats[0, 5]) + 10.0  # exact ties, larger than every other row
    nbrs = rng.integers(0, n + 1, (2, m, h)).astype(np.int32)
    nbrs[0, 0] = [5, 3, n, 3]  # row 5 comes first: it alone takes the gradient
    nbrs[1, 1] = n  # shadow only: the output is 0
    feats, nbrs = jnp.asarray(feats), jnp.asarray(nbrs)
    padded = np.concatenate([np.asarray(feats), np.zeros((2, 1, c), np.float32)], axis=1)
    gathered = np.stack([padded[b][np.asarray(nbrs[b])] for b in range(2)])  # [2, M, H, C]
    np.testing.assert_array_equal(np.asarray(max_pool(feats, nbrs)), gathered.max(axis=2))
    w = rng.normal(size=(2, m, c)).astype(np.float32)
    grad = np.asarray(jax.grad(lambda f: jnp.sum(max_pool(f, nbrs) * w))(feats))
    expected = np.zeros((2, n + 1, c), np.float32)
    first = gathered.argmax(axis=2)  # numpy: the first maximum
    for b in range(2):
        for i in range(m):
            for ch in range(c):
                expected[b, np.asarray(nbrs)[b, i, first[b, i, ch]], ch] += w[b, i, ch]
    np.testing.assert_allclose(grad, expected[:, :n], rtol=1e-6, atol=1e-6)


def test_the_sinkhorn_benchmark_times_both_domains():
    proc = subprocess.run([sys.executable, str(REPO / "experiments" / "bench_sinkhorn.py"), "--patches", "2",
                           "--iterations", "3", "--repeats", "1", "--rounds", "1", "--json"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(proc.stdout.strip().splitlines()[-1])
    assert {(r["domain"], r["mode"]) for r in rows} == {(d, m) for d in ("scaling", "log")
                                                        for m in ("forward", "forward+backward")}
    assert all(r["patches"] == 2 and 0 < r["min_ms"] <= r["median_ms"] for r in rows)
