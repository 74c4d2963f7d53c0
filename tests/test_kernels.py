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


def _weighting_reference(influence, neighbors, feats):
    """einsum over gathered rows; rows outside [0, N) gather zeros."""
    n = feats.shape[-2]
    valid = (neighbors >= 0) & (neighbors < n)
    rows = jax.vmap(lambda f, i: f[i])(feats, jnp.clip(neighbors, 0, n - 1)) * valid[..., None]
    return jnp.einsum("bmkh,bmhc->bmkc", influence, rows)


def _problem(seed=0, m=37, h=9, k=15, n=50, c=19):
    rng = np.random.default_rng(seed)
    influence = np.maximum(rng.uniform(-1.5, 1.0, size=(2, m, k, h)), 0.0).astype(np.float32)  # ~40 % nonzero
    neighbors = rng.integers(0, n, size=(2, m, h)).astype(np.int32)
    neighbors[:, :, -2:] = n - 1  # shadow columns
    neighbors[0, 3, 0], neighbors[1, 5, 1] = -1, n + 4  # out of range: contribute nothing
    feats = rng.normal(size=(2, n, c)).astype(np.float32)
    feats[:, -1] = 0.0
    return jnp.asarray(influence), jnp.asarray(neighbors), jnp.asarray(feats)


def test_kernels_build_here():
    assert kernels.kernels_available(), kernels.unavailable_reason()
    assert kernels.library_path().is_file()


@pytest.mark.parametrize("c", [1, 8, 19, 64])
def test_kpconv_weighting_matches_the_gathered_einsum(c):
    influence, neighbors, feats = _problem(c=c)
    got = jax.jit(kernels.kpconv_weighting)(influence, neighbors, feats)
    want = _weighting_reference(influence, neighbors, feats)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_kpconv_weighting_gradients_match():
    influence, neighbors, feats = _problem(seed=1, c=24)
    cot = jnp.asarray(np.random.default_rng(2).normal(size=influence.shape[:-1] + feats.shape[-1:]).astype(np.float32))

    def loss(fn):
        return lambda i, f: jnp.sum(jnp.sin(fn(i, neighbors, f)) * cot)

    g_inf, g_feat = jax.jit(jax.grad(loss(kernels.kpconv_weighting), argnums=(0, 1)))(influence, feats)
    r_inf, r_feat = jax.grad(loss(_weighting_reference), argnums=(0, 1))(influence, feats)
    np.testing.assert_allclose(g_feat, r_feat, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g_inf, r_inf, rtol=1e-5, atol=1e-5)


def test_kpconv_weighting_under_vmap():
    problems = [_problem(seed=s) for s in range(3)]
    stacked = [jnp.stack(x) for x in zip(*problems)]
    got = jax.jit(jax.vmap(kernels.kpconv_weighting))(*stacked)
    for i, p in enumerate(problems):
        np.testing.assert_allclose(got[i], _weighting_reference(*p), rtol=1e-5, atol=1e-5)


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
            "try:\n    kernels.kpconv_weighting(jnp.zeros((2, 1, 1, 1)), jnp.zeros((2, 1, 1), jnp.int32), jnp.zeros((2, 1, 1)))\n"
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
    cot = jnp.asarray(rng.normal(size=(e, d)).astype(np.float32))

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
