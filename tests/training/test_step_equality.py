"""The fast training step computes the same loss and gradients as the straightforward one.

Fast: the structure embedding built once and shared by the self blocks, Sinkhorn in the scaling
domain through its hand-written VJP, KPConv's weighting and the max pools in the CPU kernels. Blocked: the embedding recomputed per row block under
jax.checkpoint (large clouds). Straightforward: the embedding recomputed by every self block, all
rows at once, reverse mode through the stored log-domain Sinkhorn iterations, the XLA KPConv. One fixed batch of the
test config (PSMoE with a prior), compared within float32 noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import psreg_jax.model.geotransformer as geotransformer
import psreg_jax.model.kpconv as kpconv_module
from psreg_jax.config import apply_overrides, load_config_file, translate
from psreg_jax.data.pipeline import collate, preprocess
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.model.sinkhorn import log_optimal_transport
from psreg_jax.training import initial_state, make_optimizer, pair_losses

from conftest import REPO

# two self blocks and one cross block keep the three compiles short; the PSMoE stays in
SMALL = ["model.blocks=('self','cross','self')", "model.attention_block_rows=16", "data.batch_size=1"]


def _config(*overrides):
    return translate(apply_overrides(load_config_file(REPO / "configs" / "test.py"), SMALL + list(overrides)))


@pytest.fixture(scope="module")
def fixed_batch():
    cfg = _config()
    ref, src, t = fragment_pair(700, seed=5)
    sample = {"ref_points": ref, "src_points": src, "transform": t, "index": 0}
    loaded = collate([preprocess(sample, np.random.default_rng(0), cfg)], cfg.bucket)
    state = initial_state(cfg, loaded, make_optimizer(cfg, 100))
    return loaded.batch, state


def _loss_and_grads(cfg, batch, state):
    def loss(params):
        pair = jax.tree.map(lambda x: x[0], batch)
        total, metrics = pair_losses(params, state.constants, pair, cfg)
        return total, metrics

    (total, metrics), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(state.params)
    return float(total), {k: float(v) for k, v in metrics.items()}, grads


def _kpconv_other_order(q_points, s_points, s_feats, neighbors, kernel_points, weights, sigma, impl="xla"):
    """kpconv with the influence laid out [H, K]: the same products, summed in another order."""
    s_points, s_feats = kpconv_module.pad_shadow(s_points, kpconv_module.SHADOW_COORDINATE), kpconv_module.pad_shadow(s_feats)
    rel = kpconv_module.gather_rows(s_points, neighbors) - q_points[:, :, None, :]
    sq = sum((rel[:, :, :, None, c] - kernel_points[:, c]) ** 2 for c in range(3))  # [2, M, H, K]
    influence = jnp.maximum(1.0 - jnp.sqrt(sq) / sigma, 0.0)
    nfeats = kpconv_module.gather_rows(s_feats, neighbors)
    weighted = jnp.einsum("bmhk,bmhc->bmkc", influence, nfeats)
    b, m, k, c = weighted.shape
    out = jnp.dot(weighted.reshape(b, m, k * c), weights.reshape(k * c, -1))
    count = jnp.sum(jnp.sum(nfeats, axis=-1) > 0.0, axis=-1)
    return out / jnp.maximum(count, 1)[..., None]


def _leaves(grads):
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in flat}


@pytest.mark.slow  # four compiles of the training loss (~130 s)
def test_fast_step_equals_the_straightforward_step(fixed_batch, monkeypatch):
    batch, state = fixed_batch
    n_coarse = batch.pyramid.points[-1].shape[2]
    assert n_coarse > 16, "the blocked variant must really use several row blocks"
    fast = _loss_and_grads(_config(), batch, state)
    blocked = _loss_and_grads(_config("model.embedding_memory_mb=0"), batch, state)
    def plain_sinkhorn(*args, domain=None, **kwargs):  # log domain, reverse mode through its iterations
        return log_optimal_transport(*args, **kwargs, backward="autodiff", domain="log")

    monkeypatch.setattr(geotransformer, "log_optimal_transport", plain_sinkhorn)
    plain_cfg = _config("model.embedding_memory_mb=0", f"model.attention_block_rows={n_coarse}", "model.cpu_kernels=off")
    plain = _loss_and_grads(plain_cfg, batch, state)
    # the reference's own float32 noise: the same straightforward step, KPConv's sums in another
    # (equally exact) order. Leaves fed through GroupNorms are differences of large terms; there a
    # reordering alone moves them by up to ~1.5e-3 of their scale, while other leaves stay ~1e-6.
    monkeypatch.setattr(kpconv_module, "kpconv", _kpconv_other_order)
    noise = _leaves(_loss_and_grads(plain_cfg, batch, state)[2])
    monkeypatch.undo()

    ref_total, ref_metrics, ref_grads = plain
    ref_leaves = _leaves(ref_grads)
    ref_norm = float(jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(ref_grads))))
    assert np.isfinite(ref_total) and ref_norm > 0
    for total, metrics, grads in (fast, blocked):
        assert total == pytest.approx(ref_total, rel=1e-6, abs=1e-6)
        for k in ("coarse_loss", "fine_loss", "balance_loss"):
            assert metrics[k] == pytest.approx(ref_metrics[k], rel=1e-5, abs=1e-6)
        norm = float(jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads))))
        assert norm == pytest.approx(ref_norm, rel=1e-5)
        leaves = _leaves(grads)
        assert leaves.keys() == ref_leaves.keys()
        for name in ref_leaves:  # every leaf within float32 noise of its own scale (or, for leaves whose
            # gradient is itself noise, such as biases in front of a LayerNorm, of the whole gradient's)
            scale = max(float(np.max(np.abs(ref_leaves[name]))), 1e-3 * ref_norm)
            floor = float(np.max(np.abs(noise[name] - ref_leaves[name])))
            np.testing.assert_allclose(leaves[name], ref_leaves[name], rtol=0, atol=1e-4 * scale + 2 * floor,
                                       err_msg=name)
    # the leaves this change touches carry real gradient
    emb = [k for k in ref_leaves if "embedding" in k and "proj_d" in k and "kernel" in k]
    assert emb and np.max(np.abs(ref_leaves[emb[0]])) > 0
    alpha = [k for k in ref_leaves if "optimal_transport" in k]
    assert alpha and abs(float(ref_leaves[alpha[0]])) > 0
