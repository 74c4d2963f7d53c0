"""Weighted Procrustes and local-to-global registration (LGR), fully inside `jit`.

C correspondence slots (ref point r, src point s, score w, validity), grouped by patch as
[P, Q] slots (Q = K * topk). Transforms are [4, 4] and map src onto ref.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

PROCRUSTES_EPS = 1e-5


def weighted_procrustes(src, ref, weights, eps: float = PROCRUSTES_EPS):
    """Batched rigid fit ref ~= R src + t. src/ref [..., C, 3], weights [..., C] -> [..., 4, 4]."""
    w = jnp.maximum(weights, 0.0)
    w = w / (jnp.sum(w, axis=-1, keepdims=True) + eps)
    src_c = jnp.sum(src * w[..., None], axis=-2, keepdims=True)
    ref_c = jnp.sum(ref * w[..., None], axis=-2, keepdims=True)
    h = jnp.einsum("...ci,...cj->...ij", src - src_c, (ref - ref_c) * w[..., None])
    u, _, vh = jnp.linalg.svd(h)
    v = jnp.swapaxes(vh, -1, -2)
    ut = jnp.swapaxes(u, -1, -2)
    det = jnp.linalg.det(v @ ut)
    sign = jnp.where(det < 0, -1.0, 1.0)
    diag = jnp.ones(h.shape[:-2] + (3,), h.dtype).at[..., 2].set(sign)
    rot = v @ (diag[..., :, None] * ut)
    t = ref_c[..., 0, :] - jnp.einsum("...ij,...j->...i", rot, src_c[..., 0, :])
    top = jnp.concatenate([rot, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], h.dtype), h.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def apply_transform(transform, points):
    """transform [..., 4, 4], points [..., C, 3] -> [..., C, 3]."""
    return jnp.einsum("...ij,...cj->...ci", transform[..., :3, :3], points) + transform[..., None, :3, 3]


def local_to_global_registration(ref_pts, src_pts, scores, valid, *, acceptance_radius: float,
                                 correspondence_threshold: int = 3, num_refinement_steps: int = 5,
                                 max_correspondences: int | None = None):
    """GeoTransformer's LGR on patch-grouped correspondences.

    ref_pts/src_pts [P, Q, 3], scores/valid [P, Q]. Every patch with >= threshold correspondences
    gives a hypothesis; the one with the most inliers over all correspondences (first on ties)
    seeds `num_refinement_steps` inlier-reweighted Procrustes fits. With no such patch the result
    is flagged (ok False, identity), as are results with fewer than 3 correspondences.

    max_correspondences: inlier counting and refinement run over the (up to) this many
    highest-scoring correspondences instead of all P * Q slots; exact whenever the pair has no
    more valid correspondences than that (`overflow` tells).

    Returns (transform [4, 4], ok, overflow).
    """
    w = jnp.where(valid, scores, 0.0)
    flat_ref, flat_src = ref_pts.reshape(-1, 3), src_pts.reshape(-1, 3)
    flat_w, flat_valid = w.reshape(-1), valid.reshape(-1)
    num_valid = jnp.sum(flat_valid)
    overflow = jnp.asarray(False)
    if max_correspondences is not None and max_correspondences < flat_w.shape[0]:
        _, keep = jax.lax.top_k(jnp.where(flat_valid, flat_w, -1.0), max_correspondences)
        flat_ref, flat_src, flat_w, flat_valid = flat_ref[keep], flat_src[keep], flat_w[keep], flat_valid[keep]
        overflow = num_valid > max_correspondences

    def inliers(t):  # t [..., 4, 4] -> [..., C]
        # written per coordinate: XLA:CPU's dot and norm over a trailing axis of 3 made the
        # [P, C] hypothesis test 16x slower (54 vs 3.4 ms at P 256, C 8192)
        sq = 0.0
        for i in range(3):
            moved = sum(t[..., i, j, None] * flat_src[:, j] for j in range(3)) + t[..., i, 3, None]
            sq = sq + (flat_ref[:, i] - moved) ** 2
        return (jnp.sqrt(sq) < acceptance_radius) & flat_valid

    has_hyp = jnp.sum(valid, axis=1) >= correspondence_threshold
    hypotheses = weighted_procrustes(src_pts, ref_pts, w)  # [P, 4, 4]
    num_inliers = jnp.sum(inliers(hypotheses), axis=1)
    best = jnp.argmax(jnp.where(has_hyp, num_inliers, -1))

    def refine(_, t):
        return weighted_procrustes(flat_src, flat_ref, flat_w * inliers(t))

    transform = jax.lax.fori_loop(0, num_refinement_steps, refine, hypotheses[best])
    ok = jnp.any(has_hyp) & (num_valid >= 3) & jnp.all(jnp.isfinite(transform))
    return jnp.where(ok, transform, jnp.eye(4, dtype=transform.dtype)), ok, overflow
