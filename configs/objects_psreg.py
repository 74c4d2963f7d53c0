"""The object model trained the paper's way: PSReg on a first model's priors.

`configs/objects.py` (the shipped object model's architecture and data) with the training priors
predicted by the first model, `configs/objects_geotransformer.py`, on every augmented training
crop (`prior.train_source = model`: the crops are drawn per epoch, so there is no fixed pair to
dump priors for), PEAL's safeguard live (a prior with fewer than 50 fine point matches is replaced
by the ground truth; its firing rate is the metric `prior_safeguard_rate`). At evaluation the
prior is the same first model's estimate, then the model's own (prior.iterations passes). It
fine-tunes the object model of `configs/objects.py` (trained on noisy ground-truth priors) with a
new optimizer: `train.init_from = "objects"` named that model when the shipped one was trained
(step 9000; this run's step 1000 replaced it); for your own, `--config.train.init_from=runs/objects`.

    python -m psreg_jax.train --config=configs/objects_psreg.py --workdir=runs/objects_psreg

trains on the shipped first model (`objects_geotransformer`, a copy of the export below); with
your own first model:

    python -m psreg_jax.train --config=configs/objects_geotransformer.py --workdir=runs/objects_geotransformer
    psreg-export --workdir=runs/objects_geotransformer --best --out=runs/objects_geotransformer.psreg
    python -m psreg_jax.train --config=configs/objects_psreg.py --workdir=runs/objects_psreg \
        --config.prior.model_checkpoint=runs/objects_geotransformer.psreg
"""

import pathlib

from psreg_jax.config import load_config_file


def get_config():
    c = load_config_file(pathlib.Path(__file__).with_name("objects.py"))
    c.name = "objects_psreg"
    c.prior.train_source = "model"
    c.prior.eval_source = "model"
    c.prior.model_checkpoint = "objects_geotransformer"  # shipped; or your own first model's export
    c.prior.iterations = 3  # the first model's estimate + 2 updates, as many passes as register's default
    c.train.init_from = "objects"
    c.optim.learning_rate = 5e-4
    c.optim.warmup_steps = 100
    c.train.num_steps = 4000
    c.train.max_seconds = 3000.0
    c.train.eval_every = 500
    return c
