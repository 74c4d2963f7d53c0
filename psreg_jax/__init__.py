"""psreg-jax: PSReg point-cloud registration in JAX/Flax.

    import psreg_jax
    result = psreg_jax.register(source, target)   # arrays [N, 3] or file paths
    result.transform                               # [4, 4], source -> target

JAX users: the model as (config, variables) and the pure jitted core:

    config, variables = psreg_jax.load_model("objects")
    batch = psreg_jax.prepare_batch(config, [(ref, src)], prior_transforms=[T_p])
    out = psreg_jax.registration_fn(config)(variables, batch)   # inside your jit / vmap / grad
"""

__version__ = "0.1.0"


def register(source, target, **kwargs):
    """Register `source` onto `target`; see `psreg_jax.registration.api.register` for the options."""
    from psreg_jax.registration.api import register as _register

    return _register(source, target, **kwargs)


def __getattr__(name):  # lazy: importing the package stays cheap (no jax import)
    if name in ("Registrar", "Registration"):
        from psreg_jax.registration import api

        return getattr(api, name)
    if name in ("load_model", "prepare_batch", "registration_fn"):
        from psreg_jax.registration import functional

        return getattr(functional, name)
    raise AttributeError(f"module 'psreg_jax' has no attribute {name!r}")
