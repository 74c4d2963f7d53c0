"""Clouds in any pose: the first model run on the source turned by every rotation of a group, and
FPFH + RANSAC with pose-independent normals, the fittest of them kept (`prior.fallback = 'search'`).

`estimate_many` is the batched part: one target, many sources, one compiled shape.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from psreg_jax.confidence import AlignmentFitness, select_by_fitness
from psreg_jax.geometry import PairPyramid, collate_pairs
from psreg_jax.geometry.pyramid import build_cloud_pyramid, pair_bucket_sizes
from psreg_jax.inference import register_batch
from psreg_jax.io import check_points
from psreg_jax.priors.sources import FPFHRansacPrior, ModelPrior


def pose_search(registrar, target: np.ndarray, source: np.ndarray, fitness=None) -> np.ndarray:
    """[4, 4]: the best, by fitness, of FPFH + RANSAC with pose-independent normals and the prior
    model (registrar.config.prior.model_checkpoint) run on the source turned by each rotation of
    prior.search_group (any input pose lands within ~60 degrees of one of the cube group's 24),
    each composed back. registrar: an `api.Registrar`; target [N, 3], source [M, 3]."""
    cfg = registrar.config
    fitness = fitness or AlignmentFitness(target, source)
    e = cfg.eval
    fpfh = FPFHRansacPrior(e.fpfh_voxel, e.ransac_iterations, e.ransac_confidence, 0, e.fpfh_normal_factor,
                           e.fpfh_feature_factor, "centroid")
    candidates = [("fpfh", np.asarray(fpfh(target, source), np.float64))]
    first = registrar.prior_source("model") if cfg.prior.model_checkpoint else None
    if isinstance(first, ModelPrior):
        rotations = Rotation.create_group(cfg.prior.search_group).as_matrix()
        estimates = first.registrar.estimate_many(target, [source @ r.T for r in rotations])
        for k, (r, t) in enumerate(zip(rotations, estimates)):
            turn = np.eye(4)
            turn[:3, :3] = r
            candidates.append((f"rotation {k}", t @ turn))
    best, _ = select_by_fitness(candidates, fitness)
    return candidates[best][1]


def estimate_many(variables, cfg, target: np.ndarray, sources: list[np.ndarray], batch_size: int = 8) -> list[np.ndarray]:
    """[4, 4] estimates (float64) of a model without prior (`cfg`: its typed Config) for several
    sources [M_i, 3] onto one target [N, 3]: the target's pyramid is built once, and the pairs run
    `batch_size` at a time through one compiled shape (the last batch filled up with repeats)."""
    if cfg.model.needs_prior:
        raise ValueError("estimate_many runs a model without prior (a first model); this one needs a prior")
    if not sources:
        return []
    ref = build_cloud_pyramid(check_points(target, "target"), cfg.pyramid, name="ref")
    pairs = [PairPyramid(ref=ref, src=build_cloud_pyramid(check_points(s, "source"), cfg.pyramid, name="src"),
                         config=cfg.pyramid) for s in sources]
    sizes = pair_bucket_sizes(pairs, cfg.bucket)
    out: list[np.ndarray] = []
    for i in range(0, len(pairs), batch_size):
        chunk = pairs[i:i + batch_size]
        full = chunk + [chunk[-1]] * (min(batch_size, len(pairs)) - len(chunk))
        res = register_batch(variables, collate_pairs(full, cfg.bucket, sizes=sizes), cfg.model)
        out += [np.asarray(t, np.float64) for t in np.asarray(res.transform)[:len(chunk)]]
    return out
