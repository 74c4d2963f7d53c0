"""PSReg with prior overlap threshold tau_o = 0.3 (the paper's ablation; 0 is the default)."""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.name = "psreg_tau03"
    c.prior.tau_o = 0.3
    c.prior.train_source = "file"  # the first model's priors (configs/3dmatch.py says how)
    return c
