"""Superpoint (node) correspondences of a pair under a transform, with patch overlaps (NumPy).

The same computation gives the ground-truth node correspondences (under T_gt, for supervision)
and PSReg's prior superpoint correspondences (under a prior T_p), GeoTransformer's
`get_node_correspondences`: candidate pairs are patches whose bounding spheres come within the
matching radius; a pair's overlap is the mean of the ref-side and src-side fractions of patch
points that have a counterpart within the radius.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from psreg_jax.transforms import apply_transform_np  # noqa: F401 (re-exported)


class NodeCorrespondences(NamedTuple):
    """ref_idx [C], src_idx [C] (row-major order over (ref node, src node)), overlaps [C]."""

    ref_idx: np.ndarray
    src_idx: np.ndarray
    overlaps: np.ndarray


def check_rigid_transform(transform, name: str = "transform", tol: float = 1e-4) -> np.ndarray:
    """Return a float64 [4, 4] rigid transform, or raise ValueError saying what is wrong."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 matrix, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} has non-finite entries")
    r = t[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > tol or abs(np.linalg.det(r) - 1.0) > tol:
        raise ValueError(f"{name} is not rigid: its rotation block is not orthonormal with det +1")
    if np.abs(t[3] - [0, 0, 0, 1]).max() > tol:
        raise ValueError(f"{name} has a last row {t[3].tolist()}, expected [0, 0, 0, 1]")
    return t


def node_correspondences(
    ref_nodes: np.ndarray,
    src_nodes: np.ndarray,
    ref_patches: np.ndarray,
    src_patches: np.ndarray,
    ref_patch_masks: np.ndarray,
    src_patch_masks: np.ndarray,
    transform: np.ndarray,
    radius: float,
    ref_node_masks: np.ndarray | None = None,
    src_node_masks: np.ndarray | None = None,
    chunk: int = 4096,
) -> NodeCorrespondences:
    """Node pairs with overlap > 0 when src is moved by `transform` (maps src onto ref).

    ref_nodes [N, 3], src_nodes [M, 3]; patches [N, K, 3] / [M, K, 3] with masks [N, K] / [M, K];
    node masks (non-empty nodes) default to "has a patch point".
    """
    transform = check_rigid_transform(transform)
    ref_nodes = np.asarray(ref_nodes, np.float32)
    src_nodes = apply_transform_np(np.asarray(src_nodes, np.float64), transform).astype(np.float32)
    src_patches = apply_transform_np(np.asarray(src_patches, np.float64), transform).astype(np.float32)
    ref_patches = np.asarray(ref_patches, np.float32)
    if ref_node_masks is None:
        ref_node_masks = ref_patch_masks.any(axis=1)
    if src_node_masks is None:
        src_node_masks = src_patch_masks.any(axis=1)
    ref_r = np.where(ref_patch_masks, np.linalg.norm(ref_patches - ref_nodes[:, None], axis=-1), 0.0).max(1)
    src_r = np.where(src_patch_masks, np.linalg.norm(src_patches - src_nodes[:, None], axis=-1), 0.0).max(1)
    d = np.sqrt(np.maximum(
        (ref_nodes**2).sum(1)[:, None] - 2 * ref_nodes @ src_nodes.T + (src_nodes**2).sum(1)[None], 0.0))
    candidates = (ref_r[:, None] + src_r[None, :] + radius - d > 0) & ref_node_masks[:, None] & src_node_masks[None, :]
    sel_ref, sel_src = np.nonzero(candidates)  # row-major, like torch.nonzero
    overlaps = np.zeros(sel_ref.shape[0], np.float32)
    r2 = np.float32(radius) ** 2
    for start in range(0, sel_ref.shape[0], chunk):
        i, j = sel_ref[start:start + chunk], sel_src[start:start + chunk]
        a, b = ref_patches[i], src_patches[j]  # [B, K, 3]
        am, bm = ref_patch_masks[i], src_patch_masks[j]
        sq = (a**2).sum(-1)[:, :, None] - 2 * np.einsum("bkc,blc->bkl", a, b) + (b**2).sum(-1)[:, None, :]
        close = (sq < r2) & am[:, :, None] & bm[:, None, :]
        ref_frac = close.any(2).sum(1) / np.maximum(am.sum(1), 1)
        src_frac = close.any(1).sum(1) / np.maximum(bm.sum(1), 1)
        overlaps[start:start + chunk] = (ref_frac + src_frac) / 2
    keep = overlaps > 0
    return NodeCorrespondences(sel_ref[keep].astype(np.int32), sel_src[keep].astype(np.int32), overlaps[keep])


def patch_points(points: np.ndarray, knn_indices: np.ndarray, knn_masks: np.ndarray) -> np.ndarray:
    """[Nc, K, 3] patch coordinates (padded slots at the origin, as the reference)."""
    padded = np.concatenate([points, np.zeros((1, 3), points.dtype)], axis=0)
    return padded[np.where(knn_masks, knn_indices, points.shape[0])]


def sample_node_targets(corr: NodeCorrespondences, rng: np.random.Generator, num_targets: int = 128,
                        overlap_threshold: float = 0.1):
    """Training targets for the fine stage (GeoTransformer's SuperPointTargetGenerator): the
    ground-truth pairs with overlap > threshold, `num_targets` of them sampled without replacement
    when there are more. Returns ref_idx, src_idx [num_targets] int32 and valid [num_targets]."""
    keep = np.flatnonzero(corr.overlaps > overlap_threshold)
    if keep.size > num_targets:
        keep = np.sort(rng.choice(keep, num_targets, replace=False))
    ref_idx = np.zeros(num_targets, np.int32)
    src_idx = np.zeros(num_targets, np.int32)
    ref_idx[: keep.size], src_idx[: keep.size] = corr.ref_idx[keep], corr.src_idx[keep]
    return ref_idx, src_idx, np.arange(num_targets) < keep.size
