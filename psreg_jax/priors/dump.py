"""python -m psreg_jax.priors.dump: the first stage of the PEAL / PSReg protocol (a first model's
estimate of every pair, written as prior files). The command lives in psreg_jax/cli/dump_priors.py;
the file format in psreg_jax/priors/files.py."""

if __name__ == "__main__":
    import runpy

    runpy.run_module("psreg_jax.cli.dump_priors", run_name="__main__", alter_sys=True)
