"""Attention layers of the geometric transformer: RPE self-attention and cross-attention.

Shapes: cloud axis [2] first, N queries, M keys, H heads of c channels (D = H c). Post-LayerNorm
blocks as in GeoTransformer; key padding masks everywhere. Softmax in float32.
"""

from __future__ import annotations

import math
from typing import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from psreg_jax.model.config import ModelConfig
from psreg_jax.model.layers import Linear, LinearWeights, layer_norm
from psreg_jax.model.moe import SwitchMoE

NEG = -1e9


def _heads(x, num_heads: int):
    return x.reshape(*x.shape[:-1], num_heads, x.shape[-1] // num_heads)


def _softmax_attend(scores, key_mask, v):
    """scores [2, H, R, M] (already scaled), key_mask [2, M], v [2, M, H, c] -> [2, R, H*c]."""
    scores = jnp.where(key_mask[:, None, None, :], scores.astype(jnp.float32), NEG)
    attn = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    out = jnp.einsum("bhrm,bmhc->brhc", attn, v)
    return out.reshape(*out.shape[:2], -1)


def blocked_rows(fn: Callable, num_rows: int, block: int):
    """Apply fn(rows [R]) -> [2, R, ...] over row blocks and concatenate ([2, num_rows, ...])."""
    if block >= num_rows:
        return fn(jnp.arange(num_rows))
    num_blocks = -(-num_rows // block)
    starts = jnp.arange(num_blocks) * block
    # the last block is clamped inside the range; its duplicated rows are dropped below
    out = jax.lax.map(lambda s: fn(jnp.minimum(s + jnp.arange(block), num_rows - 1)), starts)
    out = jnp.moveaxis(out, 0, 1)  # [2, blocks, R, ...]
    return out.reshape(out.shape[0], num_blocks * block, *out.shape[3:])[:, :num_rows]


class RPEMultiHeadAttention(nn.Module):
    """score_ij = (q_i . k_j + q_i . W_p r_ij) / sqrt(c), all rows at once when the embedding was
    built whole (RowEmbedding.full), else over row blocks.

    The positional term is contracted as (W_p^T q_i) . r_ij + q_i . b_p, so W_p r_ij (an
    N x N x D tensor per layer) is never formed.
    """

    d_model: int
    num_heads: int
    block_rows: int = 128

    @nn.compact
    def __call__(self, x, key_mask, rows_embedding: Callable):
        h, d = self.num_heads, self.d_model
        c = d // h
        q = _heads(Linear(d, name="proj_q")(x), h)
        k = _heads(Linear(d, name="proj_k")(x), h)
        v = _heads(Linear(d, name="proj_v")(x), h)
        wp, bp = LinearWeights(d, d, name="proj_p")()
        wp, bp = wp.reshape(d, h, c).astype(x.dtype), bp.reshape(h, c).astype(x.dtype)
        q_tilde = jnp.einsum("bnhc,dhc->bnhd", q, wp)  # [2, N, H, D]
        q_bias = jnp.einsum("bnhc,hc->bhn", q, bp)  # [2, H, N]
        scale = 1.0 / math.sqrt(c)

        def scores_attend(q_rows, q_tilde_rows, q_bias_rows, r):
            s_e = jnp.einsum("brhc,bmhc->bhrm", q_rows, k)
            s_p = jnp.einsum("brhd,brmd->bhrm", q_tilde_rows, r.astype(x.dtype)) + q_bias_rows[..., None]
            return _softmax_attend((s_e + s_p) * scale, key_mask, v)

        n = x.shape[1]
        if getattr(rows_embedding, "full", None) is not None:  # built once for all blocks: all rows at once
            return scores_attend(q, q_tilde, q_bias, rows_embedding.full)

        def rows_fn(rows):
            return scores_attend(q[:, rows], q_tilde[:, rows], q_bias[:, :, rows], rows_embedding(rows))

        # rows recomputed per block; checkpointed, so the backward keeps no [blocks, R, N, D] residuals
        return blocked_rows(jax.checkpoint(rows_fn) if n > self.block_rows else rows_fn, n, self.block_rows)


class MultiHeadAttention(nn.Module):
    d_model: int
    num_heads: int

    @nn.compact
    def __call__(self, x_q, x_kv, key_mask):
        h, d = self.num_heads, self.d_model
        q = _heads(Linear(d, name="proj_q")(x_q), h)
        k = _heads(Linear(d, name="proj_k")(x_kv), h)
        v = _heads(Linear(d, name="proj_v")(x_kv), h)
        scores = jnp.einsum("bnhc,bmhc->bhnm", q, k) / math.sqrt(d // h)
        return _softmax_attend(scores, key_mask, v)


class AttentionOutput(nn.Module):
    """FFN: Linear(D -> 2D) -> ReLU -> Linear(2D -> D) -> residual -> LayerNorm."""

    d_model: int

    @nn.compact
    def __call__(self, x):
        h = jax.nn.relu(Linear(2 * self.d_model, name="expand")(x))
        return layer_norm("norm", x.dtype)(x + Linear(self.d_model, name="squeeze")(h))


class _AttentionBlock(nn.Module):
    """attention -> Linear -> residual -> LayerNorm (torch: RPEAttentionLayer / AttentionLayer)."""

    d_model: int
    num_heads: int
    rpe: bool
    block_rows: int = 128

    @nn.compact
    def __call__(self, x, memory, key_mask, rows_embedding=None):
        if self.rpe:
            hidden = RPEMultiHeadAttention(self.d_model, self.num_heads, self.block_rows, name="attention")(
                x, key_mask, rows_embedding
            )
        else:
            hidden = MultiHeadAttention(self.d_model, self.num_heads, name="attention")(x, memory, key_mask)
        return layer_norm("norm", x.dtype)(x + Linear(self.d_model, name="linear")(hidden))


class MoEOutput(nn.Module):
    """PSMoE in place of the FFN: x + SwitchMoE(x; prior) -> LayerNorm, over both clouds' tokens."""

    config: ModelConfig

    @nn.compact
    def __call__(self, x, mask, prior=None, train: bool = False):
        b, n, d = x.shape
        y, metrics = SwitchMoE(self.config.moe, self.config.expert_dim, name="moe")(
            x.reshape(b * n, d), mask.reshape(b * n),
            None if prior is None else prior.reshape(b * n, d), train,
        )
        return layer_norm("norm", x.dtype)(x + y.reshape(b, n, d).astype(x.dtype)), metrics


class SelfLayer(nn.Module):
    """RPE self-attention block + FFN (or PSMoE), on both clouds at once (shared weights).

    Returns (x, metrics): the PSMoE's routing metrics, None for the dense FFN."""

    config: ModelConfig
    use_moe: bool = False

    @nn.compact
    def __call__(self, x, mask, rows_embedding, prior=None, train: bool = False):
        cfg = self.config
        d = cfg.transformer_hidden_dim
        x = _AttentionBlock(d, cfg.num_heads, True, cfg.attention_block_rows, name="attention")(
            x, x, mask, rows_embedding
        )
        if not self.use_moe:
            return AttentionOutput(d, name="output")(x), None
        return MoEOutput(cfg, name="output")(x, mask, prior, train)


class CrossLayer(nn.Module):
    """Cross-attention block + FFN for one direction (queries x attend to memory)."""

    d_model: int
    num_heads: int

    @nn.compact
    def __call__(self, x, memory, memory_mask):
        x = _AttentionBlock(self.d_model, self.num_heads, False, name="attention")(x, memory, memory_mask)
        return AttentionOutput(self.d_model, name="output")(x)
