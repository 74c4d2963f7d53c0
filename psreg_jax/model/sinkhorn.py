"""Log-domain Sinkhorn with a learnable dustbin (SuperGlue / GeoTransformer style), in float32.

scores [P, M, N] with row/col masks -> log-assignment [P, M+1, N+1] (dustbin row and column last).
Invalid rows/cols are filled with -1e12; marginals are 1/(m+n) per valid slot, n/(m+n) and
m/(m+n) for the dustbins (m, n the valid counts of each patch).

`backward` picks how reverse mode goes through the iterations (same gradients, float32 noise):
"custom" (default) a hand-written VJP that keeps only the per-iteration log-normalisers
([T, P, M+1] and [T, P, N+1]) and walks them back, two exps per element per iteration;
"remat" recomputes each iteration under jax.checkpoint and differentiates it; "autodiff" stores
every iteration's softmax residuals ([T, P, M+1, N+1]).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

INF = 1e12
BACKWARDS = ("custom", "remat", "autodiff")


def _marginals(row_masks, col_masks):
    """Log marginals [P, M+1], [P, N+1] (-INF on invalid slots) and the log-normaliser [P]."""
    p, m = row_masks.shape
    n = col_masks.shape[1]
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
    pad_row = jnp.concatenate([~row_masks, jnp.zeros((p, 1), bool)], axis=1)  # True = invalid
    pad_col = jnp.concatenate([~col_masks, jnp.zeros((p, 1), bool)], axis=1)
    return jnp.where(pad_row, -INF, log_mu), jnp.where(pad_col, -INF, log_nu), norm, pad_row, pad_col


def _row_lse(z, v):
    return jax.nn.logsumexp(z + v[:, None, :], axis=2)  # [P, M+1]


def _col_lse(z, u):
    return jax.nn.logsumexp(z + u[:, :, None], axis=1)  # [P, N+1]


def _iterate(z, log_mu, log_nu, num_iterations, remat):
    def body(_, uv):
        u, v = uv
        u = log_mu - _row_lse(z, v)
        v = log_nu - _col_lse(z, u)
        return u, v

    if remat:  # the backward recomputes each iteration: reverse mode keeps (u, v) per iteration, not
        body = jax.checkpoint(body)  # the [iterations, P, M+1, N+1] softmax residuals; same gradients
    return jax.lax.fori_loop(0, num_iterations, body, (jnp.zeros_like(log_mu), jnp.zeros_like(log_nu)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _scaled(z, log_mu, log_nu, num_iterations):
    """Final dual potentials (u, v) of `num_iterations` Sinkhorn iterations on z [P, M+1, N+1]."""
    return _iterate(z, log_mu, log_nu, num_iterations, remat=False)


def _scaled_fwd(z, log_mu, log_nu, num_iterations):
    def body(v, _):
        lse_row = _row_lse(z, v)
        u = log_mu - lse_row
        lse_col = _col_lse(z, u)
        return log_nu - lse_col, (lse_row, lse_col)

    v, (lse_rows, lse_cols) = jax.lax.scan(body, jnp.zeros_like(log_nu), None, length=num_iterations)
    u = log_mu - lse_rows[-1]
    return (u, v), (z, log_mu, log_nu, lse_rows, lse_cols)


def _scaled_bwd(num_iterations, residuals, cotangents):
    # u_t = log_mu - LSE_j(z + v_{t-1}),  v_t = log_nu - LSE_i(z + u_t),  v_0 = 0. Walking t back:
    # d LSE / d x = exp(x - LSE) (the softmax the forward normalised by), so each iteration costs two
    # exps per element, against a forward recompute plus its autodiff for "remat".
    z, log_mu, log_nu, lse_rows, lse_cols = residuals
    u_bar, v_bar = cotangents
    v_prev = jnp.concatenate([jnp.zeros_like(log_nu)[None], log_nu - lse_cols[:-1]], axis=0)  # v_{t-1}

    def body(carry, xs):
        z_bar, u_bar, v_bar = carry
        lse_row, lse_col, v_before = xs
        u = log_mu - lse_row
        col_soft = jnp.exp(z + u[:, :, None] - lse_col[:, None, :])  # d v_t / d (z + u_t), negated
        # the barriers materialise x_bar / y_bar once; without them XLA re-fuses the exps into the
        # z_bar update and computes them twice (measured 331 vs 281 ms at P=128, 65 x 65, fwd + bwd)
        x_bar = jax.lax.optimization_barrier(-v_bar[:, None, :] * col_soft)
        u_bar = u_bar + jnp.sum(x_bar, axis=2)
        row_soft = jnp.exp(z + v_before[:, None, :] - lse_row[:, :, None])
        y_bar = jax.lax.optimization_barrier(-u_bar[:, :, None] * row_soft)
        return (z_bar + x_bar + y_bar, jnp.zeros_like(u_bar), jnp.sum(y_bar, axis=1)), None

    (z_bar, _, _), _ = jax.lax.scan(body, (jnp.zeros_like(z), u_bar, v_bar), (lse_rows, lse_cols, v_prev),
                                    reverse=True)
    return z_bar, jnp.zeros_like(log_mu), jnp.zeros_like(log_nu)


_scaled.defvjp(_scaled_fwd, _scaled_bwd)


def log_optimal_transport(scores, row_masks, col_masks, alpha, num_iterations: int = 100,
                          backward: str = "custom"):
    if backward not in BACKWARDS:
        raise ValueError(f"log_optimal_transport: backward = {backward!r}, expected one of {BACKWARDS}")
    p, m, n = scores.shape
    scores = scores.astype(jnp.float32)
    alpha = jnp.asarray(alpha, jnp.float32)
    log_mu, log_nu, norm, pad_row, pad_col = _marginals(row_masks, col_masks)
    z = jnp.concatenate([scores, jnp.broadcast_to(alpha, (p, m, 1))], axis=2)
    z = jnp.concatenate([z, jnp.broadcast_to(alpha, (p, 1, n + 1))], axis=1)
    z = jnp.where(pad_row[:, :, None] | pad_col[:, None, :], -INF, z)
    if backward == "custom":
        u, v = _scaled(z, log_mu, log_nu, num_iterations)
    else:
        u, v = _iterate(z, log_mu, log_nu, num_iterations, remat=backward == "remat")
    return z + u[:, :, None] + v[:, None, :] - norm[:, None, None]
