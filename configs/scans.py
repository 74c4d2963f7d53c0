"""The scan architecture (the base of configs/rooms.py), and the previous scan model: the object
model's narrow architecture fine-tuned on the packaged real scans.

The packaged test fragments (Kinect and stereo tabletop views, 2.5 cm voxels) are 0.5-1.4 m across
their centroid and hold 0.5k-2.5k points, the scale and spacing the shipped object model already
sees; the training scenes are a tabletop (lms400, ~3.3k points) and a 13 m room lidar scan
(~16.5k points). Training pairs are therefore cut, each cloud to a 1 m ball around a point of its own
in the overlap (`data.crop_radius`; the tabletops are barely cut, the room crops hold ~0.9k-3k points) and the
run starts from the shipped object model (`train.init_from`). Stage 0 stays at the input's
2.5 cm spacing; the pyramid's coarser stages are the object model's (0.1 and 0.2 m voxels).
Priors: the ground truth perturbed in training (or a random motion 30 % of the time), FPFH +
RANSAC at evaluation, then the model's own estimate. Fetch first:
psreg-fetch --only scans --only furniture (the object model ships in the package).

    python -m psreg_jax.train --config=configs/scans.py --workdir=runs/scans

Measured here: ~1.4 steps/s on 2 cores (6 compiled shapes); step 6460 (85 min,
`--config.train.max_seconds=5100`, on the version-2 cut) shipped as `scans` until the two-stage
model of configs/rooms.py replaced it: on the version-3 test pairs RR 60.5 % (3DMatch-like) and
37.2 % (3DLoMatch-like), against 32.4 % / 0 % for the tuned FPFH + RANSAC
(experiments/results/scans_vs_fpfh.md). `configs/scans_wide.py` is the five-stage alternative on
whole fragments (12.6 s per step here).
"""

import pathlib

from psreg_jax.config import load_config_file


def get_config():
    c = load_config_file(pathlib.Path(__file__).with_name("objects.py"))
    c.name = "scans"
    c.data.dataset = "packaged_scans"
    c.data.train_split = "train"
    c.data.val_split = "val"  # the training scenes cut in other ways (psreg_jax/data/scan_validation.py)
    c.data.eval_splits = ("3DMatch", "3DLoMatch")
    c.data.train_p_keep_choices = ()
    c.prior.eval_source = "fpfh"  # the object model's first model is not a scan model
    # the FPFH + RANSAC baseline (and prior), tuned on the real-scan validation split (the training
    # scenes cut in other ways; its test scenes choose nothing): psreg-tune-baselines
    # --config=configs/scans.py --max-pairs 60 --voxels 0.025,0.05,0.075 --normal-factors 2
    # --feature-factors 5,8 --orients none,centroid   (RR 38.4 %; experiments/results/sweeps/fpfh_scans_val.json)
    c.eval.fpfh_voxel = 0.05
    c.eval.fpfh_normal_factor = 2.0
    c.eval.fpfh_feature_factor = 5.0
    c.eval.fpfh_orient = "centroid"
    c.prior.model_checkpoint = ""
    c.data.augment = True  # GeoTransformer's: full rotation of one cloud, 5 mm noise
    c.data.crop_radius = 1.0
    c.data.point_limit = 4000
    c.pyramid.neighbor_limits = (64, 29, 33)  # calibrate_neighbor_limits on 2 crops of every training pair
    c.pyramid.bucket_multiple = (256, 128, 32)
    c.pyramid.bucket_growth = 1.25  # whole fragments beyond the ladder (evaluation, dumps): few shapes
    # psreg-fit-buckets --config configs/scans.py --sample 0 --train-draws 4 --multiple 32:
    # 84 shapes -> 6 over 384 training draws, padding 39.8 % at stage 0
    c.pyramid.bucket_shapes = ((192, 128, 96), (3168, 384, 160), (3712, 416, 192), (3776, 480, 192),
                               (3488, 608, 224), (3872, 704, 256))
    c.train.init_from = "objects"
    c.train.eval_every = None
    c.train.best_metric = "loss"
    c.optim.learning_rate = 5e-4
    c.optim.warmup_steps = 100
    c.train.num_steps = 8000
    c.train.ckpt_every = 250
    c.train.max_seconds = 2 * 3600.0
    return c
