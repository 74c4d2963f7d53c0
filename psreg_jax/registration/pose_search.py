"""Clouds in any pose: the first model run on the source turned by every rotation of a group, and
FPFH + RANSAC or + spectral consistency with pose-independent normals, the fittest of them kept (`prior.fallback = 'search'`),
or the fittest few distinct poses as seeds for the passes (`prior.search_seeds`).

`estimate_many` is the batched part: one target, many sources, one compiled shape, the target's
structure embedding computed once.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial.transform import Rotation

from psreg_jax.baselines import fpfh_sc2
from psreg_jax.geometry import PairPyramid, collate_pairs
from psreg_jax.geometry.pyramid import build_cloud_pyramid, pair_bucket_sizes
from psreg_jax.io import check_points
from psreg_jax.metrics import rotation_error_deg
from psreg_jax.priors.sources import FPFHRansacPrior, ModelPrior
from psreg_jax.registration.confidence import DISTINCT_DEG, AlignmentFitness, select_by_fitness
from psreg_jax.registration.inference import (ref_rows_fn, registration_fn, registration_fn_given_ref_rows, rows_fit,
                                              validate_batch)


def pose_search(registrar, target: np.ndarray, source: np.ndarray, fitness=None) -> np.ndarray:
    """[4, 4]: the best, by fitness, of FPFH + RANSAC with pose-independent normals and the prior
    model (registrar.config.prior.model_checkpoint) run on the source turned by each rotation of
    prior.search_group (any input pose lands within ~63 degrees of one of the cube group's 24, within
    ~45, the training range, of one of the icosahedral group's 60),
    each composed back. registrar: an `api.Registrar`; target [N, 3], source [M, 3]."""
    return pose_search_seeds(registrar, target, source, fitness, 1)[0]


def pose_search_seeds(registrar, target: np.ndarray, source: np.ndarray, fitness=None, k: int = 1) -> list[np.ndarray]:
    """Up to k [4, 4] seeds of `pose_search`, fittest first, each a different pose
    (`distinct_fittest`): a symmetric shape's flips are separate seeds."""
    candidates, scores = search_candidates(registrar, target, source, fitness)
    return [candidates[i][1] for i in distinct_fittest([t for _, t in candidates], scores, k)]


def distinct_fittest(transforms: list[np.ndarray], scores: list[float], k: int,
                     distinct_deg: float = DISTINCT_DEG) -> list[int]:
    """Indices of up to k of `transforms` [4, 4], highest score first (ties: the later one), each
    rotated more than distinct_deg away from every one before it."""
    order = sorted(range(len(transforms)), key=lambda i: (-scores[i], -i))
    kept: list[int] = []
    for i in order:
        r = transforms[i][:3, :3]
        if all(rotation_error_deg(r, transforms[j][:3, :3]) > distinct_deg for j in kept):
            kept.append(i)
        if len(kept) == k:
            break
    return kept


def search_candidates(registrar, target: np.ndarray, source: np.ndarray, fitness=None):
    """([(name, [4, 4])], their fitness): the classical candidates of prior.search_fpfh (FPFH +
    RANSAC, FPFH + spectral consistency; pose-independent normals), then the prior model on the
    source turned by each rotation of prior.search_group, composed back."""
    cfg = registrar.config
    fitness = fitness or AlignmentFitness(target, source)
    e, p = cfg.eval, cfg.prior
    candidates = []
    if p.search_fpfh in ("ransac", "both"):
        fpfh = FPFHRansacPrior(e.fpfh_voxel, e.ransac_iterations, e.ransac_confidence, 0, e.fpfh_normal_factor,
                               e.fpfh_feature_factor, "centroid")
        candidates.append(("fpfh", np.asarray(fpfh(target, source), np.float64)))
    if p.search_fpfh in ("sc2", "both"):
        sc2 = fpfh_sc2(target, source, e.fpfh_voxel, e.fpfh_normal_factor, e.fpfh_feature_factor, "centroid")
        candidates.append(("fpfh sc2", np.asarray(sc2, np.float64)))
    first = registrar.prior_source("model") if p.model_checkpoint and p.search_group != "none" else None
    if isinstance(first, ModelPrior):
        rotations = Rotation.create_group(p.search_group).as_matrix()
        estimates = first.registrar.estimate_many(target, [source @ r.T for r in rotations])
        for k, (r, t) in enumerate(zip(rotations, estimates)):
            turn = np.eye(4)
            turn[:3, :3] = r
            candidates.append((f"rotation {k}", t @ turn))
    if not candidates:
        raise ValueError("the pose search has no candidates: prior.search_fpfh = 'none' and no rotations "
                         "(prior.search_group = 'none' or no prior.model_checkpoint)")
    _, scores = select_by_fitness(candidates, fitness)
    return candidates, scores


def estimate_many(variables, cfg, target: np.ndarray, sources: list[np.ndarray], batch_size: int = 8) -> list[np.ndarray]:
    """[4, 4] estimates (float64) of a model without prior (`cfg`: its typed Config) for several
    sources [M_i, 3] onto one target [N, 3]: the target's pyramid and its structure embedding are
    built once, and the pairs run `batch_size` at a time through one compiled shape (the last batch
    filled up with repeats)."""
    if cfg.model.needs_prior:
        raise ValueError("estimate_many runs a model without prior (a first model); this one needs a prior")
    if not sources:
        return []
    ref = build_cloud_pyramid(check_points(target, "target"), cfg.pyramid, name="ref")
    pairs = [PairPyramid(ref=ref, src=build_cloud_pyramid(check_points(s, "source"), cfg.pyramid, name="src"),
                         config=cfg.pyramid) for s in sources]
    sizes = pair_bucket_sizes(pairs, cfg.bucket)
    fn = None
    out: list[np.ndarray] = []
    for i in range(0, len(pairs), batch_size):
        chunk = pairs[i:i + batch_size]
        full = chunk + [chunk[-1]] * (min(batch_size, len(pairs)) - len(chunk))
        batch = collate_pairs(full, cfg.bucket, sizes=sizes)
        validate_batch(batch, cfg.model)
        if fn is None:
            fn = registration_fn(cfg.model)
            if len(pairs) > 1 and rows_fit(cfg.model, batch, pairs=1):  # the one reference's rows, kept
                fn = functools.partial(registration_fn_given_ref_rows(cfg.model),
                                       rows=ref_rows_fn(cfg.model)(variables, batch))
        out += [np.asarray(t, np.float64) for t in np.asarray(fn(variables, batch).transform)[:len(chunk)]]
    return out
