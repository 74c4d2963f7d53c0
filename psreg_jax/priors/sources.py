"""Where a prior transform T_p comes from, behind one interface: `source(ref, src, **info) -> [4, 4]`.

* GroundTruthPrior      training: the pair's ground truth (info["transform"]).
* NpzPriorFile(root)    GeoTransformer/PEAL dumps: <root>/<scene>/<i>_<j>.npz, key estimated_transform.
* ModelPrior(...)       a psreg-jax model without prior (GeoTransformer / baseline config).
* FPFHRansacPrior(...)  the classical pipeline: Open3D FPFH features + RANSAC.
* IdentityPrior         T_p = I (clouds assumed roughly aligned).
`iterative_registration` runs N passes of a prior-guided model, each taking the previous estimate.
"""

from __future__ import annotations

import pathlib
from typing import Any, Callable

import numpy as np

from psreg_jax.geometry.correspondences import check_rigid_transform


class GroundTruthPrior:
    def __call__(self, ref, src, transform=None, **_):
        if transform is None:
            raise ValueError("the ground-truth prior needs the pair's transform")
        return check_rigid_transform(transform, "ground-truth transform")


class IdentityPrior:
    def __call__(self, ref, src, **_):
        return np.eye(4)


class NpzPriorFile:
    """Priors dumped per pair as `<root>/<scene>/<ref_frame>_<src_frame>.npz`."""

    def __init__(self, root: str | pathlib.Path, key: str = "estimated_transform"):
        self.root = pathlib.Path(root)
        self.key = key
        if not self.root.is_dir():
            raise FileNotFoundError(f"prior folder not found: {self.root}")

    def path(self, scene: str, ref_frame: int, src_frame: int) -> pathlib.Path:
        return self.root / scene / f"{ref_frame}_{src_frame}.npz"

    def __call__(self, ref, src, scene=None, ref_frame=None, src_frame=None, **_):
        if scene is None or ref_frame is None or src_frame is None:
            raise ValueError("a prior file needs scene, ref_frame and src_frame")
        path = self.path(scene, ref_frame, src_frame)
        if not path.is_file():
            raise FileNotFoundError(f"no prior for {scene} {ref_frame}-{src_frame}: {path} is missing")
        with np.load(path) as data:
            if self.key not in data:
                raise ValueError(f"{path} has no '{self.key}' (keys: {sorted(data.keys())})")
            return check_rigid_transform(data[self.key], f"{path}:{self.key}")


class FPFHRansacPrior:
    """Open3D FPFH + RANSAC feature matching (the classical baseline)."""

    def __init__(self, voxel_size: float = 0.05, max_iterations: int = 50000, confidence: float = 0.999,
                 seed: int = 0):
        self.voxel_size, self.max_iterations, self.confidence, self.seed = voxel_size, max_iterations, confidence, seed

    def features(self, points):
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
        pcd = pcd.voxel_down_sample(self.voxel_size)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * self.voxel_size, max_nn=30))
        fpfh = o3d.pipelines.registration.compute_fpfh_feature(
            pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * self.voxel_size, max_nn=100))
        return pcd, fpfh

    def __call__(self, ref, src, **_):
        import open3d as o3d

        reg = o3d.pipelines.registration
        o3d.utility.random.seed(self.seed)
        ref_pcd, ref_f = self.features(ref)
        src_pcd, src_f = self.features(src)
        dist = 1.5 * self.voxel_size
        result = reg.registration_ransac_based_on_feature_matching(
            src_pcd, ref_pcd, src_f, ref_f, True, dist,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
            reg.RANSACConvergenceCriteria(self.max_iterations, self.confidence),
        )
        return np.asarray(result.transformation)


class ModelPrior:
    """A trained psreg-jax model without prior (e.g. the GeoTransformer config) as the prior."""

    def __init__(self, variables, config, pyramid_config, bucket_rule):
        if config.moe == "prior" or config.one_way_attention:
            raise ValueError("the prior model must not itself need a prior (moe='prior'/one_way_attention)")
        self.variables, self.config = variables, config
        self.pyramid_config, self.bucket_rule = pyramid_config, bucket_rule

    def __call__(self, ref, src, **_):
        from psreg_jax.geometry import build_pair_pyramid, collate_pairs
        from psreg_jax.inference import register_batch

        pair = build_pair_pyramid(ref, src, self.pyramid_config)
        out = register_batch(self.variables, collate_pairs([pair], self.bucket_rule), self.config)
        return out["transform"][0].astype(np.float64)


def iterative_registration(variables, config, pair, prior_transform, prior_config, bucket_rule,
                           iterations: int, sizes=None) -> list[dict[str, Any]]:
    """`iterations` passes of a prior-guided model on one PairPyramid, each using the previous
    estimate as the prior (PEAL/PSReg: the first prior, then 6 updates). A pass that returns an
    invalid estimate keeps the previous prior. Returns every pass's outputs (last = final)."""
    from psreg_jax.geometry import collate_pairs
    from psreg_jax.inference import register_batch
    from psreg_jax.priors.encode import prior_arrays

    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    prior = check_rigid_transform(prior_transform, "prior transform")
    passes = []
    for _ in range(iterations):
        arrays = prior_arrays(pair, prior, prior_config)
        out = register_batch(variables, collate_pairs([pair], bucket_rule, sizes=sizes, priors=[arrays]), config)
        out = {k: v[0] for k, v in out.items()}
        out["prior_transform"] = prior
        out["prior_count"] = arrays["prior_count"]
        passes.append(out)
        if out["valid"]:
            prior = out["transform"].astype(np.float64)
    return passes


def make_prior_source(name: str, **kwargs) -> Callable:
    sources = {"gt": GroundTruthPrior, "identity": IdentityPrior, "file": NpzPriorFile,
               "fpfh": FPFHRansacPrior, "model": ModelPrior}
    if name not in sources:
        raise ValueError(f"unknown prior source {name!r}; expected one of {sorted(sources)}")
    return sources[name](**kwargs)
