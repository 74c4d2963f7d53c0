"""The shipped object model's first stage: the demo architecture trained long on real CAD shapes.

Its step 9000 shipped as `objects` until the two-stage model (`configs/objects_psreg.py`, which
fine-tunes it on a first model's priors) replaced it.

Packaged Sweet Home 3D furniture + pybullet robot meshes (`psreg-fetch --only
furniture`), ModelNet protocol crops drawn per epoch at p_keep 0.5 or 0.7 (one per pair, at random;
the shipped model's first 3050 steps were 0.7 only), whole models held out
(`furniture_val`, `furniture_test`) and the CGAL meshes as the out-of-distribution test. Training
priors as the demo's (the ground truth perturbed up to 15 deg / 0.1, or a random motion 30 % of
the time); at evaluation the prior is the estimate of the shipped first model,
`objects_geotransformer` (`configs/objects_geotransformer.py`), then the model's own estimate
(`register`'s default; it was FPFH + RANSAC before that model shipped). Resumable:
rerun the same command on the same workdir and it continues (`train.max_seconds` per run).

    python -m psreg_jax.train --config=configs/objects.py --workdir=runs/objects
"""

from .common import object_config


def get_config():
    c = object_config()
    c.name = "objects"
    c.data.train_split = "furniture_train+robots_train"
    c.data.val_split = "furniture_val"
    c.data.eval_splits = ("furniture_test", "test_cgal")
    c.data.train_p_keep_choices = (0.5, 0.7)  # ModelNet and ModelLoNet crops; validation/test at p_keep
    # RANSAC on the model's correspondences, tuned on furniture_val: psreg-tune-baselines
    # --config=configs/objects.py --model objects --max-pairs 34 --voxels 0.035 --normal-factors 4
    # --feature-factors 12   (distance 0.025: 73.5 % success; 0.05: 58.8 %)
    c.eval.ransac_distance = 0.025
    c.prior.eval_source = "model"
    c.prior.model_checkpoint = "objects_geotransformer"  # a shipped model's name
    c.optim.warmup_steps = 500
    c.train.num_steps = 30000  # the cosine schedule's length; several runs of max_seconds get there
    c.train.max_seconds = 2 * 3600.0
    c.train.ckpt_every = 500
    c.train.eval_every = 1000
    c.train.eval_pairs = 34  # all of furniture_val
    c.train.best_metric = "rre_median"  # what users see; the validation loss tracked it poorly (step 4000)
    c.train.log_every = 50
    return c
