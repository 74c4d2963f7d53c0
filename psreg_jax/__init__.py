"""psreg-jax: PSReg point-cloud registration in JAX/Flax."""

__version__ = "0.1.0"
