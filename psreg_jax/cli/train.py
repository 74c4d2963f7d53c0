"""python -m psreg_jax.train --config=configs/3dmatch.py --workdir=runs/psreg [--config.a.b=v]

Trains (resuming from the workdir's latest checkpoint) and, with train.eval_every, validates and
keeps the best checkpoint in WORKDIR/best. Errors print one line and exit 2 (--debug: traceback).

Several hosts: run the same command on every host with --coordinator_address HOST:PORT (process
0's address) --num_processes N --process_id I and one shared --workdir; under SLURM / Open MPI
the three flags can be left out (jax.distributed.initialize reads the launcher's variables).
data.batch_size is the global batch; mesh.expert_parallel=k shards each MoE's experts over k devices.
"""

from __future__ import annotations

import os
import sys

from psreg_jax.cli import ArgumentParser, add_config_flags, load_config, parse_args, run_main


def main(argv=None) -> int:
    from psreg_jax.runtime.compile_cache import default_xla_flags

    default_xla_flags()  # before JAX starts its backend
    parser = ArgumentParser(prog="python -m psreg_jax.train", description=__doc__)
    add_config_flags(parser)
    parser.add_argument("--workdir", required=True, help="where checkpoints, metrics and the resolved config go")
    group = parser.add_argument_group("several processes (jax.distributed)")
    group.add_argument("--coordinator_address", help="HOST:PORT of process 0 (every process passes the same)")
    group.add_argument("--num_processes", type=int, help="how many processes train together")
    group.add_argument("--process_id", type=int, help="this process, 0 .. num_processes - 1")
    group.add_argument("--distributed_timeout", type=int, default=300,
                       help="seconds to wait for every process to join (default 300)")
    group.add_argument("--distributed_heartbeat", type=int, default=100,
                       help="seconds without a heartbeat before a lost process stops the others (default 100)")
    args, overrides = parse_args(parser, argv)

    def run() -> int:
        from absl import logging

        from psreg_jax.runtime.compile_cache import enable_compile_cache
        from psreg_jax.runtime.distributed import initialize

        logging.set_verbosity(logging.WARNING)  # orbax logs every file operation at INFO
        _, cfg = load_config(args.config, overrides)  # bad config: fail before joining anyone
        def gave_up(message: str) -> None:  # called from the watchdog thread, just before exit 2
            print(f"train: error: {message}", file=sys.stderr, flush=True)
            os._exit(2)

        initialize(args.coordinator_address, args.num_processes, args.process_id, args.distributed_timeout,
                   args.distributed_heartbeat, on_timeout=gave_up)
        from psreg_jax.training import train_and_evaluate

        enable_compile_cache(cfg.compile_cache)
        train_and_evaluate(cfg, args.workdir)
        return 0

    return run_main("train", run, args.debug)


if __name__ == "__main__":
    from psreg_jax.cli import run_script

    run_script(main)
