"""The scan model in the paper's two stages on the rendered rooms (`psreg-fetch
--only rooms`), as variants: `--config=configs/rooms.py[:VARIANT]`.

    first   the first model: GeoTransformer (the object model's narrow architecture without priors:
            dense FFNs, no prior embedding, no one-way attention), started from the shipped
            `objects_geotransformer`. Training pairs: each cloud cut to a 1.25 m ball around a
            point of its own in the overlap (the scale of the scans the `scans` model registers),
            at most 5000 points per cloud, any rotation of one cloud (GeoTransformer's
            augmentation); validation on 48 pairs drawn per validation room, whole fragments as
            3DMatch evaluates them; the best checkpoint is the one with the best registration
            recall.
            (old name: configs/rooms_geotransformer.py)
    (none)  the second stage: PSReg (the `scans` architecture, with the PSMoE and the prior
            embedding), cut as `first` cuts; training priors are the first model's estimate of
            every training pair, dumped once (PEAL's safeguard replaces one with fewer than 50
            point matches by the ground truth); at evaluation the first model's estimate, then
            the model's own.
    mix     the second stage with 30 % of every training epoch drawn from the packaged real scans'
            training scenes (a room lidar scan and a tabletop, cut and point-limited as the rooms
            are; `data.train_mix`), started from a trained second stage. Both datasets' priors
            are the first model's, dumped into one folder (the scene names differ); validation
            and the best checkpoint on the validation rooms (the packaged scans have no
            validation split, and their test scenes choose nothing). (old name:
            configs/rooms_scans.py)

    python -m psreg_jax.train --config=configs/rooms.py:first --workdir=runs/rooms_geotransformer
    psreg-export --workdir=runs/rooms_geotransformer --best --out=runs/rooms_geotransformer.psreg
    psreg-dump-priors --config=configs/rooms.py:mix --checkpoint=runs/rooms_geotransformer.psreg \\
        --split train,val --out=runs/rooms_priors
    python -m psreg_jax.train --config=configs/rooms.py --workdir=runs/rooms \\
        --config.prior.file_root=runs/rooms_priors --config.prior.model_checkpoint=runs/rooms_geotransformer.psreg
    psreg-export --workdir=runs/rooms --best --out=runs/rooms.psreg
    python -m psreg_jax.train --config=configs/rooms.py:mix --workdir=runs/rooms_scans \\
        --config.prior.file_root=runs/rooms_priors --config.prior.model_checkpoint=runs/rooms_geotransformer.psreg \\
        --config.train.init_from=runs/rooms.psreg
"""

import pathlib

from psreg_jax.config import load_config_file

VARIANTS = ("first", "mix", "real")


def get_config(variant=None):
    first = _first()
    if variant == "first":
        return first
    c = load_config_file(pathlib.Path(__file__).with_name("scans.py"))
    c.name = "rooms"
    for key in ("dataset", "train_split", "val_split", "eval_splits", "crop_radius", "point_limit"):
        c.data[key] = first.data[key]
    c.pyramid.bucket_shapes = first.pyramid.bucket_shapes
    for key in ("fpfh_voxel", "fpfh_normal_factor", "fpfh_feature_factor", "fpfh_orient"):
        c.eval[key] = first.eval[key]
    c.prior.train_source = "file"
    c.prior.eval_source = "model"
    c.prior.model_checkpoint = ""  # the first model's export: --config.prior.model_checkpoint=...
    c.train.init_from = "objects"
    c.train.eval_every = 500
    c.train.eval_pairs = 48
    c.train.best_metric = "rr_error"
    c.train.num_steps = 20000
    c.train.max_seconds = 2 * 3600.0
    if variant == "mix":
        c.name = "rooms_scans"
        c.data.train_mix = ("packaged_scans:0.3",)
        c.optim.learning_rate = 2.5e-4  # a fine-tune of a trained second stage
        c.optim.warmup_steps = 100
        c.train.max_seconds = 4800.0
    if variant == "real":
        # the scan model for real sensors: validated on the real-scan validation split (the packaged
        # training scenes cut otherwise), the rendered rooms mixed in, priors as imperfect as a
        # classical first method's (the ground truth moved, or a random motion 40 % of the time),
        # FPFH + spectral consistency as the prior at evaluation, started from the shipped model
        c.name = "scans_real"
        c.data.dataset = "packaged_scans"
        c.data.val_split = "val"
        c.data.train_mix = ("rooms:0.6",)
        c.prior.train_source = "noisy_gt"
        c.prior.noise_outlier = 0.4
        c.prior.eval_source = "fpfh_sc2"
        c.prior.select = "fitness"
        c.prior.select_gain = 0.05
        c.eval.fpfh_voxel = 0.05  # FPFH + SC2 on the real-scan validation split (experiments/results/sweeps)
        c.eval.fpfh_normal_factor = 2.0
        c.eval.fpfh_feature_factor = 5.0
        c.eval.fpfh_orient = "centroid"
        c.train.init_from = "scans"
        c.train.eval_pairs = 60
        c.optim.learning_rate = 2.5e-4
        c.optim.warmup_steps = 100
        c.train.max_seconds = 4800.0
    return c


def _first():
    c = load_config_file(pathlib.Path(__file__).with_name("scans.py"))
    c.name = "rooms_geotransformer"
    c.data.dataset = "rooms"
    c.data.train_split = "train"
    c.data.val_split = "val"
    c.data.eval_splits = ("3DMatch", "3DLoMatch")
    c.data.crop_radius = 1.25
    c.data.point_limit = 5000
    # psreg-fit-buckets --config configs/rooms.py:first --train-draws 2 --sample 128
    # --multiple 32: 256 training draws, 12 shapes -> 6, padding 5.6 % at stage 0
    c.pyramid.bucket_shapes = ((5280, 608, 160), (5280, 704, 192), (5280, 832, 224), (5280, 960, 256),
                               (5280, 1088, 288), (5280, 1248, 320))
    c.model.moe = "none"
    c.model.one_way_attention = False
    c.prior.train_source = "none"
    c.prior.eval_source = "none"
    c.prior.model_checkpoint = ""
    c.prior.iterations = 1
    # the FPFH + RANSAC baseline tuned on 48 validation pairs drawn per room, whole fragments:
    # python experiments/sweep_fpfh_sc2.py --dataset rooms --split val --max-pairs 48
    # --settings 0.05,2,5,centroid 0.075,2,5,centroid 0.1,2,5,centroid   (RR 10.2 / 15.8 / 9.1 %;
    # experiments/results/sweeps/fpfh_sc2_rooms_val.json)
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
