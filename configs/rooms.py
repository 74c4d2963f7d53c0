"""The scan model's second stage (the paper's protocol): PSReg on the rendered rooms, trained on
its first model's priors.

The shipped `scans` architecture (the object model's, with the PSMoE and the prior embedding) on the
rendered rooms corpus, cut as `configs/rooms_geotransformer.py` cuts it (1.25 m balls, at most 5000
points, fixed per pair at validation and test). Training priors: the first model's estimate of
every training pair, dumped once (PEAL's safeguard replaces one with fewer than 50 point matches
by the ground truth); at evaluation the first model's estimate, then the model's own.

    python -m psreg_jax.train --config=configs/rooms_geotransformer.py --workdir=runs/rooms_geotransformer
    python -m psreg_jax.export --workdir=runs/rooms_geotransformer --best --out=runs/rooms_geotransformer.psreg
    python -m psreg_jax.priors.dump --config=configs/rooms.py --checkpoint=runs/rooms_geotransformer.psreg \\
        --split train,val --out=runs/rooms_priors
    python -m psreg_jax.train --config=configs/rooms.py --workdir=runs/rooms \\
        --config.prior.file_root=runs/rooms_priors --config.prior.model_checkpoint=runs/rooms_geotransformer.psreg
"""

import pathlib

from psreg_jax.config import load_config_file


def get_config():
    first = load_config_file(pathlib.Path(__file__).with_name("rooms_geotransformer.py"))
    c = load_config_file(pathlib.Path(__file__).with_name("scans.py"))
    c.name = "rooms"
    for key in ("dataset", "train_split", "val_split", "eval_splits", "crop_radius", "crop_eval", "point_limit"):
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
    return c
