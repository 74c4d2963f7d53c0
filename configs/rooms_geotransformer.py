"""The scan model's first model (the paper's two-stage protocol): GeoTransformer on the rendered rooms.

The object model's narrow architecture without priors (dense FFNs, no prior embedding, no one-way
attention), started from the shipped `objects_geotransformer` and trained on the rendered rooms
corpus (`python -m psreg_jax.data.fetch --only rooms`): pairs cut to a 1.25 m ball around a
random point of their overlap (the scale of the scans the shipped `scans` model registers), at most
5000 points per cloud, any rotation of one cloud (GeoTransformer's augmentation). Validation:
48 pairs drawn per validation room, cut the same way but fixed per pair
(`data.crop_eval`); the best checkpoint is the one with the best registration recall.

    python -m psreg_jax.train --config=configs/rooms_geotransformer.py --workdir=runs/rooms_geotransformer
    python -m psreg_jax.export --workdir=runs/rooms_geotransformer --best --out=runs/rooms_geotransformer.psreg

Its estimates on the training and validation pairs are the second stage's priors
(`configs/rooms.py`).
"""

import pathlib

from psreg_jax.config import load_config_file


def get_config():
    c = load_config_file(pathlib.Path(__file__).with_name("scans.py"))
    c.name = "rooms_geotransformer"
    c.data.dataset = "rooms"
    c.data.train_split = "train"
    c.data.val_split = "val"
    c.data.eval_splits = ("3DMatch", "3DLoMatch")
    c.data.crop_radius = 1.25
    c.data.crop_eval = True
    c.data.point_limit = 5000
    # python -m psreg_jax.geometry.buckets --config configs/rooms_geotransformer.py --train-draws 2 --sample 128
    # --multiple 32: 256 training draws, 12 shapes -> 6, padding 5.6 % at stage 0
    c.pyramid.bucket_shapes = ((5280, 608, 160), (5280, 704, 192), (5280, 832, 224), (5280, 960, 256),
                               (5280, 1088, 288), (5280, 1248, 320))
    c.model.moe = "none"
    c.model.one_way_attention = False
    c.prior.train_source = "none"
    c.prior.eval_source = "none"
    c.prior.model_checkpoint = ""
    c.prior.iterations = 1
    # the FPFH + RANSAC baseline tuned on 48 validation pairs drawn per room (cut the same way): python -m
    # psreg_jax.tune_baselines --config=configs/rooms_geotransformer.py --max-pairs 48 --voxels 0.05,0.075,0.1
    # --normal-factors 2,3 --feature-factors 5,8 --orients none,centroid   (RR 54.2 %; the 0.075 / 3 / 8 with
    # Open3D's normals chosen before on 24 evenly spaced pairs: 43.8 %)
    c.eval.fpfh_voxel = 0.075
    c.eval.fpfh_normal_factor = 2.0
    c.eval.fpfh_feature_factor = 5.0
    c.eval.fpfh_orient = "centroid"
    c.train.init_from = "objects_geotransformer"
    c.train.init_from_partial = False
    c.train.eval_every = 500
    c.train.eval_pairs = 48
    c.train.best_metric = "rr_error"
    c.train.ckpt_every = 250
    c.train.num_steps = 20000
    c.train.max_seconds = 2 * 3600.0
    c.optim.learning_rate = 5e-4
    c.optim.warmup_steps = 200
    return c
