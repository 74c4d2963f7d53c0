"""python -m psreg_jax.export: the command lives in psreg_jax/cli/export.py."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("psreg_jax.cli.export", run_name="__main__", alter_sys=True)
