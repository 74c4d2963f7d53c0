"""The `psreg-*` commands of `[project.scripts]`: each is its `python -m` entry point
(`psreg-train` = `python -m psreg_jax.train`, ...), with mimalloc preloaded the same way."""

from __future__ import annotations

import importlib

from psreg_jax.cli import run_script

COMMANDS = {
    "psreg-register": "psreg_jax.cli.register",
    "psreg-train": "psreg_jax.cli.train",
    "psreg-evaluate": "psreg_jax.cli.evaluate",
    "psreg-export": "psreg_jax.cli.export",
    "psreg-fetch": "psreg_jax.cli.fetch",
    "psreg-tune-baselines": "psreg_jax.cli.tune_baselines",
    "psreg-dump-priors": "psreg_jax.cli.dump_priors",
    "psreg-fit-buckets": "psreg_jax.cli.fit_buckets",
    "psreg-demo": "psreg_jax.cli.demo",
}


def _command(module: str):
    # the module is imported after the allocator's re-execution, so JAX starts under mimalloc
    return lambda: run_script(lambda: importlib.import_module(module).main())


register = _command(COMMANDS["psreg-register"])
train = _command(COMMANDS["psreg-train"])
evaluate = _command(COMMANDS["psreg-evaluate"])
export = _command(COMMANDS["psreg-export"])
fetch = _command(COMMANDS["psreg-fetch"])
tune_baselines = _command(COMMANDS["psreg-tune-baselines"])
dump_priors = _command(COMMANDS["psreg-dump-priors"])
fit_buckets = _command(COMMANDS["psreg-fit-buckets"])
demo = _command(COMMANDS["psreg-demo"])
