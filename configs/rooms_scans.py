"""The scan model's second stage on rendered rooms and real scans: `configs/rooms.py` with 30 % of
every training epoch drawn from the packaged real scans' training scenes (a room lidar scan and a
tabletop, cut and point-limited as the rooms are; `data.train_mix`).

Both datasets' training priors are the first model's (rooms_geotransformer) estimates, dumped once
into one folder (the scene names differ); validation and the best checkpoint are on the rendered
validation rooms (the packaged scans have no validation split, and their test scenes choose
nothing). Started from the rooms-only second stage:

    python -m psreg_jax.priors.dump --config=configs/rooms_scans.py --checkpoint=FIRST.psreg --split train,val \\
        --out=runs/rooms_priors
    python -m psreg_jax.train --config=configs/rooms_scans.py --workdir=runs/rooms_scans \\
        --config.prior.file_root=runs/rooms_priors --config.prior.model_checkpoint=FIRST.psreg \\
        --config.train.init_from=ROOMS_PSREG.psreg
"""

import pathlib

from psreg_jax.config import load_config_file


def get_config():
    c = load_config_file(pathlib.Path(__file__).with_name("rooms.py"))
    c.name = "rooms_scans"
    c.data.train_mix = ("packaged_scans:0.3",)
    c.optim.learning_rate = 2.5e-4  # a fine-tune of a trained second stage
    c.optim.warmup_steps = 100
    c.train.max_seconds = 4800.0
    return c
