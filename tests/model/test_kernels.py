"""The CPU kernels (psreg_jax/kernels) compute what the XLA formulation computes, gradients included."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psreg_jax import kernels
from psreg_jax.model import kpconv as kp
from psreg_jax.model.kernel_points import init_kernel_points

pytestmark = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None and shutil.which("c++") is None,
                                reason="no C++ compiler to build the kernels")


def _geometry(seed=0, m=37, n=50, h=12, c=19, radius=0.3):
    """Points with radius-style neighbour tables: the shadow index n pads short rows, a few
    entries are out of range (-1, n + 4: contribute nothing, as the shadow)."""
    rng = np.random.default_rng(seed)
    s_pts = rng.uniform(0, 1, size=(2, n, 3)).astype(np.float32)
    q_pts = s_pts[:, :m] + rng.normal(scale=0.02, size=(2, m, 3)).astype(np.float32)
    d = np.linalg.norm(q_pts[:, :, None] - s_pts[:, None], axis=-1)
    order = np.argsort(d, axis=-1)[..., :h]
    neighbors = np.where(np.take_along_axis(d, order, -1) < radius, order, n).astype(np.int32)
    neighbors[0, 3, 0], neighbors[1, 5, 1] = -1, n + 4
    feats = rng.normal(size=(2, n, c)).astype(np.float32)
    kpts = np.asarray(init_kernel_points(jax.random.key(seed), 15, radius))
    return tuple(jnp.asarray(x) for x in (q_pts, s_pts, neighbors, kpts, feats))


def _point_weighting_reference(q_pts, s_pts, neighbors, kpts, feats, sigma):
    """The XLA formulation: influence over the shadow-padded points, einsum over gathered rows."""
    n = feats.shape[-2]
    rows = jnp.where((neighbors >= 0) & (neighbors < n), neighbors, n)
    influence = kp.linear_influence(q_pts, kp.pad_shadow(s_pts, kp.SHADOW_COORDINATE), rows, kpts, sigma)
    return jnp.einsum("bmkh,bmhc->bmkc", influence, kp.gather_rows(kp.pad_shadow(feats), rows))


def test_kernels_build_here():
    assert kernels.kernels_available(), kernels.unavailable_reason()
    assert kernels.library_path().is_file()


@pytest.mark.parametrize("c", [1, 8, 19, 64])
def test_kpconv_point_weighting_matches_the_xla_formulation(c):
    q_pts, s_pts, neighbors, kpts, feats = _geometry(c=c)
    got = jax.jit(kernels.kpconv_point_weighting, static_argnums=5)(q_pts, s_pts, neighbors, kpts, feats, 0.24)
    want = _point_weighting_reference(q_pts, s_pts, neighbors, kpts, feats, 0.24)
    assert float(jnp.mean(want != 0)) > 0.1  # the geometry gives influence
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_kpconv_point_weighting_gradients_match_in_features_points_and_kernel_points():
    q_pts, s_pts, neighbors, kpts, feats = _geometry(seed=1, c=24)
    cot = jnp.asarray(np.random.default_rng(2).normal(size=neighbors.shape[:2] + (15, 24)).astype(np.float32))

    def loss(fn):
        return lambda q, s, k, f: jnp.sum(jnp.sin(fn(q, s, neighbors, k, f, 0.24)) * cot)

    got = jax.jit(jax.grad(loss(kernels.kpconv_point_weighting), argnums=(0, 1, 2, 3)))(q_pts, s_pts, kpts, feats)
    want = jax.grad(loss(_point_weighting_reference), argnums=(0, 1, 2, 3))(q_pts, s_pts, kpts, feats)
    for g, w in zip(got, want):
        assert float(jnp.max(jnp.abs(w))) > 0
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(w))))


def test_kpconv_point_weighting_under_vmap():
    problems = [_geometry(seed=s) for s in range(3)]
    stacked = [jnp.stack(x) for x in zip(*problems)]
    got = jax.jit(jax.vmap(lambda *a: kernels.kpconv_point_weighting(*a, 0.24)))(*stacked)
    for i, p in enumerate(problems):
        np.testing.assert_allclose(got[i], _point_weighting_reference(*p, 0.24), rtol=1e-5, atol=1e-5)


def test_kpconv_point_weighting_rejects_bad_shapes():
    q_pts, s_pts, neighbors, kpts, feats = _geometry()
    with pytest.raises(ValueError, match="kpconv_point_weighting: shapes"):
        kernels.kpconv_point_weighting(q_pts, s_pts, neighbors, kpts[None], feats, 0.24)


def test_max_pool_kernel_equals_the_xla_pool_values_and_first_max_gradients():
    rng = np.random.default_rng(3)
    feats = rng.normal(size=(2, 60, 12)).astype(np.float32)
    feats[:, :8] = 0.0  # ties with the shadow row's zeros
    feats[:, 10:15] = feats[:, 20:25]  # exact ties between rows
    feats[:, 30:40] = -np.abs(feats[:, 30:40])  # where only the shadow row can win
    neighbors = rng.integers(0, 61, size=(2, 25, 7)).astype(np.int32)
    neighbors[0, 0] = 60  # all shadow
    feats, neighbors = jnp.asarray(feats), jnp.asarray(neighbors)
    w = jnp.arange(12.0)

    def loss(impl):
        return lambda f: jnp.sum(jnp.sin(kp.max_pool(f, neighbors, impl)) * w)

    for impl in ("xla", "kernel"):
        assert kp.resolve_impl(impl, jnp.float32) == impl  # noqa
    np.testing.assert_array_equal(kp.max_pool(feats, neighbors, "kernel"), kp.max_pool(feats, neighbors, "xla"))
    np.testing.assert_array_equal(jax.jit(jax.grad(loss("kernel")))(feats), jax.jit(jax.grad(loss("xla")))(feats))
    batched = jax.vmap(lambda f, n: kp.max_pool(f, n, "kernel"))(jnp.stack([feats, feats * 2]), jnp.stack([neighbors] * 2))
    np.testing.assert_array_equal(batched[1], kp.max_pool(feats * 2, neighbors, "xla"))


def test_kpconv_layer_kernel_equals_xla():
    rng = np.random.default_rng(4)
    radius = 0.1
    pts = jnp.asarray(rng.uniform(0, 0.4, size=(2, 300, 3)).astype(np.float32))
    d = jnp.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)
    order = jnp.argsort(d, axis=-1)[..., :20].astype(jnp.int32)
    neighbors = jnp.where(jnp.take_along_axis(d, order, -1) < radius, order, 300)
    feats = jnp.asarray(rng.normal(size=(2, 300, 16)).astype(np.float32))
    kpts = jnp.asarray(init_kernel_points(jax.random.key(0), 15, radius))
    weights = jnp.asarray(rng.normal(size=(15, 16, 8)).astype(np.float32))

    def run(impl):
        f = lambda x, w: kp.kpconv(pts, pts, x, neighbors, kpts, w, radius * 0.8, impl)
        out = jax.jit(f)(feats, weights)
        grads = jax.jit(jax.grad(lambda x, w: jnp.sum(jnp.tanh(f(x, w))), argnums=(0, 1)))(feats, weights)
        return out, grads

    out_k, (gx_k, gw_k) = run("kernel")
    out_x, (gx_x, gw_x) = run("xla")
    assert float(jnp.mean(jnp.abs(out_x))) > 0
    np.testing.assert_allclose(out_k, out_x, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gx_k, gx_x, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(gw_k, gw_x, rtol=1e-4, atol=1e-4)


def test_auto_falls_back_to_xla_when_the_kernels_are_off():
    code = ("import jax.numpy as jnp; from psreg_jax.model.kpconv import resolve_impl; from psreg_jax import kernels\n"
            "print(resolve_impl('auto', jnp.float32), resolve_impl('auto', jnp.bfloat16), kernels.unavailable_reason())\n"
            "try:\n    kernels.max_pool(jnp.zeros((2, 2, 1)), jnp.zeros((2, 1, 1), jnp.int32))\n"
            "except RuntimeError as e:\n    print('error:', e)\n")
    env = {**os.environ, "PSREG_KERNELS": "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.splitlines()[:2]
    assert first == "xla xla PSREG_KERNELS=0"
    assert second.startswith("error: psreg_jax CPU kernels unavailable")


def test_embedding_lookup_gradient_equals_autodiff_of_the_lookups():
    rng = np.random.default_rng(5)
    t, d, e = 50, 20, 300
    table_d = jnp.asarray(rng.normal(size=(t, d)).astype(np.float32))
    table_a = jnp.asarray(rng.normal(size=(t, d)).astype(np.float32))
    pos_d = rng.uniform(0, t - 1, size=e).astype(np.float32)
    pos_d[:3] = [0.0, t - 1.0, 7.0]  # both ends and an exact grid point
    pos_a = rng.uniform(0, t - 1, size=(e, 3)).astype(np.float32)
    pos_a[:20, 2] = pos_a[:20, 0]  # exact ties between angles: the first takes the gradient
    pos_d, pos_a = jnp.asarray(pos_d), jnp.asarray(pos_a)
    cot = rng.normal(size=(e, d)).astype(np.float32)
    # rows of exactly zero gradient (padded superpoints, masked keys) are skipped by the kernel
    cot[::3] = 0.0
    cot[1, :-1] = 0.0  # nonzero only in the last channel (the last lane block)
    cot[4] = -0.0
    cot = jnp.asarray(cot)

    def loss(fn):
        return lambda a, b: jnp.sum(fn(a, b, pos_d, pos_a) * cot)

    np.testing.assert_array_equal(kernels.embedding_lookup(table_d, table_a, pos_d, pos_a),
                                  kernels.lookup_reference(table_d, table_a, pos_d, pos_a))
    got = jax.jit(jax.grad(loss(kernels.embedding_lookup), argnums=(0, 1)))(table_d, table_a)
    want = jax.grad(loss(kernels.lookup_reference), argnums=(0, 1))(table_d, table_a)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5)
    batched = jax.vmap(jax.grad(loss(kernels.embedding_lookup), argnums=(0, 1)))(table_d[None], table_a[None])
    np.testing.assert_allclose(batched[1][0], want[1], rtol=1e-5, atol=1e-5)


def test_structure_embedding_rows_with_the_kernel_equal_the_xla_rows():
    from psreg_jax.model.embedding import make_row_embedding

    rng = np.random.default_rng(6)
    pts = jnp.asarray(rng.uniform(0, 2, size=(2, 24, 3)).astype(np.float32))
    mask = jnp.asarray(np.arange(24)[None].repeat(2, 0) < np.array([[20], [17]]))
    proj = [(jnp.asarray(rng.normal(size=(16, 16)).astype(np.float32) / 4), jnp.asarray(rng.normal(size=16).astype(np.float32)))
            for _ in range(2)]
    cot = jnp.asarray(rng.normal(size=(2, 24, 24, 16)).astype(np.float32))

    def rows(use_kernel):
        def f(pd, pa):
            fn = make_row_embedding(pts, mask, pd, pa, hidden_dim=16, sigma_d=0.2, sigma_a=15.0, angle_k=3,
                                    table_size=256, use_kernel=use_kernel)
            return fn(jnp.arange(24))
        return f

    np.testing.assert_allclose(rows(True)(*proj), rows(False)(*proj), rtol=1e-5, atol=1e-5)
    g_k = jax.grad(lambda a, b: jnp.sum(rows(True)(a, b) * cot), argnums=(0, 1))(*proj)
    g_x = jax.grad(lambda a, b: jnp.sum(rows(False)(a, b) * cot), argnums=(0, 1))(*proj)
    for a, b in zip(jax.tree.leaves(g_k), jax.tree.leaves(g_x)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))


@pytest.mark.parametrize("rows,channels,groups", [(50, 16, 8), (301, 64, 32), (37, 38, 2)])
def test_group_norm_kernel_equals_the_xla_group_norm(rows, channels, groups):
    from psreg_jax.model.layers import group_norm

    rng = np.random.default_rng(rows)
    x = jnp.asarray(rng.normal(size=(2, rows, channels)).astype(np.float32) * 3 + 1)
    mask = jnp.asarray(rng.random((2, rows)) < 0.85)
    scale = jnp.asarray(rng.normal(size=channels).astype(np.float32))
    bias = jnp.asarray(rng.normal(size=channels).astype(np.float32))
    cot = jnp.asarray(rng.normal(size=x.shape).astype(np.float32))
    fns = {"kernel": lambda x, s, b: kernels.group_norm(x, mask, groups, s, b, 1e-5),
           "xla": lambda x, s, b: group_norm(x, mask, groups, s, b)}
    out = {k: jax.jit(f)(x, scale, bias) for k, f in fns.items()}
    grads = {k: jax.jit(jax.grad(lambda x, s, b, f=f: jnp.sum(f(x, s, b) * cot), argnums=(0, 1, 2)))(x, scale, bias)
             for k, f in fns.items()}
    np.testing.assert_allclose(out["kernel"], out["xla"], rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(out["kernel"][~mask]))) == 0.0  # padded rows come out 0
    for g, w in zip(grads["kernel"], grads["xla"]):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(w))))
    assert float(jnp.max(jnp.abs(grads["kernel"][0][~mask]))) == 0.0


def test_group_norm_kernel_under_vmap_keeps_samples_apart():
    from psreg_jax.model.layers import group_norm

    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(3, 2, 40, 16)).astype(np.float32) * np.array([1, 5, 20])[:, None, None, None])
    mask = jnp.asarray(rng.random((3, 2, 40)) < 0.8)
    scale, bias = jnp.linspace(0.5, 2, 16), jnp.linspace(-1, 1, 16)

    def run(fn):
        f = lambda s, b: jnp.sum(jax.vmap(lambda xx, mm: fn(xx, mm, 4, s, b)) (x, mask) ** 3)
        return jax.vmap(lambda xx, mm: fn(xx, mm, 4, scale, bias))(x, mask), jax.grad(f, argnums=(0, 1))(scale, bias)

    (yk, gk), (yx, gx) = run(lambda *a: kernels.group_norm(*a, 1e-5)), run(group_norm)
    np.testing.assert_allclose(yk, yx, rtol=1e-5, atol=1e-5)
    for g, w in zip(gk, gx):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(w))))


def test_group_norm_kernel_rejects_bad_shapes():
    with pytest.raises(ValueError, match="do not split into 3 groups"):
        kernels.group_norm(jnp.ones((2, 5, 8)), jnp.ones((2, 5), bool), 3, jnp.ones(8), jnp.zeros(8), 1e-5)
    with pytest.raises(ValueError, match="group_norm: shapes"):
        kernels.group_norm(jnp.ones((2, 5, 8)), jnp.ones((2, 4), bool), 4, jnp.ones(8), jnp.zeros(8), 1e-5)
