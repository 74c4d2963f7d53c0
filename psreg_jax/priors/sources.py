"""Where a prior transform T_p comes from, behind one interface: `source(ref, src, **info) -> [4, 4]`.

* GroundTruthPrior      training: the pair's ground truth (info["transform"]).
* NpzPriorFile(root)    GeoTransformer/PEAL dumps: <root>/<scene>/<i>_<j>.npz, key estimated_transform.
* ModelPrior(registrar) a psreg-jax model without prior (GeoTransformer / baseline config).
* FPFHRansacPrior(...)  the classical pipeline: Open3D FPFH features + RANSAC.
* FPFHSpectralPrior(...) FPFH correspondences + spectral consistency (SC2-PCR's estimator).
* IdentityPrior         T_p = I (clouds assumed roughly aligned).
`make_prior_source(name, config)` builds any of them from a typed config. The passes of a
prior-guided model, each taking the previous estimate, are `registration.inference.iterative_registration`.
"""

from __future__ import annotations

import pathlib
from typing import Callable

import numpy as np

from psreg_jax.baselines import fpfh_ransac, fpfh_sc2
from psreg_jax.geometry.correspondences import check_rigid_transform


class GroundTruthPrior:
    def __call__(self, ref, src, transform=None, **_):
        if transform is None:
            raise ValueError("the ground-truth prior needs the pair's transform")
        return check_rigid_transform(transform, "ground-truth transform")


class IdentityPrior:
    def __call__(self, ref, src, **_):
        return np.eye(4)


class FixedPrior:
    """One given transform for every pair."""

    def __init__(self, transform):
        self.transform = check_rigid_transform(np.asarray(transform, np.float64), "prior transform")

    def __call__(self, ref, src, **_):
        return self.transform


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
                 seed: int = 0, normal_factor: float = 2.0, feature_factor: float = 5.0, orient: str = "none",
                 max_points: int = 0):
        self.voxel_size, self.max_iterations, self.confidence, self.seed = voxel_size, max_iterations, confidence, seed
        self.normal_factor, self.feature_factor, self.orient = normal_factor, feature_factor, orient
        self.max_points = max_points

    def __call__(self, ref, src, **_):
        return fpfh_ransac(ref, src, self.voxel_size, self.max_iterations, self.confidence, self.seed,
                           self.normal_factor, self.feature_factor, self.orient, self.max_points)


class FPFHSpectralPrior:
    """FPFH correspondences solved by spectral consistency (`baselines.fpfh_sc2`, SC2-PCR's estimator)."""

    def __init__(self, voxel_size: float = 0.05, normal_factor: float = 2.0, feature_factor: float = 5.0,
                 orient: str = "none", max_points: int = 0):
        self.voxel_size, self.normal_factor, self.feature_factor, self.orient = voxel_size, normal_factor, feature_factor, orient
        self.max_points = max_points

    def __call__(self, ref, src, **_):
        return fpfh_sc2(ref, src, self.voxel_size, self.normal_factor, self.feature_factor, self.orient,
                        max_points=self.max_points)


class ModelPrior:
    """A trained psreg-jax model without prior (e.g. the GeoTransformer config) as the prior.

    registrar: a `psreg_jax.registration.api.Registrar` (or anything with `.config` and `.register_arrays`)."""

    def __init__(self, registrar):
        if registrar.config.model.needs_prior:
            raise ValueError("the prior model must not itself need a prior (moe='prior'/one_way_attention)")
        self.registrar = registrar

    def __call__(self, ref, src, **_):
        return self.registrar.register_arrays(ref, src).transform.astype(np.float64)


def make_prior_source(name, config=None, load_prior_model: Callable | None = None) -> Callable:
    """A prior source by name ('none'/'identity', 'gt', 'file', 'fpfh', 'fpfh_sc2', 'model'), a [4, 4] array or a
    callable; `config` (a typed `Config`) supplies prior.file_root, prior.model_checkpoint and the
    FPFH settings; `load_prior_model` (checkpoint or shipped name -> ModelPrior, e.g.
    `psreg_jax.registration.api.load_prior_model`) loads the prior model of 'model'."""
    if callable(name):
        return name
    if isinstance(name, (np.ndarray, list, tuple)):
        return FixedPrior(name)
    if name in ("none", "identity"):
        return IdentityPrior()
    if name == "gt":
        return GroundTruthPrior()
    if name == "fpfh":
        e = getattr(config, "eval", None)
        return FPFHRansacPrior(0.05) if e is None else FPFHRansacPrior(
            e.fpfh_voxel, e.ransac_iterations, e.ransac_confidence, 0, e.fpfh_normal_factor, e.fpfh_feature_factor,
            e.fpfh_orient, e.fpfh_max_points)
    if name == "fpfh_sc2":
        e = getattr(config, "eval", None)
        return FPFHSpectralPrior(0.05) if e is None else FPFHSpectralPrior(
            e.fpfh_voxel, e.fpfh_normal_factor, e.fpfh_feature_factor, e.fpfh_orient, e.fpfh_max_points)
    if name == "file":
        if config is None or not config.prior.file_root:
            raise ValueError("prior 'file' needs prior.file_root (a folder of <scene>/<i>_<j>.npz)")
        return NpzPriorFile(config.prior.file_root)
    if name == "model":
        if config is None or not config.prior.model_checkpoint:
            raise ValueError("this config takes its prior from a prior model (prior.eval_source = 'model'): "
                             "set prior.model_checkpoint to an export of it, or pass prior='fpfh', "
                             "'identity' or a [4, 4] array")
        if load_prior_model is None:
            raise ValueError("prior 'model' needs load_prior_model (psreg_jax.registration.api.load_prior_model) to load "
                             f"{config.prior.model_checkpoint!r}")
        return load_prior_model(config.prior.model_checkpoint)
    raise ValueError(f"prior must be 'fpfh', 'fpfh_sc2', 'identity', 'none', 'gt', 'file', 'model', a [4, 4] array or a "
                     f"callable, got {name!r}")
