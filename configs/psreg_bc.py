"""PSReg ablation (c): PSMoE with binary coding (matched 0 / unmatched 1)."""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.name = "psreg_bc"
    c.model.coding = "binary"
    return c
