"""python -m psreg_jax.register: the command lives in psreg_jax/cli/register.py."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("psreg_jax.cli.register", run_name="__main__", alter_sys=True)
