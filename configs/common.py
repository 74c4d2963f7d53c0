"""The presets the config files build on (the big_vision habit: configs as code, the shared part
here): `psreg_config` (PSReg on 3DMatch), `modelnet_config` (PSReg on the ModelNet protocol) and
`object_config` (the object models' narrow architecture on the packaged objects).

A config file imports them relatively, `from .common import psreg_config`: `load_config_file`
loads every file of this folder as a module of one package.
"""

import ml_collections

from psreg_jax.config import base_config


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
    c.data.val_split = "val"
    c.data.eval_splits = ("test",)
    c.data.augment = False  # the protocol itself draws crops, motions and noise per sample
    c.pyramid.num_stages = 3
    c.pyramid.init_voxel_size = 0.05  # -> kernel radius 0.125, sigma 0.1 (2.5 and 2.0 voxels)
    c.pyramid.neighbor_limits = (20, 28, 39)  # calibrate_neighbor_limits on protocol samples
    c.pyramid.fine_stage = 0
    c.pyramid.patch_size = 128
    c.pyramid.bucket_multiple = (768, 256, 128)
    c.model.num_correspondences = 128
    c.optim.schedule = "warmup_cosine"
    c.optim.warmup_steps = 10000
    c.train.num_steps = 400000
    c.train.ckpt_every = 10000
    return c


def object_config() -> ml_collections.ConfigDict:
    """The object models' narrow architecture (3 stages, 128 wide, 4 experts per PSMoE) on the
    packaged objects, ModelNet protocol: what configs/demo.py trains, and what configs/objects.py
    and the scan configs build on. Training priors are the ground truth perturbed (up to 15 deg /
    0.1) or, 30 % of the time, a random motion; at evaluation FPFH + RANSAC, then the model's own."""
    c = modelnet_config()
    c.name = "objects_base"
    c.data.dataset = "packaged_objects"
    c.data.eval_splits = ("test", "test_cgal")
    c.data.num_targets = 64
    c.data.max_gt_correspondences = 1024
    c.pyramid.patch_size = 32  # the geometry (stages, patch size, voxel -> radius) is set in pyramid.* only
    c.pyramid.bucket_multiple = (768, 384, 160)  # two or three shapes in all: few compiles
    c.model.num_correspondences = 64
    c.model.init_dim = 32
    c.model.group_norm = 8
    c.model.backbone_output_dim = 128
    c.model.transformer_hidden_dim = 128
    c.model.transformer_output_dim = 128
    c.model.num_experts = 4
    c.model.attention_block_rows = 64
    c.prior.train_source = "noisy_gt"
    c.prior.eval_source = "fpfh"
    c.prior.iterations = 3
    c.prior.max_correspondences = 512
    # the FPFH + RANSAC baseline (and prior), tuned on the pybullet validation objects:
    # psreg-tune-baselines --config=configs/demo.py --max-pairs 50 --voxels 0.035,0.05,0.07
    #   --normal-factors 2,3,4 --feature-factors 5,8,12   (furniture_val chose the same for configs/objects.py)
    c.eval.fpfh_voxel = 0.035
    c.eval.fpfh_normal_factor = 4.0
    c.eval.fpfh_feature_factor = 12.0
    c.optim.learning_rate = 1e-3
    c.optim.warmup_steps = 200
    c.train.num_steps = 1100
    c.train.max_seconds = 15 * 60.0
    c.train.log_every = 20
    c.train.ckpt_every = 250
    return c
