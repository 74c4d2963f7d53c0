"""The public JAX surface: a model as `(config, variables)` and the pure registration function.

    config, variables = psreg_jax.load_model("objects")          # or an export / a workdir
    batch = psreg_jax.prepare_batch(config, [(ref, src)], prior_transforms=[T_p])
    out = psreg_jax.registration_fn(config)(variables, batch)    # out.transform [B, 4, 4]

`registration_fn(config)` is a jitted function of pytrees: call it inside your own `jit`, `vmap` or
`grad`. `prepare_batch` is NumPy (neighbour search, voxel grids, prior correspondences), outside
`jit`; it pads every pair of a batch to one bucket shape, with validity masks.
"""

from __future__ import annotations

import pathlib
from typing import Sequence

import numpy as np

from psreg_jax.config import Config, translate
from psreg_jax.geometry import build_pair_pyramid, collate_pairs
from psreg_jax.io import check_points
from psreg_jax.model.config import ModelConfig
from psreg_jax.priors.encode import prior_arrays
from psreg_jax.registration import inference
from psreg_jax.registration.api import Registrar
from psreg_jax.registration.shipped import SHIPPED_MODELS


def load_model(name_or_checkpoint: str | pathlib.Path = "objects") -> tuple[Config, dict]:
    """A shipped model by name, an export file or a training workdir -> (typed Config, variables).

    A shipped model comes with the settings the package runs it under (its card's inference
    overrides). `config.model` is the architecture, `config.pyramid` the preprocessing,
    `config.bucket` the padding rule and `config.prior` how prior correspondences are encoded.
    """
    name = str(name_or_checkpoint)
    if name in SHIPPED_MODELS and not pathlib.Path(name).exists():
        reg = Registrar.load(model=name)
    else:
        reg = Registrar.load(checkpoint=name_or_checkpoint)
    return reg.config, reg.variables


def prepare_batch(config: Config, pairs: Sequence[tuple[np.ndarray, np.ndarray]],
                  prior_transforms: Sequence[np.ndarray] | None = None):
    """B (ref [N, 3], src [M, 3]) pairs -> one padded `PairBatch` with a leading [B] axis.

    prior_transforms: B [4, 4] prior transforms (src onto ref), needed by prior-guided models
    (`config.model.needs_prior`); the identity is a valid prior for a pair already roughly aligned.
    """
    config = translate(config)
    if not pairs:
        raise ValueError("prepare_batch needs at least one (ref, src) pair")
    pyramids = [build_pair_pyramid(check_points(ref, f"pair {i} ref"), check_points(src, f"pair {i} src"),
                                   config.pyramid) for i, (ref, src) in enumerate(pairs)]
    priors = None
    if config.model.needs_prior:
        if prior_transforms is None:
            raise ValueError(f"model {config.name!r} is prior-guided: give prior_transforms (one [4, 4] per pair; "
                             "the identity for pairs already roughly aligned)")
        if len(prior_transforms) != len(pairs):
            raise ValueError(f"got {len(prior_transforms)} prior transforms for {len(pairs)} pairs")
        priors = [prior_arrays(p, np.asarray(t, np.float64), config.prior) for p, t in zip(pyramids, prior_transforms)]
    return collate_pairs(pyramids, config.bucket, priors=priors)


def registration_fn(config):
    """Jitted (variables, PairBatch [B, 2, ...]) -> RegistrationOutputs [B, ...] for a typed Config
    (from `load_model`) or a `ModelConfig`."""
    model = config if isinstance(config, ModelConfig) else translate(config).model
    return inference.registration_fn(model)
