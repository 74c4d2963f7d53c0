"""Prior correspondence encoding (PCE) of PSReg.

The c valid prior superpoint correspondences (ref i_m, src j_m, overlap o_m), m = 1..c, get codes:
  ordered coding: z_m = m (in the order of the prior list: row-major over (ref node, src node)),
                  unmatched superpoints z = 0;
  binary coding:  matched z = 0, unmatched z = 1 (the paper's ablation row c).
F(z) = MLP(sinusoid(z)). A superpoint with prior entries X takes sum_{m in X} softmax(o_X)_m F(z_m)
(one entry: its embedding); one without takes F(z_unmatched). The two superpoints of a prior pair
therefore share an embedding. Shapes: Cp padded prior slots, N superpoints per cloud.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from psreg_jax.model.embedding import sinusoidal
from psreg_jax.model.layers import Linear


def segment_softmax_sum(values, logits, segments, valid, num_segments: int):
    """Per segment: sum_m softmax(logits over the segment's valid m) values_m -> ([S, D], has_any [S])."""
    neg = jnp.where(valid, logits, -jnp.inf)
    seg = jnp.where(valid, segments, num_segments)  # invalid entries go to a dropped segment
    seg_max = jax.ops.segment_max(neg, seg, num_segments=num_segments + 1)[:num_segments]
    w = jnp.where(valid, jnp.exp(neg - jnp.where(valid, seg_max[jnp.minimum(seg, num_segments - 1)], 0.0)), 0.0)
    denom = jax.ops.segment_sum(w, seg, num_segments=num_segments + 1)[:num_segments]
    summed = jax.ops.segment_sum(values * w[:, None], seg, num_segments=num_segments + 1)[:num_segments]
    has_any = denom > 0
    return summed / jnp.where(has_any, denom, 1.0)[:, None], has_any


def prior_codes(prior_mask, coding: str):
    """Codes of the prior slots [Cp] and the code of unmatched superpoints."""
    if coding == "ordered":
        return jnp.cumsum(prior_mask.astype(jnp.int32)) * prior_mask, 0
    if coding == "binary":
        return jnp.zeros(prior_mask.shape, jnp.int32), 1
    raise ValueError(f"coding must be 'ordered' or 'binary', got {coding!r}")


class PriorCorrespondenceEncoding(nn.Module):
    d_model: int
    coding: str = "ordered"

    @nn.compact
    def __call__(self, prior_ref_idx, prior_src_idx, prior_overlaps, prior_mask, num_nodes: int):
        """prior_* [Cp] -> embeddings [2, N, D] (ref, src)."""
        codes, unmatched = prior_codes(prior_mask, self.coding)
        mlp_in = lambda z: sinusoidal(z.astype(jnp.float32), self.d_model)
        l1, l2 = Linear(self.d_model, name="fc1"), Linear(self.d_model, name="fc2")
        mlp = lambda z: l2(jax.nn.relu(l1(mlp_in(z))))
        entry = mlp(codes)  # [Cp, D]
        empty = mlp(jnp.array([unmatched]))[0]
        out = []
        for idx in (prior_ref_idx, prior_src_idx):
            summed, has_any = segment_softmax_sum(entry, prior_overlaps, idx, prior_mask, num_nodes)
            out.append(jnp.where(has_any[:, None], summed, empty))
        return jnp.stack(out)
