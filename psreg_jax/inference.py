"""The jitted registration function and its validated Python entry.

    fn = registration_fn(config)              # pure, jitted: (variables, batch) -> outputs
    out = fn(variables, collate_pairs(pairs))  # batch with a leading [B] axis

`fn` can be called inside the user's own `jit`/`vmap` (it is a plain function of arrays).
`register_batch` validates a batch first and raises a clear ValueError on bad input.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from psreg_jax.model.geotransformer import GeoTransformer, ModelConfig

OUTPUT_KEYS = (
    "transform", "valid", "corr_overflow",
    "ref_corr_points", "src_corr_points", "corr_scores", "corr_valid",
    "ref_node_corr_indices", "src_node_corr_indices", "node_corr_scores", "node_corr_valid",
)


def _select(out: dict[str, Any]) -> dict[str, Any]:
    """Public outputs of one pair; correspondences reordered valid-first (reference order kept)."""
    order = jnp.argsort(~out["corr_valid"], stable=True)
    res = {k: out[k] for k in OUTPUT_KEYS}
    for k in ("ref_corr_points", "src_corr_points", "corr_scores", "corr_valid"):
        res[k] = out[k][order]
    res["num_correspondences"] = jnp.sum(out["corr_valid"])
    return res


def forward_pair(variables, pair, config: ModelConfig, node_corr=None) -> dict[str, Any]:
    """All model outputs (intermediate features included) for one padded pair (cloud axis [2])."""
    return GeoTransformer(config).apply(variables, pair, node_corr)


@functools.lru_cache(maxsize=None)
def registration_fn(config: ModelConfig):
    """Jitted (variables, batch [B, 2, ...]) -> outputs [B, ...]: transform [B, 4, 4], valid [B],
    correspondences [B, C, 3] / scores [B, C] / corr_valid [B, C] (valid first), node
    correspondences [B, P]. Compiled once per bucket shape."""

    def fn(variables, batch):
        return jax.vmap(lambda pair: _select(forward_pair(variables, pair, config)))(batch)

    return jax.jit(fn)


def init_variables(config: ModelConfig, batch, seed: int = 0):
    """Random variables for `config`, shaped from one pair of `batch` (leading [B] axis)."""
    pair = jax.tree.map(lambda x: np.asarray(x)[0], batch)
    # Only params/constants are kept, so XLA drops the forward pass that init traces. The
    # RngBitGenerator-based key compiles ~2x faster than threefry for the ~150 initialisers.
    init = jax.jit(lambda key, p: GeoTransformer(config).init(key, p, mutable=["params", "constants"]))
    return init(jax.random.key(seed, impl="unsafe_rbg"), pair)


def validate_batch(batch: dict[str, Any], config: ModelConfig) -> None:
    """Raise ValueError naming the problem if `batch` cannot be a padded [B, 2, ...] pair batch."""
    required = ("points", "masks", "neighbors", "subsampling", "upsampling",
                "node_masks", "node_knn_indices", "node_knn_masks")
    missing = [k for k in required if k not in batch]
    if missing:
        raise ValueError(f"batch is missing {missing}; build it with psreg_jax.geometry.collate_pairs")
    s = config.num_stages
    for key, n in (("points", s), ("masks", s), ("neighbors", s), ("subsampling", s - 1), ("upsampling", s - 1)):
        if len(batch[key]) != n:
            raise ValueError(f"batch['{key}'] has {len(batch[key])} stages, the model has {s}")
    pts0 = np.asarray(batch["points"][0])
    if pts0.ndim != 4 or pts0.shape[1] != 2 or pts0.shape[3] != 3:
        raise ValueError(f"batch['points'][0] must be [B, 2, N, 3], got {pts0.shape}")
    b = pts0.shape[0]
    for st in range(s):
        p, m = np.asarray(batch["points"][st]), np.asarray(batch["masks"][st])
        if p.shape[:2] != (b, 2) or p.ndim != 4 or p.shape[-1] != 3:
            raise ValueError(f"batch['points'][{st}] must be [{b}, 2, N, 3], got {p.shape}")
        if not np.issubdtype(p.dtype, np.floating):
            raise ValueError(f"batch['points'][{st}] must be floating, got {p.dtype}")
        if m.shape != p.shape[:3] or m.dtype != bool:
            raise ValueError(f"batch['masks'][{st}] must be bool {p.shape[:3]}, got {m.dtype} {m.shape}")
        if not np.all(np.isfinite(p[m])):
            raise ValueError(f"batch['points'][{st}] has non-finite coordinates on valid points")
        nb = np.asarray(batch["neighbors"][st])
        if nb.shape[:3] != p.shape[:3] or not np.issubdtype(nb.dtype, np.integer):
            raise ValueError(f"batch['neighbors'][{st}] must be integer [{b}, 2, {p.shape[2]}, k], got {nb.dtype} {nb.shape}")
        if nb.min() < 0 or nb.max() > p.shape[2]:
            raise ValueError(f"batch['neighbors'][{st}] indexes outside [0, {p.shape[2]}] (shadow = {p.shape[2]})")
    if config.moe == "prior":
        need = [k for k in ("prior_ref_idx", "prior_src_idx", "prior_overlaps", "prior_mask") if k not in batch]
        if need:
            raise ValueError(f"moe = 'prior' needs prior correspondences; batch lacks {need} "
                             "(pass priors= to collate_pairs)")
    if config.one_way_attention and "anchor_masks" not in batch:
        raise ValueError("one_way_attention needs anchor_masks (pass priors= to collate_pairs)")
    k = np.asarray(batch["node_knn_indices"]).shape[-1]
    if k != config.num_points_in_patch:
        raise ValueError(f"patches have {k} points, the model expects {config.num_points_in_patch}")
    if not np.asarray(batch["masks"][0]).any(axis=(1, 2)).all():
        raise ValueError("a pair of the batch has no valid points")


def register_batch(variables, batch, config: ModelConfig) -> dict[str, np.ndarray]:
    """Validate, then run the jitted registration on a [B, 2, ...] batch; NumPy outputs."""
    validate_batch(batch, config)
    out = registration_fn(config)(variables, batch)
    return jax.tree.map(np.asarray, out)
