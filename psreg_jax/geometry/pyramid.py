"""The per-stage arrays of a registration pair, and their padding to static bucket sizes.

Layout of a padded pair (`psreg_jax.batch.PyramidArrays`, what the jitted model consumes); the
leading cloud axis is [ref, src] and a batch adds a leading B axis in front of it. S stages, N_s
the stage-s bucket:

  points[s]       [2, N_s, 3] float32   padded rows are zeros
  masks[s]        [2, N_s] bool         True for real points
  neighbors[s]    [2, N_s, k_s] int32   within-cloud indices; shadow index N_s
  subsampling[s]  [2, N_{s+1}, k_s]     stage s+1 queries into stage s; shadow N_s   (s < S-1)
  upsampling[s]   [2, N_s, u_s]         stage s queries into stage s+1; shadow N_{s+1} (s < S-1)
  lengths         [2, S] int32          real points per cloud and stage
  point_to_node   [2, N_f] int32        fine point -> node; padded rows hold the shadow N_c
  node_masks      [2, N_c] bool         non-empty nodes
  node_knn_indices[2, N_c, K] int32     patch points (fine indices); shadow N_f
  node_knn_masks  [2, N_c, K] bool

Indices are local to each cloud (unlike the reference's stacked ref+src arrays). Padding is
inert: a padded point is nobody's neighbour, and every shadow entry is remapped to the padded
size, so a gather through it hits the appended shadow row.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import jax
import numpy as np

from psreg_jax import checks
from psreg_jax.batch import PairBatch, PriorArrays, PyramidArrays
from psreg_jax.geometry._grid_search import RadiusGrid
from psreg_jax.geometry.grid import grid_subsample
from psreg_jax.geometry.neighbors import radius_neighbors
from psreg_jax.geometry.partition import Partition, point_to_node_partition
from psreg_jax.geometry.validation import check_cloud



@dataclasses.dataclass(frozen=True)
class PyramidConfig:
    """How to build the pyramid (3DMatch defaults).

    num_stages: number of stages S; stage 0 is the input cloud as given.
    init_voxel_size: v; stage s >= 1 is a grid subsampling of stage s-1 at v * 2**s.
    init_radius: r (default 2.5 v); stage-s neighbour radius r * 2**s, upsampling 2 r * 2**s.
    neighbor_limits: columns of the stage-s neighbour and subsampling tables.
    upsampling_width: columns of the upsampling tables; None = the reference's limit of stage s+1.
      The model only reads column 0 (nearest-neighbour upsampling), so 1 is enough and cheaper.
    fine_stage: stage whose points are the dense (fine) level of the patches (3DMatch 1, ModelNet 0).
    patch_size: K points per superpoint patch (3DMatch 64, ModelNet 128).
    min_coarse_points: the coarsest stage must keep at least this many points per cloud
      (the geometric embedding needs angle_k + 1 = 4 superpoints).
    """

    num_stages: int = 4
    init_voxel_size: float = 0.025
    init_radius: float | None = None
    neighbor_limits: tuple[int, ...] = (38, 36, 36, 38)
    upsampling_width: int | None = 1
    fine_stage: int = 1
    patch_size: int = 64
    min_coarse_points: int = 4

    def __post_init__(self):
        w = "pyramid."
        checks.integer_at_least(w + "num_stages", self.num_stages, 1)
        checks.positive(w + "init_voxel_size", self.init_voxel_size)
        checks.positive(w + "init_radius", self.init_radius, optional=True)
        if len(self.neighbor_limits) != self.num_stages:
            checks.fail(w + "neighbor_limits", self.neighbor_limits, f"needs one entry per stage ({self.num_stages})")
        for k in self.neighbor_limits:
            checks.integer_at_least(w + "neighbor_limits", k, 1)
        if self.upsampling_width is not None:
            checks.integer_at_least(w + "upsampling_width", self.upsampling_width, 1)
        checks.number(w + "fine_stage", self.fine_stage, lo=0, hi=self.num_stages - 1, integer=True)
        checks.integer_at_least(w + "patch_size", self.patch_size, 1)
        checks.integer_at_least(w + "min_coarse_points", self.min_coarse_points, 1)

    @property
    def radius(self) -> float:
        return self.init_radius if self.init_radius is not None else 2.5 * self.init_voxel_size

    def voxel_size(self, stage: int) -> float | None:
        """Grid size that produced `stage` (None for the input stage)."""
        return None if stage == 0 else self.init_voxel_size * 2**stage

    def neighbor_radius(self, stage: int) -> float:
        return self.radius * 2**stage

    def upsampling_limit(self, stage: int) -> int:
        if self.upsampling_width is not None:
            return int(self.upsampling_width)
        return int(self.neighbor_limits[stage + 1])


@dataclasses.dataclass
class CloudPyramid:
    """Unpadded per-stage arrays of one cloud (shadow index = that table's support count)."""

    points: list[np.ndarray]
    neighbors: list[np.ndarray]
    subsampling: list[np.ndarray]
    upsampling: list[np.ndarray]
    partition: Partition

    @property
    def lengths(self) -> list[int]:
        return [p.shape[0] for p in self.points]


@dataclasses.dataclass
class PairPyramid:
    ref: CloudPyramid
    src: CloudPyramid
    config: PyramidConfig


def _stage_points(points: np.ndarray, config: PyramidConfig, name: str) -> list[np.ndarray]:
    stages = [points.astype(np.float32)]
    for s in range(1, config.num_stages):
        stages.append(grid_subsample(stages[-1], config.voxel_size(s)))
    coarse = stages[-1].shape[0]
    if coarse < config.min_coarse_points:
        raise ValueError(
            f"{name}: stage {config.num_stages - 1} (voxel {config.voxel_size(config.num_stages - 1):g} m)"
            f" keeps {coarse} point(s), at least {config.min_coarse_points} are needed; "
            f"{_suggest_voxel(points, config)}"
        )
    return stages


def _suggest_voxel(points: np.ndarray, config: PyramidConfig) -> str:
    """Name an init_voxel_size that would keep enough coarse points (searching by halving)."""
    voxel = config.init_voxel_size
    for _ in range(20):
        voxel /= 2.0
        coarse = voxel * 2 ** (config.num_stages - 1)
        if grid_subsample(points, coarse).shape[0] >= config.min_coarse_points:
            return f"an init_voxel_size of {voxel:g} m (or fewer stages) would work"
    return "the cloud is too small or too concentrated to register at any voxel size"


def build_cloud_pyramid(points, config: PyramidConfig = PyramidConfig(), name: str = "cloud") -> CloudPyramid:
    """Grid pyramid, neighbour tables and patches of one cloud [N, 3]."""
    points = check_cloud(points, name)
    stages = _stage_points(points, config, name)
    # One search grid per stage: the upsampling radius of stage s is the neighbour radius of s+1.
    grids = [RadiusGrid(p, config.neighbor_radius(s)) for s, p in enumerate(stages)]
    neighbors, subsampling, upsampling = [], [], []
    for s in range(config.num_stages):
        r, k = config.neighbor_radius(s), config.neighbor_limits[s]
        neighbors.append(radius_neighbors(stages[s], None, r, k, grid=grids[s]))
        if s + 1 < config.num_stages:
            subsampling.append(radius_neighbors(stages[s + 1], None, r, k, grid=grids[s]))
            upsampling.append(
                radius_neighbors(
                    stages[s], None, 2.0 * r, config.upsampling_limit(s), grid=grids[s + 1]
                )
            )
    partition = point_to_node_partition(stages[config.fine_stage], stages[-1], config.patch_size)
    return CloudPyramid(stages, neighbors, subsampling, upsampling, partition)


def build_pair_pyramid(ref_points, src_points, config: PyramidConfig = PyramidConfig()) -> PairPyramid:
    """The pyramid of a (ref, src) pair; each cloud is processed on its own."""
    return PairPyramid(
        ref=build_cloud_pyramid(ref_points, config, name="ref"),
        src=build_cloud_pyramid(src_points, config, name="src"),
        config=config,
    )


@dataclasses.dataclass(frozen=True)
class BucketRule:
    """Rounds point counts up to a bucket so a jitted consumer compiles once per bucket.

    multiple: bucket granularity, one value for all stages or one per stage.
    growth: None -> the next multiple of `multiple`; a ratio > 1 -> a geometric ladder
      multiple * ceil(growth**k) (k = 0, 1, ...), so few distinct shapes cover a wide range.
    shapes: a ladder of whole-pyramid shapes (one padded size per stage, cheapest first, e.g. from
      `psreg_jax.geometry.buckets`): a pair takes the first shape that holds every stage, so an
      epoch compiles at most len(shapes) programs; a pair larger than all of them falls back to
      multiple / growth (one more compile).
    """

    multiple: int | tuple[int, ...] = 128
    growth: float | None = None
    shapes: tuple[tuple[int, ...], ...] = ()

    def __post_init__(self):
        for m in self.multiple if isinstance(self.multiple, tuple) else (self.multiple,):
            checks.integer_at_least("pyramid.bucket_multiple", m, 1)
        checks.number("pyramid.bucket_growth", self.growth, lo=1.0, lo_open=True, optional=True)
        lengths = {len(shape) for shape in self.shapes}
        if len(lengths) > 1:
            checks.fail("pyramid.bucket_shapes", self.shapes, "every shape needs one size per stage")
        for shape in self.shapes:
            for size in shape:
                checks.integer_at_least("pyramid.bucket_shapes", size, 1)

    def stage_multiple(self, stage: int) -> int:
        m = self.multiple[stage] if isinstance(self.multiple, tuple) else self.multiple
        return int(m)

    def size(self, count: int, stage: int = 0) -> int:
        m = self.stage_multiple(stage)
        count = max(int(count), 1)
        if self.growth is None:
            return m * math.ceil(count / m)
        k = 0
        while m * math.ceil(self.growth**k) < count:
            k += 1
        return m * math.ceil(self.growth**k)

    def sizes(self, counts: Sequence[int]) -> list[int]:
        """Per-stage counts -> per-stage padded sizes (the first ladder shape that holds them)."""
        for shape in self.shapes:
            if len(shape) != len(counts):
                raise ValueError(f"pyramid.bucket_shapes has {len(shape)} sizes per shape, the pyramid "
                                 f"{len(counts)} stages")
            if all(c <= s for c, s in zip(counts, shape)):
                return list(shape)
        return [self.size(c, s) for s, c in enumerate(counts)]


def pair_bucket_sizes(pairs: Sequence[PairPyramid], rule: BucketRule = BucketRule()) -> list[int]:
    """Per-stage padded sizes covering every cloud of `pairs`."""
    num_stages = pairs[0].config.num_stages
    return rule.sizes([max(max(p.ref.lengths[s], p.src.lengths[s]) for p in pairs) for s in range(num_stages)])


def _pad_rows(a: np.ndarray, rows: int, fill) -> np.ndarray:
    out = np.full((rows,) + a.shape[1:], fill, dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


def _remap_shadow(table: np.ndarray, shadow: int, new_shadow: int, rows: int) -> np.ndarray:
    table = np.where(table >= shadow, new_shadow, table).astype(np.int32)
    return _pad_rows(table, rows, new_shadow)


def _pad_cloud(cloud: CloudPyramid, sizes: Sequence[int], config: PyramidConfig) -> PyramidArrays:
    num_stages = config.num_stages
    n = cloud.lengths
    for s in range(num_stages):
        if n[s] > sizes[s]:
            raise ValueError(f"stage {s} has {n[s]} points, more than its padded size {sizes[s]}")
    f, c = config.fine_stage, num_stages - 1
    part = cloud.partition
    return PyramidArrays(
        points=tuple(_pad_rows(cloud.points[s], sizes[s], 0.0) for s in range(num_stages)),
        masks=tuple(np.arange(sizes[s]) < n[s] for s in range(num_stages)),
        neighbors=tuple(_remap_shadow(cloud.neighbors[s], n[s], sizes[s], sizes[s]) for s in range(num_stages)),
        subsampling=tuple(_remap_shadow(cloud.subsampling[s], n[s], sizes[s], sizes[s + 1])
                          for s in range(num_stages - 1)),
        upsampling=tuple(_remap_shadow(cloud.upsampling[s], n[s + 1], sizes[s + 1], sizes[s])
                         for s in range(num_stages - 1)),
        lengths=np.asarray(n, dtype=np.int32),
        point_to_node=_pad_rows(part.point_to_node, sizes[f], sizes[c]),
        node_masks=_pad_rows(part.node_masks, sizes[c], False),
        node_knn_indices=_remap_shadow(part.node_knn_indices, n[f], sizes[f], sizes[c]),
        node_knn_masks=_pad_rows(part.node_knn_masks, sizes[c], False),
    )


def stack_trees(trees: Sequence[Any]) -> Any:
    """Stack equal-structured pytrees of arrays along a new leading axis."""
    return jax.tree.map(lambda *xs: np.stack(xs, axis=0), *trees)


def pad_prior(prior: dict, num_nodes: int) -> PriorArrays:
    """A `psreg_jax.priors.prior_arrays` dict -> PriorArrays with anchors padded to `num_nodes`."""
    return PriorArrays(
        ref_idx=np.asarray(prior["prior_ref_idx"]), src_idx=np.asarray(prior["prior_src_idx"]),
        overlaps=np.asarray(prior["prior_overlaps"]), mask=np.asarray(prior["prior_mask"]),
        anchor_masks=np.stack([_pad_rows(np.asarray(a), num_nodes, False) for a in prior["anchors"]]),
    )


def pad_pair(
    pair: PairPyramid, rule: BucketRule = BucketRule(), sizes: Sequence[int] | None = None,
    prior: dict | None = None,
) -> PairBatch:
    """Pad one pair to bucket sizes (or explicit per-stage `sizes`); arrays get a [2] cloud axis.

    prior: optional `psreg_jax.priors.prior_arrays` output, padded into `PairBatch.prior`.
    """
    sizes = list(sizes) if sizes is not None else pair_bucket_sizes([pair], rule)
    if len(sizes) != pair.config.num_stages:
        raise ValueError(f"got {len(sizes)} padded sizes for {pair.config.num_stages} stages")
    pyramid = stack_trees([_pad_cloud(pair.ref, sizes, pair.config), _pad_cloud(pair.src, sizes, pair.config)])
    return PairBatch(pyramid=pyramid, prior=None if prior is None else pad_prior(prior, sizes[-1]))


def collate_pairs(
    pairs: Sequence[PairPyramid], rule: BucketRule = BucketRule(), sizes: Sequence[int] | None = None,
    priors: Sequence[dict] | None = None,
) -> PairBatch:
    """Pad B pairs to one common bucket and stack them: every array gets a leading [B] axis."""
    if not pairs:
        raise ValueError("collate_pairs needs at least one pair")
    configs = {p.config for p in pairs}
    if len(configs) != 1:
        raise ValueError("all pairs of a batch must share one PyramidConfig")
    sizes = list(sizes) if sizes is not None else pair_bucket_sizes(pairs, rule)
    priors = list(priors) if priors is not None else [None] * len(pairs)
    if len(priors) != len(pairs):
        raise ValueError(f"got {len(priors)} priors for {len(pairs)} pairs")
    if len({q is None for q in priors}) > 1:
        raise ValueError("either every pair of a batch has a prior or none has")
    return stack_trees([pad_pair(p, sizes=sizes, prior=q) for p, q in zip(pairs, priors)])


def _grow(a: np.ndarray, axis: int, size: int, fill) -> np.ndarray:
    a = np.asarray(a)
    pad = [(0, 0)] * a.ndim
    pad[axis] = (0, size - a.shape[axis])
    return np.pad(a, pad, constant_values=fill)


def _grow_table(table: np.ndarray, rows: int, shadow: int, new_shadow: int) -> np.ndarray:
    """An index table [..., R, k] whose value `shadow` means "no point": more rows, new shadow."""
    table = np.where(np.asarray(table) >= shadow, new_shadow, table).astype(np.int32)
    return _grow(table, table.ndim - 2, rows, new_shadow)


def repad_batch(batch: PairBatch, sizes: Sequence[int], fine_stage: int) -> PairBatch:
    """A collated batch [B, 2, ...] padded to larger per-stage `sizes` (the shadow indices moved):
    what `collate_pairs(..., sizes=sizes)` of the same pairs gives. Used when processes that load
    parts of one global batch must agree on its shape."""
    pyr = batch.pyramid
    old = [p.shape[-2] for p in pyr.points]
    sizes = [int(s) for s in sizes]
    if len(sizes) != len(old) or any(s < o for s, o in zip(sizes, old)):
        raise ValueError(f"cannot repad a batch of per-stage sizes {old} to {sizes}")
    if sizes == old:
        return batch
    ns, f, c = len(old), fine_stage, len(old) - 1
    pyramid = PyramidArrays(
        points=tuple(_grow(pyr.points[s], pyr.points[s].ndim - 2, sizes[s], 0.0) for s in range(ns)),
        masks=tuple(_grow(pyr.masks[s], pyr.masks[s].ndim - 1, sizes[s], False) for s in range(ns)),
        neighbors=tuple(_grow_table(pyr.neighbors[s], sizes[s], old[s], sizes[s]) for s in range(ns)),
        subsampling=tuple(_grow_table(pyr.subsampling[s], sizes[s + 1], old[s], sizes[s]) for s in range(ns - 1)),
        upsampling=tuple(_grow_table(pyr.upsampling[s], sizes[s], old[s + 1], sizes[s + 1]) for s in range(ns - 1)),
        lengths=np.asarray(pyr.lengths),
        point_to_node=_grow(np.where(np.asarray(pyr.point_to_node) >= old[c], sizes[c], pyr.point_to_node)
                            .astype(np.int32), pyr.point_to_node.ndim - 1, sizes[f], sizes[c]),
        node_masks=_grow(pyr.node_masks, pyr.node_masks.ndim - 1, sizes[c], False),
        node_knn_indices=_grow_table(pyr.node_knn_indices, sizes[c], old[f], sizes[f]),
        node_knn_masks=_grow(pyr.node_knn_masks, pyr.node_knn_masks.ndim - 2, sizes[c], False),
    )
    prior = batch.prior
    if prior is not None:
        prior = prior.replace(anchor_masks=_grow(prior.anchor_masks, prior.anchor_masks.ndim - 1, sizes[c], False))
    return batch.replace(pyramid=pyramid, prior=prior)
