"""python -m psreg_jax.demo: the command lives in psreg_jax/cli/demo.py."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("psreg_jax.cli.demo", run_name="__main__", alter_sys=True)
