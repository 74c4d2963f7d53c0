"""Log-domain Sinkhorn with a learnable dustbin (SuperGlue / GeoTransformer style), in float32.

scores [P, M, N] with row/col masks -> log-assignment [P, M+1, N+1] (dustbin row and column last).
`remat` (default) recomputes iterations in the backward pass instead of storing them.
Invalid rows/cols are filled with -1e12; marginals are 1/(m+n) per valid slot, n/(m+n) and
m/(m+n) for the dustbins (m, n the valid counts of each patch).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

INF = 1e12


def log_optimal_transport(scores, row_masks, col_masks, alpha, num_iterations: int = 100, remat: bool = True):
    p, m, n = scores.shape
    scores = scores.astype(jnp.float32)
    alpha = jnp.asarray(alpha, jnp.float32)
    pad_row = jnp.concatenate([~row_masks, jnp.zeros((p, 1), bool)], axis=1)  # True = invalid
    pad_col = jnp.concatenate([~col_masks, jnp.zeros((p, 1), bool)], axis=1)
    z = jnp.concatenate([scores, jnp.broadcast_to(alpha, (p, m, 1))], axis=2)
    z = jnp.concatenate([z, jnp.broadcast_to(alpha, (p, 1, n + 1))], axis=1)
    z = jnp.where(pad_row[:, :, None] | pad_col[:, None, :], -INF, z)

    n_row = jnp.sum(row_masks, axis=1).astype(jnp.float32)
    n_col = jnp.sum(col_masks, axis=1).astype(jnp.float32)
    # max(., 1) only matters for patches with no valid slot (their outputs are masked anyway)
    norm = -jnp.log(jnp.maximum(n_row + n_col, 1.0))
    log_mu = jnp.concatenate(
        [jnp.broadcast_to(norm[:, None], (p, m)), (jnp.log(jnp.maximum(n_col, 1.0)) + norm)[:, None]], axis=1
    )
    log_nu = jnp.concatenate(
        [jnp.broadcast_to(norm[:, None], (p, n)), (jnp.log(jnp.maximum(n_row, 1.0)) + norm)[:, None]], axis=1
    )
    log_mu = jnp.where(pad_row, -INF, log_mu)
    log_nu = jnp.where(pad_col, -INF, log_nu)

    def body(_, uv):
        u, v = uv
        u = log_mu - jax.nn.logsumexp(z + v[:, None, :], axis=2)
        v = log_nu - jax.nn.logsumexp(z + u[:, :, None], axis=1)
        return u, v

    if remat:  # the backward recomputes each iteration: reverse mode keeps (u, v) per iteration, not
        body = jax.checkpoint(body)  # the [iterations, P, M+1, N+1] softmax residuals; same gradients

    u, v = jax.lax.fori_loop(0, num_iterations, body, (jnp.zeros_like(log_mu), jnp.zeros_like(log_nu)))
    return z + u[:, :, None] + v[:, None, :] - norm[:, None, None]
