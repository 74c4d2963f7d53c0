"""A five-stage PSReg on whole packaged scan fragments (2.5 cm): the alternative to configs/scans.py.

The PCL example scans span rooms and streets, so the 3DMatch model's four stages leave 1.2k
(median) to 3.8k superpoints per fragment; a fifth stage (0.4 m) brings that to 456 / 1552, and a
narrow backbone (init_dim 16, 512 channels at the last stage) and 128-wide transformer keep the
weights small. Neighbour limits calibrated on the 96 training pairs (calibrate_neighbor_limits,
keep ratio 0.8). Priors: the ground truth perturbed in training (or a random motion 30 % of the
time), FPFH + RANSAC at evaluation, then the model's own estimate.
Fetch first: psreg-fetch --only scans.

Measured here (`python experiments/bench_train.py --config configs/scans_wide.py --dataset-pair`,
2 cores, nothing else running): 12.6 s per training step on pair 0 (16.7k points), 14.8 GB peak
RSS, compile 44 s: too slow to train on this CPU (the structure embedding of ~1k superpoints,
2 x N x N x 128 floats plus its three angle branches, dominates the memory). No scan model ships
from this config; it is the starting point for a whole-fragment model on a faster machine
(the shipped scan model, configs/scans.py, trains on 1 m crops instead). Measured the same way (one
run each, a niced training beside it): this config 14.7 s / 14.7 GB; with a sixth stage (0.8 m,
neighbour limit 36, no ladder) 4.6 s / 4.8 GB per step on pair 0 (a room_lidar pair; the
tabletop scenes would keep only ~10-20 superpoints there), compile 53 s.

    python -m psreg_jax.train --config=configs/scans_wide.py --workdir=runs/scans_wide
"""

from .common import psreg_config


def get_config():
    c = psreg_config()
    c.name = "scans_wide"
    c.data.dataset = "packaged_scans"
    c.data.eval_splits = ("3DMatch", "3DLoMatch")
    c.pyramid.num_stages = 5
    c.pyramid.neighbor_limits = (14, 23, 28, 32, 35)
    # psreg-fit-buckets --config configs/scans_wide.py --sample 0: 17 shapes -> 6,
    # padding 6.4 % at stage 0 (8.8 % over all stages)
    c.pyramid.bucket_shapes = ((3776, 1040, 336, 112, 48), (17216, 13168, 6384, 2208, 656),
                               (17536, 13408, 6928, 2608, 928), (17632, 13712, 7808, 3344, 1216),
                               (17744, 13776, 8128, 3808, 1552), (17840, 13776, 8208, 4048, 1632))
    c.pyramid.bucket_growth = 1.25
    c.model.init_dim = 16
    c.model.group_norm = 8
    c.model.backbone_output_dim = 128
    c.model.transformer_hidden_dim = 128
    c.model.transformer_output_dim = 128
    c.model.num_experts = 4
    c.prior.train_source = "noisy_gt"
    c.prior.eval_source = "fpfh"
    c.prior.iterations = 3
    c.optim.learning_rate = 1e-3
    c.train.num_steps = 20000
    c.train.ckpt_every = 250
    c.train.log_every = 20
    return c
