"""The typed pair batch: what enters `jit`, in three parts, validated in one place.

    PairBatch(pyramid=PyramidArrays, prior=PriorArrays | None, targets=TrainTargets | None)

All three are flax.struct dataclasses (pytrees), so a batch goes through `jit`, `vmap` and
`jax.device_put` as one value, and `batch.replace(prior=...)` swaps only the prior (iterative
registration keeps the pyramid on the device). Shapes below are for one pair (leading cloud
axis [2] = ref, src); a batch adds a leading [B] axis to every array. S stages, N_s padded
points of stage s, N_f / N_c the fine / coarse stage, K patch size, Cp prior slots, G ground-truth
node correspondences, T fine training targets. Padding conventions: see `geometry/pyramid.py`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.struct
import jax
import numpy as np

Array = Any


@flax.struct.dataclass
class PyramidArrays:
    """The padded pyramid of a pair (built by `geometry.pad_pair` / `collate_pairs`)."""

    points: tuple  # S x [2, N_s, 3] float32, padded rows zero
    masks: tuple  # S x [2, N_s] bool
    neighbors: tuple  # S x [2, N_s, k_s] int32, shadow N_s
    subsampling: tuple  # (S-1) x [2, N_{s+1}, k_s], shadow N_s
    upsampling: tuple  # (S-1) x [2, N_s, u_s], shadow N_{s+1}
    lengths: Array  # [2, S] int32 real points per cloud and stage
    point_to_node: Array  # [2, N_f] int32, padded rows hold the shadow N_c
    node_masks: Array  # [2, N_c] bool, non-empty nodes
    node_knn_indices: Array  # [2, N_c, K] int32 fine indices, shadow N_f
    node_knn_masks: Array  # [2, N_c, K] bool

    @property
    def num_stages(self) -> int:
        return len(self.points)


@flax.struct.dataclass
class PriorArrays:
    """Prior superpoint correspondences (PSMoE) and anchor superpoints (PEAL) under a T_p."""

    ref_idx: Array  # [Cp] int32
    src_idx: Array  # [Cp] int32
    overlaps: Array  # [Cp] float32
    mask: Array  # [Cp] bool
    anchor_masks: Array  # [2, N_c] bool (padded nodes are never anchors)


@flax.struct.dataclass
class TrainTargets:
    """What the losses need: the ground truth and its node correspondences."""

    transform: Array  # [4, 4] float32, src -> ref
    target_ref_idx: Array  # [T] int32 fine-stage training node pairs
    target_src_idx: Array  # [T]
    target_mask: Array  # [T] bool
    gt_ref_idx: Array  # [G] int32 all ground-truth node correspondences
    gt_src_idx: Array  # [G]
    gt_overlaps: Array  # [G] float32
    gt_mask: Array  # [G] bool


@flax.struct.dataclass
class PairBatch:
    pyramid: PyramidArrays
    prior: PriorArrays | None = None
    targets: TrainTargets | None = None

    def pair(self, b: int) -> "PairBatch":
        """Pair `b` of a batch (drops the leading [B] axis)."""
        return jax.tree.map(lambda x: np.asarray(x)[b], self)

    def validate(self, config) -> "PairBatch":
        """Raise ValueError naming the problem if this cannot be a [B, 2, ...] batch for the
        `ModelConfig`; returns self."""
        validate_pyramid(self.pyramid, config)
        if config.needs_prior and self.prior is None:
            raise ValueError("this model needs a prior (model.moe = 'prior' or one_way_attention): the batch has "
                             "none (pass priors= to collate_pairs)")
        return self


@dataclasses.dataclass
class LoadedBatch:
    """What the input pipeline yields: the device batch and host-side facts about it."""

    batch: PairBatch
    index: np.ndarray  # [B] source indices of the pairs
    prior_replaced: np.ndarray | None = None  # [B] the training safeguard replaced the prior


def _check_stage(st: int, p, m, nb, b: int) -> None:
    if p.shape[:2] != (b, 2) or p.ndim != 4 or p.shape[-1] != 3:
        raise ValueError(f"pyramid.points[{st}] must be [{b}, 2, N, 3], got {p.shape}")
    if not np.issubdtype(p.dtype, np.floating):
        raise ValueError(f"pyramid.points[{st}] must be floating, got {p.dtype}")
    if m.shape != p.shape[:3] or m.dtype != bool:
        raise ValueError(f"pyramid.masks[{st}] must be bool {p.shape[:3]}, got {m.dtype} {m.shape}")
    if not np.all(np.isfinite(p[m])):
        raise ValueError(f"pyramid.points[{st}] has non-finite coordinates on valid points")
    if nb.shape[:3] != p.shape[:3] or not np.issubdtype(nb.dtype, np.integer):
        raise ValueError(f"pyramid.neighbors[{st}] must be integer [{b}, 2, {p.shape[2]}, k], got {nb.dtype} {nb.shape}")
    if nb.min() < 0 or nb.max() > p.shape[2]:
        raise ValueError(f"pyramid.neighbors[{st}] indexes outside [0, {p.shape[2]}] (shadow = {p.shape[2]})")


def validate_pyramid(pyr: PyramidArrays, config) -> None:
    if not isinstance(pyr, PyramidArrays):
        raise ValueError(f"expected PyramidArrays, got {type(pyr).__name__}; build batches with "
                         "psreg_jax.geometry.collate_pairs")
    s = config.num_stages
    for key, n in (("points", s), ("masks", s), ("neighbors", s), ("subsampling", s - 1), ("upsampling", s - 1)):
        if len(getattr(pyr, key)) != n:
            raise ValueError(f"pyramid.{key} has {len(getattr(pyr, key))} stages, the model has {s}")
    pts0 = np.asarray(pyr.points[0])
    if pts0.ndim != 4 or pts0.shape[1] != 2 or pts0.shape[3] != 3:
        raise ValueError(f"pyramid.points[0] must be [B, 2, N, 3], got {pts0.shape}")
    for st in range(s):
        _check_stage(st, np.asarray(pyr.points[st]), np.asarray(pyr.masks[st]), np.asarray(pyr.neighbors[st]),
                     pts0.shape[0])
    k = np.asarray(pyr.node_knn_indices).shape[-1]
    if k != config.num_points_in_patch:
        raise ValueError(f"patches have {k} points, the model expects {config.num_points_in_patch}")
    if not np.asarray(pyr.masks[0]).any(axis=(1, 2)).all():
        raise ValueError("a pair of the batch has no valid points")
