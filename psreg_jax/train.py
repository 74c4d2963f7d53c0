"""python -m psreg_jax.train: the command lives in psreg_jax/cli/train.py."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("psreg_jax.cli.train", run_name="__main__", alter_sys=True)
