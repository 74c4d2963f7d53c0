"""GeoTransformer's geometric transformer: in_proj -> [self | cross] blocks -> out_proj.

Self blocks use the geometric structure embedding of each cloud; cross blocks run
sequentially (ref attends to src, then src attends to the *updated* ref). A PSMoE can replace
the FFN of self blocks ([psmoe]); PEAL's one-way attention hooks in before cross blocks.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

from psreg_jax.model.attention import CrossLayer, SelfLayer
from psreg_jax.model.embedding import make_row_embedding
from psreg_jax.model.layers import Linear, LinearWeights
from psreg_jax.model.pce import PriorCorrespondenceEncoding


class GeometricStructureEmbedding(nn.Module):
    hidden_dim: int
    sigma_d: float
    sigma_a: float
    angle_k: int = 3
    reduction_a: str = "max"
    mode: str = "table"
    table_size: int = 8192

    @nn.compact
    def __call__(self, points, mask):
        """points [2, N, 3], mask [2, N] -> rows [R] -> r [2, R, N, D]."""
        d = self.hidden_dim
        return make_row_embedding(
            points, mask,
            LinearWeights(d, d, name="proj_d")(),
            LinearWeights(d, d, name="proj_a")(),
            hidden_dim=d, sigma_d=self.sigma_d, sigma_a=self.sigma_a, angle_k=self.angle_k,
            reduction_a=self.reduction_a, mode=self.mode, table_size=self.table_size,
        )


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
    blocks: Sequence[str]
    d_model: int
    num_heads: int
    block_rows: int = 128
    moe: dict | None = None
    moe_layers: Sequence[int] | None = None  # self layers with a PSMoE (None = every self layer)

    @nn.compact
    def __call__(self, feats, mask, rows_embedding, prior=None, anchors=None, train: bool = False):
        """feats [2, N, D] (ref, src), mask [2, N]; prior [2, N, D] router guidance; anchors [2, N]."""
        ref, src = feats[0], feats[1]
        for i, kind in enumerate(self.blocks):
            if kind == "self":
                use_moe = self.moe is not None and (self.moe_layers is None or i in self.moe_layers)
                x = SelfLayer(self.d_model, self.num_heads, self.block_rows,
                              self.moe if use_moe else None, name=f"layers_{i}")(
                    jnp.stack([ref, src]), mask, rows_embedding, prior, train
                )
                ref, src = x[0], x[1]
            elif kind == "cross":
                layer = CrossLayer(self.d_model, self.num_heads, name=f"layers_{i}")
                if anchors is not None:
                    ref, src = _one_way(layer, ref, src, mask, anchors)
                ref = layer(ref[None], src[None], mask[1][None])[0]
                src = layer(src[None], ref[None], mask[0][None])[0]
            else:
                raise ValueError(f"unknown transformer block {kind!r} (expected 'self' or 'cross')")
            self.sow("intermediates", f"out:layer{i}", jnp.stack([ref, src]))
        return jnp.stack([ref, src])


class GeometricTransformer(nn.Module):
    input_dim: int = 1024
    hidden_dim: int = 256
    output_dim: int = 256
    num_heads: int = 4
    blocks: Sequence[str] = ("self", "cross", "self", "cross", "self", "cross")
    sigma_d: float = 0.2
    sigma_a: float = 15.0
    angle_k: int = 3
    reduction_a: str = "max"
    embedding_mode: str = "table"
    embedding_table_size: int = 8192
    block_rows: int = 128
    moe: str = "none"  # none | vanilla (router sees tokens) | prior (tokens + PCE embedding)
    moe_args: dict | None = None  # SwitchMoE fields
    moe_layers: Sequence[int] | None = None
    coding: str = "ordered"

    @nn.compact
    def __call__(self, points, feats, mask, prior=None, anchors=None, train: bool = False):
        """points [2, N, 3], feats [2, N, input_dim], mask [2, N] -> [2, N, output_dim] (unnormalised).

        prior: dict with prior_ref_idx / prior_src_idx / prior_overlaps / prior_mask [Cp] (needed
        for moe = "prior"); anchors: [2, N] bool anchor superpoints for PEAL's one-way attention.
        """
        points, feats, mask = jnp.asarray(points), jnp.asarray(feats), jnp.asarray(mask)
        if self.moe not in ("none", "vanilla", "prior"):
            raise ValueError(f"moe must be 'none', 'vanilla' or 'prior', got {self.moe!r}")
        prior_emb = None
        if self.moe == "prior":
            if prior is None:
                raise ValueError("moe = 'prior' needs prior correspondences in the batch")
            prior_emb = PriorCorrespondenceEncoding(self.hidden_dim, self.coding, name="pce")(
                prior["prior_ref_idx"], prior["prior_src_idx"], prior["prior_overlaps"],
                prior["prior_mask"], points.shape[1],
            )
        rows_embedding = GeometricStructureEmbedding(
            self.hidden_dim, self.sigma_d, self.sigma_a, self.angle_k, self.reduction_a,
            self.embedding_mode, self.embedding_table_size, name="embedding",
        )(points, mask)
        x = Linear(self.hidden_dim, name="in_proj")(feats)
        moe = None if self.moe == "none" else dict(self.moe_args or {})
        layers = None if self.moe_layers is None else tuple(self.moe_layers)
        x = _BlockStack(tuple(self.blocks), self.hidden_dim, self.num_heads, self.block_rows, moe, layers,
                        name="transformer")(x, mask, rows_embedding, prior_emb, anchors, train)
        return Linear(self.output_dim, name="out_proj")(x)
