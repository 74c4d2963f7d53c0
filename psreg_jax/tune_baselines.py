"""python -m psreg_jax.tune_baselines: the command lives in psreg_jax/cli/tune_baselines.py."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("psreg_jax.cli.tune_baselines", run_name="__main__", alter_sys=True)
