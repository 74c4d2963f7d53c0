"""python -m psreg_jax.evaluate: the command lives in psreg_jax/cli/evaluate.py."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("psreg_jax.cli.evaluate", run_name="__main__", alter_sys=True)
