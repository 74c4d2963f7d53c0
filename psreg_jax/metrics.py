"""Registration metrics with the published definitions (spec section 9). NumPy, outside jit."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from psreg_jax.transforms import apply_transform_np


def rotation_error_deg(r_est, r_gt) -> float:
    """RRE = arccos((tr(R_est^T R_gt) - 1) / 2) in degrees (clamped)."""
    c = (np.trace(np.asarray(r_est).T @ np.asarray(r_gt)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error(t_est, t_gt) -> float:
    return float(np.linalg.norm(np.asarray(t_gt) - np.asarray(t_est)))


def mat2quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] of a rotation (Bar-Itzhack, as nibabel's mat2quat), w >= 0."""
    (qxx, qyx, qzx), (qxy, qyy, qzy), (qxz, qyz, qzz) = np.asarray(r, np.float64)
    k = np.array([
        [qxx - qyy - qzz, 0, 0, 0],
        [qyx + qxy, qyy - qxx - qzz, 0, 0],
        [qzx + qxz, qzy + qyz, qzz - qxx - qyy, 0],
        [qyz - qzy, qzx - qxz, qxy - qyx, qxx + qyy + qzz],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(k)
    q = vecs[[3, 0, 1, 2], np.argmax(vals)]
    return -q if q[0] < 0 else q


def threedmatch_transform_error(t_gt: np.ndarray, t_est: np.ndarray, info: np.ndarray) -> float:
    """The 3DMatch error E = xi^T Sigma xi / Sigma_00, xi = [t; q_xyz] of T_gt^-1 T_est.
    A pair is registered when E < 0.2^2."""
    delta = np.linalg.inv(t_gt) @ t_est
    xi = np.concatenate([delta[:3, 3], mat2quat(delta[:3, :3])[1:]])
    return float(xi @ info @ xi / info[0, 0])


def chamfer_predator(t_est, t_gt, src, ref, raw) -> float:
    """Predator/RPM-Net modified Chamfer distance (squared NN distances) against the clean shape
    `raw` (reference frame): src under T_est to raw, and ref to raw moved by T_est T_gt^-1."""
    src_t = apply_transform_np(src, t_est)
    src_clean = apply_transform_np(raw, np.asarray(t_est) @ np.linalg.inv(t_gt))
    return float(np.mean(cKDTree(raw).query(src_t)[0] ** 2) + np.mean(cKDTree(src_clean).query(ref)[0] ** 2))


def rmse_under(t_est, t_gt, src) -> float:
    """Mean distance between src under T_est and under T_gt (the training-time RR criterion)."""
    return float(np.mean(np.linalg.norm(apply_transform_np(src, t_est) - apply_transform_np(src, t_gt), axis=1)))


def inlier_ratio(ref_c, src_c, transform, radius: float = 0.1) -> float:
    """Fraction of correspondences with |ref - T src| < radius (0 for none)."""
    if len(ref_c) == 0:
        return 0.0
    return float(np.mean(np.linalg.norm(apply_transform_np(src_c, transform) - ref_c, axis=1) < radius))


def per_scene_mean(values, scenes) -> float:
    """Mean over scenes of the per-scene mean of `values` (the 3DMatch averaging)."""
    values, scenes = np.asarray(values, np.float64), np.asarray(scenes)
    return float(np.mean([values[scenes == s].mean() for s in np.unique(scenes)]))


def scored_pairs(ref_frames, src_frames) -> np.ndarray:
    """Which pairs 3DMatch's registration recall counts [P] bool: fragments i, j with |i - j| > 1
    (consecutive fragments share most of a trajectory's frames and are left out); a pair whose
    fragment numbers are unknown (< 0) counts."""
    i, j = np.asarray(ref_frames, np.int64), np.asarray(src_frames, np.int64)
    return (i < 0) | (j < 0) | (np.abs(j - i) > 1)


def threedmatch_recall(success, scenes, ref_frames, src_frames) -> dict[str, float]:
    """Registration recall as 3DMatch scores it: over the non-consecutive pairs, per scene, then the
    mean of scenes (`rr`); also pooled over those pairs (`rr_pairs`), their count (`rr_scored`)
    and the scene mean over every pair, consecutive ones included (`rr_with_consecutive`)."""
    success, scenes = np.asarray(success, np.float64), np.asarray(scenes)
    keep = scored_pairs(ref_frames, src_frames)
    out = {"rr_scored": int(keep.sum()), "rr_with_consecutive": per_scene_mean(success, scenes)}
    if keep.any():
        out["rr"] = per_scene_mean(success[keep], scenes[keep])
        out["rr_pairs"] = float(success[keep].mean())
    else:
        out["rr"] = out["rr_pairs"] = float("nan")
    return out
