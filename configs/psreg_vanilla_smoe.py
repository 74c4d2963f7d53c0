"""PSReg ablation (b): vanilla Switch MoE (the router sees the tokens only, no prior embedding)."""

from psreg_jax.config import psreg_config


def get_config():
    c = psreg_config()
    c.name = "psreg_vanilla_smoe"
    c.model.moe = "vanilla"
    c.prior.train_source = "file"  # the first model's priors (configs/3dmatch.py says how)
    return c
