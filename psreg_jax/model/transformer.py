"""GeoTransformer's geometric transformer: in_proj -> [self | cross] blocks -> out_proj.

Self blocks use the geometric structure embedding of each cloud; cross blocks run
sequentially (ref attends to src, then src attends to the *updated* ref). A PSMoE can replace
the FFN of self blocks ([psmoe]); PEAL's one-way attention hooks in before cross blocks.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from psreg_jax.batch import PriorArrays
from psreg_jax.model.attention import CrossLayer, SelfLayer
from psreg_jax.model.config import ModelConfig, Router
from psreg_jax.model.embedding import RowEmbedding, make_row_embedding
from psreg_jax.model.layers import Linear, LinearWeights
from psreg_jax.model.pce import PriorCorrespondenceEncoding


class GeometricStructureEmbedding(nn.Module):
    config: ModelConfig

    @nn.compact
    def __call__(self, points, mask) -> RowEmbedding:
        """points [2, N, 3], mask [2, N] -> the rows r [2, R, N, D] of both clouds (RowEmbedding)."""
        cfg = self.config
        d = cfg.transformer_hidden_dim
        rows_fn = make_row_embedding(
            points, mask,
            LinearWeights(d, d, name="proj_d")(),
            LinearWeights(d, d, name="proj_a")(),
            hidden_dim=d, sigma_d=cfg.sigma_d, sigma_a=cfg.sigma_a, angle_k=cfg.angle_k,
            reduction_a=cfg.reduction_a, mode=cfg.embedding_mode, table_size=cfg.embedding_table_size,
            use_kernel=cfg.kernel_impl(jnp.float32) == "kernel",  # the embedding's geometry is float32
        )
        n = points.shape[1]
        itemsize = jnp.dtype(cfg.dtype).itemsize  # stored in the compute dtype (bf16: half the memory)
        if points.shape[0] * n * n * d * itemsize <= cfg.embedding_memory_mb * 2**20:
            return RowEmbedding(rows_fn, rows_fn(jnp.arange(n)).astype(cfg.dtype))
        return RowEmbedding(rows_fn, None)


def structure_rows(params, points, mask, config: ModelConfig):
    """The whole structure embedding [C, N, N, D] of C clouds' superpoints points [C, N, 3] / mask
    [C, N] (params: the model's "params"), or None when it does not fit model.embedding_memory_mb
    (then each block computes its rows itself)."""
    emb = GeometricStructureEmbedding(config).apply({"params": params["transformer"]["embedding"]}, points, mask)
    return emb.full


def _one_way(layer, ref, src, mask, anchors):
    """PEAL one-way attention: non-anchor superpoints of each cloud attend to that cloud's anchors
    (anchors unchanged). Skipped when a cloud has no non-anchor, per cloud when it has no anchor."""
    out = []
    both_have_free = jnp.any(mask[0] & ~anchors[0]) & jnp.any(mask[1] & ~anchors[1])
    for c, x in enumerate((ref, src)):
        keys = anchors[c] & mask[c]
        new = layer(x[None], x[None], keys[None])[0]
        use = (~anchors[c] & mask[c] & both_have_free & jnp.any(keys))[:, None]
        out.append(jnp.where(use, new, x))
    return out


class _BlockStack(nn.Module):
    config: ModelConfig

    @nn.compact
    def __call__(self, feats, mask, rows_embedding, prior=None, anchors=None, train: bool = False):
        """feats [2, N, D] (ref, src), mask [2, N]; prior [2, N, D] router guidance; anchors [2, N].

        Returns (feats [2, N, D], {"layers_i": routing metrics} of the PSMoE layers)."""
        cfg = self.config
        moe_layers = cfg.moe.layers
        ref, src = feats[0], feats[1]
        metrics = {}
        for i, kind in enumerate(cfg.blocks):
            if kind == "self":
                use_moe = cfg.moe.enabled and (moe_layers is None or i in moe_layers)
                x, m = SelfLayer(cfg, use_moe, name=f"layers_{i}")(jnp.stack([ref, src]), mask, rows_embedding,
                                                                    prior, train)
                ref, src = x[0], x[1]
                if m is not None:
                    metrics[f"layers_{i}"] = m
            else:
                layer = CrossLayer(cfg.transformer_hidden_dim, cfg.num_heads, name=f"layers_{i}")
                if anchors is not None:
                    ref, src = _one_way(layer, ref, src, mask, anchors)
                ref = layer(ref[None], src[None], mask[1][None])[0]
                src = layer(src[None], ref[None], mask[0][None])[0]
            self.sow("intermediates", f"out:layer{i}", jnp.stack([ref, src]))
        return jnp.stack([ref, src]), metrics


class GeometricTransformer(nn.Module):
    config: ModelConfig

    @nn.compact
    def __call__(self, points, feats, mask, prior: PriorArrays | None = None, train: bool = False, rows=None,
                 ref_rows=None):
        """points [2, N, 3], feats [2, N, coarse_dim], mask [2, N] -> ([2, N, output_dim]
        (unnormalised), PSMoE metrics per layer).

        prior: needed for moe = "prior" (router guidance from the prior correspondences) and for
        one_way_attention (its anchor_masks [2, N]).
        rows: the whole structure embedding [2, N, N, D] of these points, computed before
        (`structure_rows`: passes on one pair reuse it); ref_rows: the reference cloud's alone
        [N, N, D] (many sources against one reference), the source's computed here.
        """
        cfg = self.config
        points, feats, mask = jnp.asarray(points), jnp.asarray(feats), jnp.asarray(mask)
        if cfg.needs_prior and prior is None:
            raise ValueError("this model (moe = 'prior' or one_way_attention) needs prior arrays")
        prior_emb = None
        if cfg.moe.router is Router.PRIOR:
            prior_emb = PriorCorrespondenceEncoding(cfg.transformer_hidden_dim, cfg.moe.coding, name="pce")(
                prior.ref_idx, prior.src_idx, prior.overlaps, prior.mask, points.shape[1],
            )
        if rows is not None:
            rows_embedding = RowEmbedding(None, jnp.asarray(rows).astype(cfg.dtype))
        elif ref_rows is not None:  # given only where both clouds' rows fit model.embedding_memory_mb
            src_rows = GeometricStructureEmbedding(cfg, name="embedding")(points[1:], mask[1:]).full
            rows_embedding = RowEmbedding(None, jnp.concatenate([jnp.asarray(ref_rows)[None].astype(cfg.dtype),
                                                                 src_rows]))
        else:
            rows_embedding = GeometricStructureEmbedding(cfg, name="embedding")(points, mask)
        x = Linear(cfg.transformer_hidden_dim, name="in_proj")(feats)
        anchors = prior.anchor_masks if cfg.one_way_attention else None
        x, metrics = _BlockStack(cfg, name="transformer")(x, mask, rows_embedding, prior_emb, anchors, train)
        return Linear(cfg.transformer_output_dim, name="out_proj")(x), metrics
