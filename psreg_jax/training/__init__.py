"""Training, in parts; `psreg_jax.trainer` gathers the public names."""
