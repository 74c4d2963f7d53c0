"""python -m psreg_jax.train --config=configs/3dmatch.py --workdir=runs/psreg [--config.a.b=v]"""

from __future__ import annotations

import sys

from absl import app, flags
from ml_collections import config_flags

from psreg_jax.trainer import train_and_evaluate

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "experiment config file (configs/*.py)", lock_config=True)
flags.DEFINE_string("workdir", None, "where checkpoints, metrics and the resolved config go")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    del argv
    from absl import logging

    logging.set_verbosity(logging.WARNING)  # orbax logs every file operation at INFO
    try:
        train_and_evaluate(FLAGS.config, FLAGS.workdir)
    except (FileNotFoundError, ValueError, FloatingPointError) as exc:
        print(f"train: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    app.run(main)
