"""The jitted registration function and its validated Python entry.

    fn = registration_fn(model_config)          # pure, jitted: (variables, PairBatch) -> RegistrationOutputs
    out = fn(variables, collate_pairs(pairs))   # batch with a leading [B] axis
    out.transform                               # [B, 4, 4]

`fn` can be called inside the user's own `jit`/`vmap` (it is a plain function of pytrees).
`register_batch` validates a batch first and raises a clear ValueError on bad input;
`iterative_registration` runs the prior-guided passes of one pair (each pass's estimate the next prior).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from psreg_jax import kernels
from psreg_jax.batch import PairBatch
from psreg_jax.geometry import collate_pairs
from psreg_jax.geometry.correspondences import check_rigid_transform
from psreg_jax.geometry.pyramid import pad_prior, stack_trees
from psreg_jax.model.config import ModelConfig
from psreg_jax.model.geotransformer import GeoTransformer
from psreg_jax.priors.encode import prior_arrays


@flax.struct.dataclass
class RegistrationOutputs:
    """Public outputs (one pair; a batch adds a leading [B]). C = P * K * topk correspondence slots,
    valid ones first (reference order kept among them); P node correspondence slots."""

    transform: Any  # [4, 4] float32, maps src onto ref
    valid: Any  # [] bool: LGR found enough correspondences
    corr_overflow: Any  # [] bool: more correspondences than model.max_correspondences
    ref_corr_points: Any  # [C, 3]
    src_corr_points: Any  # [C, 3]
    corr_scores: Any  # [C]
    corr_valid: Any  # [C] bool
    num_correspondences: Any  # [] int
    ref_node_corr_indices: Any  # [P]
    src_node_corr_indices: Any  # [P]
    node_corr_scores: Any  # [P]
    node_corr_valid: Any  # [P] bool


def public_outputs(out: dict[str, Any]) -> RegistrationOutputs:
    """The public outputs of one pair's model outputs; correspondences reordered valid-first."""
    order = jnp.argsort(~out["corr_valid"], stable=True)
    corr = {k: out[k][order] for k in ("ref_corr_points", "src_corr_points", "corr_scores", "corr_valid")}
    node = {k: out[k] for k in ("ref_node_corr_indices", "src_node_corr_indices", "node_corr_scores",
                                "node_corr_valid")}
    return RegistrationOutputs(transform=out["transform"], valid=out["valid"], corr_overflow=out["corr_overflow"],
                               num_correspondences=jnp.sum(out["corr_valid"]), **corr, **node)


def forward_pair(variables, pair: PairBatch, config: ModelConfig, node_corr=None) -> dict[str, Any]:
    """All model outputs (intermediate features included) for one padded pair (cloud axis [2])."""
    return GeoTransformer(config).apply(variables, pair.pyramid, pair.prior, node_corr)


def registration_fn(config: ModelConfig):
    """Jitted (variables, PairBatch [B, 2, ...]) -> RegistrationOutputs [B, ...]. Compiled once per
    bucket shape. Inside `kernels.target_platforms(...)` (exporting for another platform) it is
    another function, traced without the CPU kernels."""
    return _registration_fn(config, kernels.tracing_platforms())


@functools.lru_cache(maxsize=None)
def _registration_fn(config: ModelConfig, platforms):
    def fn(variables, batch: PairBatch):
        return jax.vmap(lambda pair: public_outputs(forward_pair(variables, pair, config)))(batch)

    return jax.jit(fn)


def init_variables(config: ModelConfig, batch: PairBatch, seed: int = 0):
    """Random variables for `config`, shaped from the first pair of `batch` (leading [B] axis)."""
    pair = batch.pair(0)
    # Only params/constants are kept, so XLA drops the forward pass that init traces. The
    # RngBitGenerator-based key compiles ~2x faster than threefry for the ~150 initialisers.
    init = jax.jit(lambda key, p: GeoTransformer(config).init(key, p.pyramid, p.prior,
                                                              mutable=["params", "constants"]))
    return init(jax.random.key(seed, impl="unsafe_rbg"), pair)


def validate_batch(batch: PairBatch, config: ModelConfig) -> None:
    """Raise ValueError naming the problem if `batch` cannot be a padded [B, 2, ...] pair batch."""
    if not isinstance(batch, PairBatch):
        raise ValueError(f"expected a PairBatch, got {type(batch).__name__}; build it with "
                         "psreg_jax.geometry.collate_pairs")
    batch.validate(config)


def register_batch(variables, batch: PairBatch, config: ModelConfig) -> RegistrationOutputs:
    """Validate, then run the jitted registration on a [B, 2, ...] batch; NumPy outputs."""
    validate_batch(batch, config)
    return jax.tree.map(np.asarray, registration_fn(config)(variables, batch))


def iterative_registration(variables, config, pair, prior_transform, prior_config, bucket_rule,
                           iterations: int, sizes=None) -> list[dict[str, Any]]:
    """`iterations` passes of a prior-guided model on one PairPyramid, each using the previous
    estimate as the prior (PEAL/PSReg: the first prior, then 6 updates). A pass that returns an
    invalid estimate keeps the previous prior.

    The pyramid is padded, validated and put on the device once; each pass computes only the new
    prior arrays (NumPy) and swaps them into the batch. Every pass reports its transform, valid,
    prior_transform and prior_count; the last pass also carries all `RegistrationOutputs` fields.
    """
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    prior = check_rigid_transform(prior_transform, "prior transform")
    arrays = prior_arrays(pair, prior, prior_config)
    batch = collate_pairs([pair], bucket_rule, sizes=sizes, priors=[arrays]).validate(config)
    num_nodes = batch.pyramid.points[-1].shape[2]
    pyramid = jax.device_put(batch.pyramid)
    fn = registration_fn(config)
    passes = []
    for it in range(iterations):
        if it:
            arrays = prior_arrays(pair, prior, prior_config)
        on_device = batch.replace(pyramid=pyramid, prior=jax.device_put(stack_trees([pad_prior(arrays, num_nodes)])))
        out = fn(variables, on_device)
        row = {"transform": np.asarray(out.transform[0]), "valid": bool(out.valid[0]), "prior_transform": prior,
               "prior_count": arrays["prior_count"]}
        if it == iterations - 1:
            row = {**{k: np.asarray(v[0]) for k, v in vars(out).items()}, **row}
        passes.append(row)
        if row["valid"]:
            prior = row["transform"].astype(np.float64)
    return passes
