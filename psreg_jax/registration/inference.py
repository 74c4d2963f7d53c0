"""The jitted registration function and its validated Python entry.

    fn = registration_fn(model_config)          # pure, jitted: (variables, PairBatch) -> RegistrationOutputs
    out = fn(variables, collate_pairs(pairs))   # batch with a leading [B] axis
    out.transform                               # [B, 4, 4]

`fn` can be called inside the user's own `jit`/`vmap` (it is a plain function of pytrees).
`register_batch` validates a batch first and raises a clear ValueError on bad input;
`iterative_registration` runs the prior-guided passes of one pair (each pass's estimate the next prior).
`registration_fn_given_rows` / `_given_ref_rows` reuse a structure embedding computed once (`structure_rows_fn`).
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
from psreg_jax.model.transformer import structure_rows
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


def forward_pair(variables, pair: PairBatch, config: ModelConfig, node_corr=None, rows=None,
                 ref_rows=None) -> dict[str, Any]:
    """All model outputs (intermediate features included) for one padded pair (cloud axis [2]);
    rows / ref_rows: its structure embedding or its reference's, computed before (`structure_rows_fn`)."""
    return GeoTransformer(config).apply(variables, pair.pyramid, pair.prior, node_corr, rows=rows, ref_rows=ref_rows)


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


def rows_fit(config: ModelConfig, batch: PairBatch, pairs: int | None = None) -> bool:
    """Whether the whole structure embedding of `pairs` pairs of this batch's shape (default: all of
    its pairs, both clouds each) fits model.embedding_memory_mb."""
    b, _, n = batch.pyramid.points[-1].shape[:3]
    size = (b if pairs is None else pairs) * 2 * n * n * config.transformer_hidden_dim
    return size * jnp.dtype(config.dtype).itemsize <= config.embedding_memory_mb * 2**20


def structure_rows_fn(config: ModelConfig):
    """Jitted (variables, PairBatch [B, 2, ...]) -> every pair's structure embedding [B, 2, N, N, D]
    (`transformer.structure_rows`), for passes that reuse it (`registration_fn_given_rows`)."""
    return _structure_rows_fn(config, kernels.tracing_platforms(), "pairs")


def ref_rows_fn(config: ModelConfig):
    """Jitted (variables, PairBatch [B, 2, ...]) -> the first pair's reference cloud's structure
    embedding [N, N, D], for sources against one reference (`registration_fn_given_ref_rows`)."""
    return _structure_rows_fn(config, kernels.tracing_platforms(), "ref")


@functools.lru_cache(maxsize=None)
def _structure_rows_fn(config: ModelConfig, platforms, which: str):
    def fn(variables, batch: PairBatch):
        points, mask = batch.pyramid.points[-1], batch.pyramid.masks[-1]
        if which == "ref":
            return structure_rows(variables["params"], points[0, :1], mask[0, :1], config)[0]
        return jax.vmap(lambda p, m: structure_rows(variables["params"], p, m, config))(points, mask)

    return jax.jit(fn)


def registration_fn_given_rows(config: ModelConfig):
    """Jitted (variables, PairBatch [B, 2, ...], rows [B, 2, N, N, D]) -> RegistrationOutputs [B, ...]:
    `registration_fn` with each pair's structure embedding computed before (`structure_rows_fn`)."""
    return _given_rows_fn(config, kernels.tracing_platforms(), "pairs")


def registration_fn_given_ref_rows(config: ModelConfig):
    """Jitted (variables, PairBatch [B, 2, ...], ref_rows [N, N, D]) -> RegistrationOutputs [B, ...]:
    `registration_fn` for B sources against one reference, its structure embedding computed once
    (`ref_rows_fn`), each source's in the call."""
    return _given_rows_fn(config, kernels.tracing_platforms(), "ref")


@functools.lru_cache(maxsize=None)
def _given_rows_fn(config: ModelConfig, platforms, which: str):
    def fn(variables, batch: PairBatch, rows):
        if which == "ref":
            return jax.vmap(lambda pair: public_outputs(forward_pair(variables, pair, config, ref_rows=rows)))(batch)
        return jax.vmap(lambda pair, r: public_outputs(forward_pair(variables, pair, config, rows=r)))(batch, rows)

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

    The pyramid is padded, validated and put on the device once, and its structure embedding is
    computed once (when it fits model.embedding_memory_mb); each pass computes only the new prior
    arrays (NumPy) and swaps them into the batch. Every pass reports its transform, valid,
    prior_transform and prior_count; the last pass also carries all `RegistrationOutputs` fields.
    """
    return iterative_registration_batch(variables, config, [pair], [prior_transform], prior_config, bucket_rule,
                                        iterations, sizes)[0]


def iterative_registration_batch(variables, config, pairs, prior_transforms, prior_config, bucket_rule,
                                 iterations: int, sizes=None, batch_size: int = 0) -> list[list[dict[str, Any]]]:
    """`iterative_registration` of several PairPyramids at once, one batch per pass (sizes: shared,
    else fitted to them all; batch_size: filled up to it with repeats of the last pair, one
    compiled shape however many come); one list of passes per pair."""
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if len(pairs) != len(prior_transforms) or not pairs:
        raise ValueError(f"need one prior transform per pair, got {len(prior_transforms)} for {len(pairs)} pairs")
    if len(pairs) < batch_size:
        extra = batch_size - len(pairs)
        filled = iterative_registration_batch(variables, config, [*pairs, *[pairs[-1]] * extra],
                                              [*prior_transforms, *[prior_transforms[-1]] * extra], prior_config,
                                              bucket_rule, iterations, sizes)
        return filled[:len(pairs)]
    priors = [check_rigid_transform(t, "prior transform") for t in prior_transforms]
    arrays = [prior_arrays(pair, t, prior_config) for pair, t in zip(pairs, priors)]
    batch = collate_pairs(pairs, bucket_rule, sizes=sizes, priors=arrays).validate(config)
    num_nodes = batch.pyramid.points[-1].shape[2]
    pyramid = jax.device_put(batch.pyramid)
    fn = registration_fn(config)
    if iterations > 1 and rows_fit(config, batch):  # the embedding once, not once per pass
        fn = functools.partial(registration_fn_given_rows(config),
                               rows=structure_rows_fn(config)(variables, batch.replace(pyramid=pyramid)))
    passes: list[list[dict[str, Any]]] = [[] for _ in pairs]
    for it in range(iterations):
        if it:
            arrays = [prior_arrays(pair, t, prior_config) for pair, t in zip(pairs, priors)]
        prior = jax.device_put(stack_trees([pad_prior(a, num_nodes) for a in arrays]))
        out = fn(variables, batch.replace(pyramid=pyramid, prior=prior))
        transform, valid = np.asarray(out.transform), np.asarray(out.valid)
        last = {k: np.asarray(v) for k, v in vars(out).items()} if it == iterations - 1 else None
        for b, row_passes in enumerate(passes):
            row = {"transform": transform[b], "valid": bool(valid[b]), "prior_transform": priors[b],
                   "prior_count": arrays[b]["prior_count"]}
            if last is not None:
                row = {**{k: v[b] for k, v in last.items()}, **row}
            row_passes.append(row)
            if row["valid"]:
                priors[b] = row["transform"].astype(np.float64)
    return passes
