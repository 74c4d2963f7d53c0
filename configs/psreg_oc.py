"""PSReg ablation (d): PSMoE with ordered coding (the full model)."""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.name = "psreg_oc"
    c.prior.train_source = "file"  # the first model's priors (configs/3dmatch.py says how)
    return c
