"""PSReg ablation (c): PSMoE with binary coding (matched 0 / unmatched 1)."""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.name = "psreg_bc"
    c.model.coding = "binary"
    c.prior.train_source = "file"  # the first model's priors (configs/3dmatch.py says how)
    return c
