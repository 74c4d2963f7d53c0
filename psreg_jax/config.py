"""Configuration: the base ml-collections config and its translation to the typed configs.

Config files in `configs/` start from `base_config()` and change what their experiment changes;
every value can be overridden on the command line (`--config.model.num_experts=16`).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib

import ml_collections
from ml_collections import config_dict

from psreg_jax.geometry.pyramid import BucketRule, PyramidConfig
from psreg_jax.model.geotransformer import ModelConfig
from psreg_jax.priors.encode import PriorConfig

_OPTIONAL = {"init_radius": float, "upsampling_width": int, "expert_dim": int, "capacity_factor_train": float,
             "capacity_factor_eval": float, "max_correspondences": int, "moe_layers": tuple,
             "bucket_growth": float}


def _section(dc) -> ml_collections.ConfigDict:
    out = ml_collections.ConfigDict()
    for f in dataclasses.fields(dc):
        v = getattr(dc, f.name)
        if v is None:
            out[f.name] = config_dict.placeholder(_OPTIONAL.get(f.name, object))
        else:
            out[f.name] = tuple(v) if isinstance(v, list) else v
    return out


def base_config() -> ml_collections.ConfigDict:
    """GeoTransformer's 3DMatch setting (no MoE, no prior); experiments change it."""
    c = ml_collections.ConfigDict()
    c.name = "geotransformer_3dmatch"
    c.seed = 7351
    c.pyramid = _section(PyramidConfig())
    c.pyramid.bucket_multiple = (128,)  # one value for all stages, or one per stage
    c.pyramid.bucket_growth = config_dict.placeholder(float)
    c.model = _section(ModelConfig())
    c.prior = _section(PriorConfig())
    c.prior.train_source = "none"  # none | gt | noisy_gt (a prior that training pairs carry)
    # noisy_gt: the ground truth moved by a rotation U[0, noise_deg] and translation U[0, noise_trans]
    # about random axes, replaced by a random motion with probability noise_outlier (priors that are
    # imperfect or wrong, like a first model's or FPFH's)
    c.prior.noise_deg = 15.0
    c.prior.noise_trans = 0.1
    c.prior.noise_outlier = 0.3
    c.prior.eval_source = "none"  # none | gt | file | model | fpfh
    c.prior.file_root = ""  # folder of <scene>/<i>_<j>.npz with estimated_transform
    c.prior.model_checkpoint = ""  # a psreg-jax export of the prior model (source = model)
    c.prior.iterations = 1  # passes at evaluation; PEAL/PSReg: 7 (the prior + 6 updates)
    c.prior.safeguard_min_points = 50  # training: fewer prior point matches -> use the ground truth
    c.data = ml_collections.ConfigDict()
    c.data.dataset = "3dmatch"  # 3dmatch | modelnet | packaged_objects | packaged_scans | synthetic
    # dataset root: 3DMatch the folder holding data/ and metadata/; ModelNet the
    # modelnet40_ply_hdf5_2048 folder; packaged_*: "" = the fetch cache (python -m psreg_jax.data.fetch)
    c.data.root = ""
    c.data.train_split = "train"
    c.data.eval_splits = ("3DMatch", "3DLoMatch")
    c.data.skip_corrupt = False  # skip unreadable fragments with a counted warning instead of failing
    # ModelNet-style datasets (modelnet, packaged_objects): the registration protocol
    c.data.protocol = "rpmnet"  # rpmnet (RPM-Net/Predator) | geotransformer
    c.data.p_keep = (0.7, 0.7)  # ModelLoNet: (0.5, 0.5)
    c.data.num_points = 717
    c.data.rotation_deg = 45.0
    c.data.point_limit = 30000
    c.data.synthetic_pairs = 64  # dataset = synthetic: number of generated pairs and their size
    c.data.synthetic_points = 1500
    c.data.batch_size = 1
    c.data.workers = 0
    c.data.augment = True
    c.data.rotation = 1.0
    c.data.noise = 0.005
    c.data.max_gt_correspondences = 4096
    c.data.num_targets = 128
    c.optim = ml_collections.ConfigDict()
    c.optim.name = "adam"  # adam (coupled L2, as the reference) | adamw
    c.optim.learning_rate = 1e-4
    c.optim.weight_decay = 1e-6
    c.optim.schedule = "exponential"  # exponential (x decay_rate per epoch) | warmup_cosine (ModelNet)
    c.optim.decay_rate = 0.95  # per epoch
    c.optim.warmup_steps = 10000  # warmup_cosine: linear from warmup_init * lr ...
    c.optim.warmup_init = 0.1
    c.optim.min_lr_ratio = 0.1  # ... then cosine down to min_lr_ratio * lr at train.num_steps
    c.optim.steps_per_epoch = config_dict.placeholder(int)  # None = pairs / batch size
    c.optim.grad_clip = config_dict.placeholder(float)
    c.train = ml_collections.ConfigDict()
    c.train.num_steps = 40 * 20642
    c.train.log_every = 50
    c.train.ckpt_every = 1000
    c.train.max_to_keep = 3
    c.train.max_seconds = config_dict.placeholder(float)  # stop (and checkpoint) after this wall time
    c.train.tensorboard = True
    c.eval = ml_collections.ConfigDict()
    c.eval.max_pairs = config_dict.placeholder(int)  # per split; None = all
    c.eval.methods = ("model", "fpfh_ransac", "icp")  # model = this config's network
    c.eval.ransac_samples = (5000, 2500, 1000, 500, 250)  # 3DMatch-like: RANSAC on the top-N matches
    c.eval.ransac_distance = 0.05
    c.eval.fpfh_voxel = 0.05  # the FPFH + RANSAC baseline (and the fpfh prior)
    c.eval.icp_distance = 0.1  # point-to-plane ICP from identity: max correspondence distance
    # 3DMatch: folder of <split>/<scene>/gt.log + gt.info (the official benchmark files); when set,
    # every row also gets the official recall ("rr_official") by scoring the est.log files written
    c.eval.benchmark_dir = ""
    c.eval.success_rre = 5.0  # objects: success at RRE < 5 deg and RTE < 0.1 x object radius
    c.eval.success_rte = 0.1
    c.loss = ml_collections.ConfigDict()
    c.loss.coarse_weight = 1.0
    c.loss.fine_weight = 1.0
    # Switch load-balancing: the paper writes L = L_c + L_f + L_g with coefficient 1; Switch's L_g
    # carries its own alpha = 0.01, which is this weight (summed over PSMoE layers)
    c.loss.balance_weight = 0.01
    c.loss.router_z_weight = 0.0
    return c


def psreg_config() -> ml_collections.ConfigDict:
    """PSReg: PEAL's prior machinery + PSMoE with ordered coding in every self block."""
    c = base_config()
    c.name = "psreg_3dmatch"
    c.model.moe = "prior"
    c.model.coding = "ordered"
    c.model.one_way_attention = True
    c.prior.train_source = "gt"
    c.prior.eval_source = "model"
    c.prior.iterations = 7
    return c


def modelnet_config() -> ml_collections.ConfigDict:
    """PSReg with GeoTransformer's ModelNet model (spec 2.5) on the RPM-Net/Predator protocol."""
    c = psreg_config()
    c.name = "psreg_modelnet"
    c.data.dataset = "modelnet"
    c.data.eval_splits = ("test",)
    c.data.augment = False  # the protocol itself draws crops, motions and noise per sample
    c.pyramid.num_stages = 3
    c.pyramid.init_voxel_size = 0.05
    c.pyramid.init_radius = 0.125
    c.pyramid.neighbor_limits = (20, 28, 39)  # calibrate_neighbor_limits on protocol samples
    c.pyramid.fine_stage = 0
    c.pyramid.patch_size = 128
    c.pyramid.bucket_multiple = (768, 256, 128)
    c.model.num_stages = 3
    c.model.fine_stage = 0
    c.model.init_radius = 0.125
    c.model.init_sigma = 0.1
    c.model.num_points_in_patch = 128
    c.model.num_correspondences = 128
    c.optim.schedule = "warmup_cosine"
    c.optim.warmup_steps = 10000
    c.train.num_steps = 400000
    c.train.ckpt_every = 10000
    return c


def model_config(c: ml_collections.ConfigDict) -> ModelConfig:
    m = dict(c.model)
    m["blocks"] = tuple(m["blocks"])
    if m.get("moe_layers") is not None:
        m["moe_layers"] = tuple(m["moe_layers"])
    return ModelConfig(**m)


def pyramid_config(c: ml_collections.ConfigDict) -> PyramidConfig:
    p = {k: v for k, v in c.pyramid.items() if k not in ("bucket_multiple", "bucket_growth")}
    p["neighbor_limits"] = tuple(p["neighbor_limits"])
    return PyramidConfig(**p)


def bucket_rule(c: ml_collections.ConfigDict) -> BucketRule:
    m = c.pyramid.bucket_multiple
    m = tuple(m) if isinstance(m, (tuple, list)) else (m,)
    return BucketRule(m[0] if len(m) == 1 else m, c.pyramid.bucket_growth)


def prior_config(c: ml_collections.ConfigDict) -> PriorConfig:
    return PriorConfig(**{f.name: c.prior[f.name] for f in dataclasses.fields(PriorConfig)})


def check_consistency(c: ml_collections.ConfigDict) -> None:
    """Cross-section checks that a single section cannot make."""
    if c.model.num_points_in_patch != c.pyramid.patch_size:
        raise ValueError(f"model.num_points_in_patch ({c.model.num_points_in_patch}) != "
                         f"pyramid.patch_size ({c.pyramid.patch_size})")
    if c.model.num_stages != c.pyramid.num_stages or c.model.fine_stage != c.pyramid.fine_stage:
        raise ValueError("model and pyramid disagree on num_stages / fine_stage")
    if c.model.moe == "prior" and c.prior.train_source == "none" and c.prior.eval_source == "none":
        raise ValueError("model.moe = 'prior' needs a prior source (prior.train_source / prior.eval_source)")


def load_config_file(path: str | pathlib.Path) -> ml_collections.ConfigDict:
    """Load `get_config()` from a config file (what `--config=FILE` does)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"psreg_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config()
