"""PEAL-3D on 3DMatch (= PSReg ablation (a) "w/o SMoE"): prior anchors + one-way attention."""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.name = "peal_3dmatch"
    c.model.moe = "none"
    c.prior.train_source = "file"  # the first model's priors (configs/3dmatch.py says how)
    return c
