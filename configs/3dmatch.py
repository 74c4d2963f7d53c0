"""PSReg on 3DMatch (full model; = ablation (d), PSMoE with ordered coding)."""

from psreg_jax.config import psreg_config


def get_config():
    return psreg_config()
