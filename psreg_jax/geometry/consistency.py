"""Rigid registration from putative correspondences by second-order spectral consistency (the
estimator of SC2-PCR, Chen et al., CVPR 2022), in NumPy.

Two correspondences (p_i, q_i), (p_j, q_j) are compatible when a rigid motion can map both:
| |p_i - p_j| - |q_i - q_j| | < d. The second-order compatibility of a pair is the number of
correspondences compatible with both (C * (C @ C)), which inliers share and outliers rarely do.
Seeds are the correspondences that lead the first-order spectral ranking, thinned so that no two
lie within d of each other in the source; each seed's consensus is the k correspondences most
second-order compatible with it, weighted by their local spectral score and solved by weighted
Kabsch; the hypothesis with the most inliers over all correspondences wins and is refined on its
inliers.

    T = spectral_consistency_registration(src_corr [M, 3], ref_corr [M, 3], inlier_threshold)
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist


def weighted_kabsch(src: np.ndarray, ref: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Batched weighted Procrustes: src, ref [B, K, 3], weights [B, K] -> T [B, 4, 4] (ref ~ T src)."""
    w = weights / np.maximum(weights.sum(-1, keepdims=True), 1e-12)
    cs, cr = np.einsum("bk,bkd->bd", w, src), np.einsum("bk,bkd->bd", w, ref)
    h = np.einsum("bk,bki,bkj->bij", w, src - cs[:, None], ref - cr[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("bji,bkj->bik", vt, u)))
    fix = np.ones((len(src), 3))
    fix[:, 2] = d
    r = np.einsum("bji,bj,bkj->bik", vt, fix, u)
    t = np.zeros((len(src), 4, 4))
    t[:, :3, :3], t[:, 3, 3] = r, 1.0
    t[:, :3, 3] = cr - np.einsum("bij,bj->bi", r, cs)
    return t


def _leading_eigenvector(m: np.ndarray, iterations: int = 20) -> np.ndarray:
    v = np.ones(m.shape[-1]) / np.sqrt(m.shape[-1])
    for _ in range(iterations):
        v = m @ v
        v /= max(float(np.linalg.norm(v)), 1e-12)
    return v


def spectral_consistency_registration(src: np.ndarray, ref: np.ndarray, inlier_threshold: float,
                                      seed_ratio: float = 0.1, max_seeds: int = 200, consensus: int = 30,
                                      refine_iterations: int = 3) -> tuple[np.ndarray, int]:
    """src, ref [M, 3] putative correspondences (ref_i ~ T src_i for the inliers) -> (T [4, 4], the
    number of correspondences within inlier_threshold under T). Fewer than 3 give the identity."""
    src, ref = np.asarray(src, np.float64), np.asarray(ref, np.float64)
    if src.shape != ref.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"correspondences must be two [M, 3] arrays of one shape, got {src.shape} and {ref.shape}")
    m = len(src)
    if m < 3:
        return np.eye(4), 0
    d = inlier_threshold
    length = np.abs(cdist(src, src) - cdist(ref, ref))
    hard = (length < d).astype(np.float32)
    np.fill_diagonal(hard, 0.0)
    soft = np.clip(1.0 - length**2 / d**2, 0.0, None).astype(np.float32)
    np.fill_diagonal(soft, 0.0)
    score = _leading_eigenvector(soft)
    # seeds: the best-ranked correspondences, no two within d of each other in the source (NMS)
    order = np.argsort(-score)
    n_seeds = int(min(max_seeds, max(1, round(seed_ratio * m))))
    seeds, taken = [], np.zeros(m, bool)
    for i in order:
        if taken[i]:
            continue
        seeds.append(i)
        taken |= np.linalg.norm(src - src[i], axis=1) < d
        if len(seeds) == n_seeds:
            break
    seeds = np.asarray(seeds)
    sc2 = hard[seeds] * (hard[seeds] @ hard)  # [S, M] second-order compatibility with each seed
    k = int(min(consensus, m))
    members = np.argsort(-sc2, axis=1)[:, :k]
    members[:, 0] = seeds  # the seed itself belongs to its consensus
    sub = hard[members[:, :, None], members[:, None, :]]  # [S, k, k]
    local = sub * np.einsum("sij,sjl->sil", sub, sub)
    w = np.abs(np.stack([_leading_eigenvector(x, 10) for x in local]))
    w = np.where(w.sum(1, keepdims=True) > 0, w, 1.0)
    hyps = weighted_kabsch(src[members], ref[members], w)
    moved = np.einsum("sij,mj->smi", hyps[:, :3, :3], src) + hyps[:, None, :3, 3]
    inliers = np.linalg.norm(moved - ref[None], axis=-1) < d
    best = int(np.argmax(inliers.sum(1)))
    t, keep = hyps[best], inliers[best]
    for _ in range(refine_iterations):
        if keep.sum() < 3:
            break
        t = weighted_kabsch(src[keep][None], ref[keep][None], np.ones((1, int(keep.sum()))))[0]
        keep = np.linalg.norm(src @ t[:3, :3].T + t[:3, 3] - ref, axis=1) < d
    return t, int(keep.sum())
