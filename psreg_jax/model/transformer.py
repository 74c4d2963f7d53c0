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


class _BlockStack(nn.Module):
    blocks: Sequence[str]
    d_model: int
    num_heads: int
    block_rows: int = 128

    @nn.compact
    def __call__(self, feats, mask, rows_embedding):
        """feats [2, N, D] (ref, src), mask [2, N]."""
        ref, src = feats[0], feats[1]
        for i, kind in enumerate(self.blocks):
            if kind == "self":
                x = SelfLayer(self.d_model, self.num_heads, self.block_rows, name=f"layers_{i}")(
                    jnp.stack([ref, src]), mask, rows_embedding
                )
                ref, src = x[0], x[1]
            elif kind == "cross":
                layer = CrossLayer(self.d_model, self.num_heads, name=f"layers_{i}")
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

    @nn.compact
    def __call__(self, points, feats, mask):
        """points [2, N, 3], feats [2, N, input_dim], mask [2, N] -> [2, N, output_dim] (unnormalised)."""
        rows_embedding = GeometricStructureEmbedding(
            self.hidden_dim, self.sigma_d, self.sigma_a, self.angle_k, self.reduction_a,
            self.embedding_mode, self.embedding_table_size, name="embedding",
        )(points, mask)
        x = Linear(self.hidden_dim, name="in_proj")(feats)
        x = _BlockStack(tuple(self.blocks), self.hidden_dim, self.num_heads, self.block_rows,
                        name="transformer")(x, mask, rows_embedding)
        return Linear(self.output_dim, name="out_proj")(x)
