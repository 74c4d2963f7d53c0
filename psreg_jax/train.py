"""python -m psreg_jax.train --config=configs/3dmatch.py --workdir=runs/psreg [--config.a.b=v]

Trains (resuming from the workdir's latest checkpoint) and, with train.eval_every, validates and
keeps the best checkpoint in WORKDIR/best. Errors print one line and exit 2 (--debug: traceback).
"""

from __future__ import annotations

import sys

from psreg_jax.cli import ArgumentParser, add_config_flags, load_config, parse_args, run_main


def main(argv=None) -> int:
    parser = ArgumentParser(prog="python -m psreg_jax.train", description=__doc__)
    add_config_flags(parser)
    parser.add_argument("--workdir", required=True, help="where checkpoints, metrics and the resolved config go")
    args, overrides = parse_args(parser, argv)

    def run() -> int:
        from absl import logging

        from psreg_jax.compile_cache import enable_compile_cache
        from psreg_jax.trainer import train_and_evaluate

        logging.set_verbosity(logging.WARNING)  # orbax logs every file operation at INFO
        _, cfg = load_config(args.config, overrides)
        enable_compile_cache(cfg.compile_cache)
        train_and_evaluate(cfg, args.workdir)
        return 0

    return run_main("train", run, args.debug)


if __name__ == "__main__":
    sys.exit(main())
