"""The first model of the object model's two-stage training (the paper's protocol): GeoTransformer.

The shipped object model's architecture without priors (dense FFNs instead of the PSMoE, no
prior embedding, no one-way attention), on the same real CAD shapes and crops as
`configs/objects.py`. It starts from the shipped object model's weights where they are the same
parameter (`train.init_from_partial`: the backbone and the attention, 85 % of the parameters; the
FFNs start fresh), so a short fine-tune gives a usable first model on this CPU; the shipped
`objects_geotransformer` started from the object model trained on noisy ground-truth priors
(step 9000, before the two-stage one replaced it). Its estimates are the priors that
`configs/objects_psreg.py` trains on and the object model's prior at inference. Resumable (rerun
the same command).

    python -m psreg_jax.train --config=configs/objects_geotransformer.py --workdir=runs/objects_geotransformer
    psreg-export --workdir=runs/objects_geotransformer --best --out=runs/objects_geotransformer.psreg
"""

import pathlib

from psreg_jax.config import load_config_file


def get_config():
    c = load_config_file(pathlib.Path(__file__).with_name("objects.py"))
    c.name = "objects_geotransformer"
    c.model.moe = "none"
    c.model.one_way_attention = False
    c.prior.train_source = "none"
    c.prior.eval_source = "none"
    c.prior.model_checkpoint = ""
    c.prior.iterations = 1
    c.train.init_from = "objects"
    c.train.init_from_partial = True
    c.optim.learning_rate = 5e-4
    c.optim.warmup_steps = 100
    c.train.num_steps = 4000
    c.train.max_seconds = 2100.0
    c.train.eval_every = 500
    return c
