"""From a prior transform T_p to what the model consumes (NumPy, outside `jit`).

* prior superpoint correspondences (PSReg): node pairs whose patch overlap under T_p exceeds
  tau_o, computed exactly like the ground-truth node correspondences; numbered in row-major order
  over (ref node, src node), padded to `max_correspondences` slots with a mask. Above the cap the
  highest-overlap pairs are kept (still numbered row-major) and `prior_truncated` is set.
* anchor superpoints (PEAL): nodes of the fine points that have a cross-cloud partner within
  `anchor_radius` (0.0375 m) under T_p. With fewer than `min_anchor_points` such fine points on
  either side, the `min_anchor_points` closest cross-cloud fine pairs under T_p are used instead
  (PEAL falls back to ground truth in training and to the prior's own correspondences or random
  points at test; a distance-ranked set is the deterministic equivalent when neither exists).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from psreg_jax import checks

from psreg_jax.geometry.correspondences import (
    apply_transform_np,
    check_rigid_transform,
    node_correspondences,
    patch_points,
)


TRAIN_SOURCES = ("none", "gt", "noisy_gt", "file", "model")
EVAL_SOURCES = ("none", "identity", "gt", "file", "model", "fpfh", "fpfh_sc2")


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """Where priors come from and how a prior transform becomes model inputs (surface: prior.*)."""

    matching_radius: float = 0.05  # as the ground-truth node correspondences
    tau_o: float = 0.0  # keep prior pairs with overlap > tau_o (paper: 0 is best)
    max_correspondences: int = 2048
    anchor_radius: float = 0.0375  # PEAL: fine points with a partner this close are putative overlap
    min_anchor_points: int = 100
    # the prior training pairs carry: none | gt | noisy_gt | file (a first model's dumped estimates,
    # prior.file_root; fixed pairs, 3DMatch format) | model (prior.model_checkpoint run on every
    # augmented training pair; for datasets that draw crops per epoch). file and model go through
    # PEAL's safeguard (safeguard_min_points); gt and noisy_gt do not need it.
    train_source: str = "none"
    # noisy_gt: the ground truth moved by a rotation U[0, noise_deg] and translation U[0, noise_trans]
    # about random axes, replaced by a random motion with probability noise_outlier (priors that are
    # imperfect or wrong, like a first model's or FPFH's)
    noise_deg: float = 15.0
    noise_trans: float = 0.1
    noise_outlier: float = 0.3
    eval_source: str = "none"  # none | identity | gt | file | model | fpfh (FPFH + RANSAC) | fpfh_sc2 (+ SC2)
    file_root: str = ""  # folder of <scene>/<i>_<j>.npz with estimated_transform (source = file)
    model_checkpoint: str = ""  # the prior model (source = model): an export, a workdir or a shipped model's name
    iterations: int = 1  # passes at evaluation; PEAL/PSReg: 7 (the prior + 6 updates)
    safeguard_min_points: int = 50  # training: fewer prior point matches -> use the ground truth
    safeguard_radius: float = 0.0375
    # evaluation: run the model on the source moved by the prior (a rotation-variant network then sees
    # nearly aligned clouds whatever the input pose); the estimate is composed back
    canonical: bool = False
    # evaluation: which estimate a registration returns: the last pass's (last), or the one of the
    # prior and the passes that puts the most source points on the target surface (fitness)
    select: str = "last"
    # select = fitness: a pass replaces the prior only when its fitness beats the prior's by at least
    # this much (a good prior is not traded for a pass that fits about as well)
    select_gain: float = 0.0
    # evaluation: when the chosen estimate's fitness is below fallback_below, search the pose
    # (Registrar.pose_search: FPFH with pose-independent normals and the prior model over the
    # rotations of search_group, scipy's T 12 | O 24 | I 60), run the passes from the best in the
    # canonical frame, and return the fittest of every estimate (search: any input pose)
    fallback: str = "none"
    fallback_below: float = 0.6
    search_group: str = "O"  # or none: no rotations, the classical candidates alone
    # the search's classical candidates (pose-independent normals): FPFH + RANSAC (ransac), FPFH +
    # spectral consistency (sc2), both, or none
    search_fpfh: str = "ransac"
    # after a search: of the estimates within search_tie of the best fitness, the smallest rotation
    search_tie: float = 0.0
    # after a search: a search estimate replaces the first estimates only when its fitness beats the
    # first answer's by at least this much (else the fittest of the first estimates)
    search_gain: float = 0.0
    # search when the first answer's confidence (eval.confidence_weights) is below this, instead of
    # when its fitness is below fallback_below; 0 = the fitness trigger
    search_below_confidence: float = 0.0
    # after a search, which estimate comes back: fitness (the fittest, with search_gain), confidence
    # (the most confident search estimate, when it is more confident than the first answer) or
    # agreement (the search estimate its own path's correspondences agree with most, when it is
    # more confident than the first answer)
    search_select: str = "fitness"
    # a search runs the passes from this many of its fittest seeds (distinct poses, more than 30
    # degrees apart), each in its own frame; every estimate of every seed competes in the choice
    search_seeds: int = 1

    def __post_init__(self):
        w = "prior."
        checks.positive(w + "matching_radius", self.matching_radius)
        checks.number(w + "tau_o", self.tau_o, lo=0.0, hi=1.0)
        checks.integer_at_least(w + "max_correspondences", self.max_correspondences, 1)
        checks.positive(w + "anchor_radius", self.anchor_radius)
        checks.integer_at_least(w + "min_anchor_points", self.min_anchor_points, 1)
        checks.choice(w + "train_source", self.train_source, TRAIN_SOURCES)
        checks.number(w + "noise_deg", self.noise_deg, lo=0.0, hi=180.0)
        checks.number(w + "noise_trans", self.noise_trans, lo=0.0)
        checks.fraction(w + "noise_outlier", self.noise_outlier)
        checks.choice(w + "eval_source", self.eval_source, EVAL_SOURCES)
        checks.integer_at_least(w + "iterations", self.iterations, 1)
        checks.integer_at_least(w + "safeguard_min_points", self.safeguard_min_points, 0)
        checks.positive(w + "safeguard_radius", self.safeguard_radius)
        checks.choice(w + "select", self.select, ("last", "fitness"))
        checks.fraction(w + "select_gain", self.select_gain)
        checks.choice(w + "fallback", self.fallback, ("none", "search"))
        checks.fraction(w + "fallback_below", self.fallback_below)
        checks.choice(w + "search_group", self.search_group, ("T", "O", "I", "none"))
        checks.choice(w + "search_fpfh", self.search_fpfh, ("ransac", "sc2", "both", "none"))
        checks.fraction(w + "search_tie", self.search_tie)
        checks.fraction(w + "search_gain", self.search_gain)
        checks.fraction(w + "search_below_confidence", self.search_below_confidence)
        checks.choice(w + "search_select", self.search_select, ("fitness", "confidence", "agreement"))
        checks.integer_at_least(w + "search_seeds", self.search_seeds, 1)


def prior_arrays(pair, prior_transform, config: PriorConfig = PriorConfig()) -> dict:
    """Prior arrays of an (unpadded) PairPyramid under `prior_transform` (maps src onto ref).

    Returns prior_ref_idx / prior_src_idx [Cp] int32, prior_overlaps [Cp] float32, prior_mask [Cp],
    prior_count (before the cap), prior_truncated, and anchors: [ref [Nc_ref], src [Nc_src]] bool.
    """
    t = check_rigid_transform(prior_transform, "prior transform")
    cfg = pair.config
    f = cfg.fine_stage
    clouds = (pair.ref, pair.src)
    nodes = [c.points[-1] for c in clouds]
    fine = [c.points[f] for c in clouds]
    parts = [c.partition for c in clouds]
    patches = [patch_points(fine[i], parts[i].node_knn_indices, parts[i].node_knn_masks) for i in range(2)]
    corr = node_correspondences(
        nodes[0], nodes[1], patches[0], patches[1], parts[0].node_knn_masks, parts[1].node_knn_masks,
        t, config.matching_radius, parts[0].node_masks, parts[1].node_masks,
    )
    keep = corr.overlaps > config.tau_o
    ref_idx, src_idx, overlaps = corr.ref_idx[keep], corr.src_idx[keep], corr.overlaps[keep]
    count = ref_idx.shape[0]
    cap = config.max_correspondences
    if count > cap:
        best = np.sort(np.argsort(-overlaps, kind="stable")[:cap])  # row-major order kept
        ref_idx, src_idx, overlaps = ref_idx[best], src_idx[best], overlaps[best]
    n = ref_idx.shape[0]
    out = {
        "prior_ref_idx": np.zeros(cap, np.int32), "prior_src_idx": np.zeros(cap, np.int32),
        "prior_overlaps": np.zeros(cap, np.float32), "prior_mask": np.arange(cap) < n,
        "prior_count": count, "prior_truncated": count > cap,
    }
    out["prior_ref_idx"][:n], out["prior_src_idx"][:n], out["prior_overlaps"][:n] = ref_idx, src_idx, overlaps
    out["anchors"] = anchor_superpoints(fine, parts, t, config)
    return out


def putative_overlap_points(fine, transform, radius: float):
    """Indices of ref / src fine points with a partner within `radius` once src is moved by T_p."""
    src_moved = apply_transform_np(fine[1].astype(np.float64), transform)
    ref_tree, src_tree = cKDTree(fine[0]), cKDTree(src_moved)
    d_ref, _ = src_tree.query(fine[0], k=1, distance_upper_bound=radius)
    d_src, _ = ref_tree.query(src_moved, k=1, distance_upper_bound=radius)
    return np.flatnonzero(np.isfinite(d_ref)), np.flatnonzero(np.isfinite(d_src)), d_ref, d_src, ref_tree, src_moved


def anchor_superpoints(fine, parts, transform, config: PriorConfig) -> list[np.ndarray]:
    ref_pts, src_pts, _, _, ref_tree, src_moved = putative_overlap_points(fine, transform, config.anchor_radius)
    k = config.min_anchor_points
    if min(ref_pts.size, src_pts.size) < k:
        d, nn = ref_tree.query(src_moved, k=1)
        closest = np.argsort(d, kind="stable")[:k]
        src_pts, ref_pts = np.unique(closest), np.unique(nn[closest])
    anchors = []
    for part, pts in zip(parts, (ref_pts, src_pts)):
        a = np.zeros(part.node_masks.shape[0], bool)
        a[part.point_to_node[pts]] = True
        anchors.append(a)
    return anchors


def count_prior_point_correspondences(fine, transform, radius: float) -> int:
    """Fine ref points with a src partner within `radius` under T_p (PEAL's training safeguard
    replaces T_p by the ground truth when this is below 50)."""
    return int(putative_overlap_points(fine, check_rigid_transform(transform), radius)[0].size)


def training_prior(pair, prior_transform, gt_transform, config: PriorConfig = PriorConfig()):
    """PEAL's training safeguard: a prior with fewer than `config.safeguard_min_points` fine point
    correspondences within `config.safeguard_radius` is replaced by the ground truth.
    Returns (transform, replaced)."""
    f = pair.config.fine_stage
    fine = [pair.ref.points[f], pair.src.points[f]]
    count = count_prior_point_correspondences(fine, prior_transform, config.safeguard_radius)
    if count < config.safeguard_min_points:
        return check_rigid_transform(gt_transform, "ground-truth transform"), True
    return check_rigid_transform(prior_transform, "prior transform"), False
