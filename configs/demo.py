"""CPU-sized PSReg for the demo: packaged objects, ModelNet protocol, narrow model, <= 15 min train.

Training priors are the ground truth perturbed (up to 15 deg / 0.1) or, 30 % of the time, a
random motion, so the model learns to use a prior and to ignore a wrong one; at evaluation the
prior is FPFH + RANSAC followed by the model's own estimate (prior.iterations passes).
"""

from psreg_jax.config import modelnet_config


def get_config():
    c = modelnet_config()
    c.name = "demo"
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
    # python -m psreg_jax.tune_baselines --config=configs/demo.py --max-pairs 50 --voxels 0.035,0.05,0.07
    #   --normal-factors 2,3,4 --feature-factors 5,8,12   (furniture_val chose the same for configs/objects.py)
    c.eval.fpfh_voxel = 0.035
    c.eval.fpfh_normal_factor = 4.0
    c.eval.fpfh_feature_factor = 12.0
    c.optim.learning_rate = 1e-3
    c.optim.warmup_steps = 200
    c.train.num_steps = 1100  # ~0.8 s per step on 2 CPU cores
    c.train.max_seconds = 15 * 60.0
    c.train.log_every = 20
    c.train.ckpt_every = 250
    return c
