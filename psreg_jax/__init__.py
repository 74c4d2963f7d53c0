"""psreg-jax: PSReg point-cloud registration in JAX/Flax.

    import psreg_jax
    result = psreg_jax.register(source, target)   # arrays [N, 3] or file paths
    result.transform                               # [4, 4], source -> target

JAX users: `psreg_jax.inference.registration_fn(model_config)` is the pure jitted core.
"""

__version__ = "0.1.0"


def register(source, target, **kwargs):
    """Register `source` onto `target`; see `psreg_jax.api.register` for the options."""
    from psreg_jax.api import register as _register

    return _register(source, target, **kwargs)


def __getattr__(name):  # lazy: importing the package stays cheap (no jax import)
    if name in ("Registrar", "Registration"):
        from psreg_jax import api

        return getattr(api, name)
    raise AttributeError(f"module 'psreg_jax' has no attribute {name!r}")
