"""Superpoint matching (dual-normalised, global top-k) and point matching (mutual top-k).

All functions work on one pair; vmap over a batch. Shapes: N ref / M src superpoints, P node
correspondences, K points per patch, k candidates per row.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def superpoint_matching(ref_feats, src_feats, ref_mask, src_mask, num_correspondences: int,
                        dual_normalization: bool = True):
    """Top-k superpoint pairs by (dual-normalised) exp(-|f_r - f_s|^2) over valid nodes.

    ref_feats [N, D], src_feats [M, D] (L2-normalised), masks [N] / [M].
    Returns ref_idx [P], src_idx [P], scores [P] (descending), valid [P] with P = min(k, N*M).
    """
    n, m = ref_feats.shape[0], src_feats.shape[0]
    valid = ref_mask[:, None] & src_mask[None, :]
    sq = jnp.maximum(2.0 - 2.0 * ref_feats @ src_feats.T, 0.0)
    s = jnp.where(valid, jnp.exp(-sq), 0.0)
    if dual_normalization:
        row = jnp.sum(s, axis=1, keepdims=True)
        col = jnp.sum(s, axis=0, keepdims=True)
        s = (s / jnp.where(row > 0, row, 1.0)) * (s / jnp.where(col > 0, col, 1.0))
    k = min(num_correspondences, n * m)
    scores, flat = jax.lax.top_k(jnp.where(valid, s, -1.0).reshape(-1), k)
    ref_idx, src_idx = flat // m, flat % m
    return ref_idx, src_idx, jnp.maximum(scores, 0.0), valid.reshape(-1)[flat]


def mutual_topk_candidates(score_mat, ref_masks, src_masks, k: int, threshold: float, mutual: bool = True):
    """Row-wise top-k entries that pass the reference's correspondence test.

    score_mat [P, K, K] (probabilities), masks [P, K].
    Returns cand [P, K, k] src slot per (patch, ref slot), in increasing slot order (so the
    flattened order is the reference's row-major order), and keep [P, K, k].
    """
    kk = score_mat.shape[-1]
    row_idx = jax.lax.top_k(score_mat, k)[1]  # [P, K, k]
    row_idx = jnp.sort(row_idx, axis=-1)
    col_idx = jax.lax.top_k(jnp.swapaxes(score_mat, 1, 2), k)[1]  # [P, K(src), k] ref slots
    in_col = jnp.zeros(score_mat.shape, bool)
    p = jnp.arange(score_mat.shape[0])[:, None, None]
    in_col = in_col.at[p, col_idx, jnp.arange(kk)[None, :, None]].set(True)  # [P, ref, src]
    vals = jnp.take_along_axis(score_mat, row_idx, axis=-1)
    passes = vals > threshold
    col_ok = jnp.take_along_axis(in_col, row_idx, axis=-1)
    if not mutual:
        raise ValueError("fine matching supports mutual=True only (the setting of every reference config)")
    keep = passes & col_ok
    keep = keep & ref_masks[:, :, None] & jnp.take_along_axis(
        jnp.broadcast_to(src_masks[:, None, :], score_mat.shape), row_idx, axis=-1)
    return row_idx, keep
