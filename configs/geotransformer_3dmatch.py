"""GeoTransformer on 3DMatch: the prior model of PEAL/PSReg (no MoE, no prior)."""

from psreg_jax.config import base_config


def get_config():
    return base_config()
