"""Sinkhorn with a learnable dustbin (SuperGlue / GeoTransformer style), in float32.

scores [P, M, N] with row/col masks -> log-assignment [P, M+1, N+1] (dustbin row and column last).
Invalid rows/cols are filled with -1e12; marginals are 1/(m+n) per valid slot, n/(m+n) and
m/(m+n) for the dustbins (m, n the valid counts of each patch).

`domain` picks how the iterations are computed; both run the same iterations of the same dual
potentials (u, v) and return z + u + v - norm, so they agree within float32 rounding:
"scaling" (default) iterates Sinkhorn's matrix-scaling form a = mu / (K b), b = nu / (K^T a) on
K = exp(z + u0 + v0), absorbing the potentials into K every `ABSORB_EVERY` iterations (log-
stabilised scaling, Schmitzer 2016): two batched mat-vecs per iteration instead of two
log-sum-exps over every element. K starts row-stabilised and is the transport plan itself after
the first absorption (entries <= 1); every valid row and column meets the dustbin's constant
entry, so no sum underflows. Against a float64 log-domain run it is as accurate as the float32
log domain, or more (tests/model/test_maths.py). Its hand-written VJP walks each block back with
mat-vecs and adds the block's rank-2S outer products to the score gradient in one contraction.
"log" computes each iteration with log-sum-exps; `backward` then picks how reverse mode goes
through them: "custom" a hand-written VJP that keeps only the per-iteration log-normalisers
([T, P, M+1] and [T, P, N+1]) and walks them back, two exps per element per iteration;
"remat" recomputes each iteration under jax.checkpoint and differentiates it; "autodiff" stores
every iteration's softmax residuals ([T, P, M+1, N+1]). In the scaling domain "custom" is its
VJP and "autodiff" / "remat" differentiate its iterations directly.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

INF = 1e12
BACKWARDS = ("custom", "remat", "autodiff")
DOMAINS = ("scaling", "log")
ABSORB_EVERY = 20  # iterations between absorptions of the potentials into K (scaling domain)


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


def _absorb_blocks(num_iterations: int) -> tuple[int, ...]:
    return (ABSORB_EVERY,) * (num_iterations // ABSORB_EVERY) + (() if num_iterations % ABSORB_EVERY == 0
                                                                 else (num_iterations % ABSORB_EVERY,))


def _kernel(z, u0, v0):
    return jnp.exp(z + u0[:, :, None] + v0[:, None, :])  # -INF slots -> 0


def _scaling_iterate(z, log_mu, log_nu, num_iterations):
    """Final (u, v) and, per block, (u0, v0, a [S, P, M+1], b [S + 1, P, N+1]) for the VJP."""
    row_ok, col_ok = log_mu > -INF / 2, log_nu > -INF / 2
    mu, nu = jnp.where(row_ok, jnp.exp(log_mu), 0.0), jnp.where(col_ok, jnp.exp(log_nu), 0.0)
    # first kernel row-stabilised (each valid row's largest entry is 1); v starts at 0 as in "log"
    u0 = jnp.where(row_ok, -jnp.max(jnp.where(col_ok[:, None, :], z, -jnp.inf), axis=2), 0.0)
    v0 = jnp.zeros_like(log_nu)
    blocks = []
    for size in _absorb_blocks(num_iterations):
        k = _kernel(z, u0, v0)

        def body(b, _, k=k):
            # padded rows / columns have empty sums: divide them by 1 so reverse mode stays finite
            a = jnp.where(row_ok, mu / jnp.where(row_ok, jnp.einsum("pij,pj->pi", k, b), 1.0), 0.0)
            b = jnp.where(col_ok, nu / jnp.where(col_ok, jnp.einsum("pij,pi->pj", k, a), 1.0), 0.0)
            return b, (a, b)

        b_start = col_ok.astype(z.dtype)  # exp(v - v0) = 1 right after an absorption
        _, (a, b) = jax.lax.scan(body, b_start, None, length=size)
        blocks.append((u0, v0, a, jnp.concatenate([b_start[None], b], axis=0)))
        u0 = jnp.where(row_ok, u0 + jnp.log(jnp.where(row_ok, a[-1], 1.0)), 0.0)
        v0 = jnp.where(col_ok, v0 + jnp.log(jnp.where(col_ok, b[-1], 1.0)), 0.0)
    if not blocks:  # no iteration: the log domain's starting potentials
        u0 = jnp.zeros_like(log_mu)
    return (u0, v0), blocks


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _scaling(z, log_mu, log_nu, num_iterations):
    return _scaling_iterate(z, log_mu, log_nu, num_iterations)[0]


def _scaling_fwd(z, log_mu, log_nu, num_iterations):
    uv, blocks = _scaling_iterate(z, log_mu, log_nu, num_iterations)
    return uv, (z, log_mu, log_nu, blocks)


def _scaling_bwd(num_iterations, residuals, cotangents):
    # The log domain's backward (see _scaled_bwd) with its two softmaxes written through the
    # block's kernel: col_soft = K a_t b_t^T / nu and row_soft = K a_t b_{t-1}^T / mu, so u_bar and
    # v_bar are walked back with mat-vecs and z_bar gains -K * (sum_t outer products) per block.
    z, log_mu, log_nu, blocks = residuals
    row_ok, col_ok = log_mu > -INF / 2, log_nu > -INF / 2
    mu, nu = jnp.where(row_ok, jnp.exp(log_mu), 1.0), jnp.where(col_ok, jnp.exp(log_nu), 1.0)
    u_bar, v_bar = (jnp.where(ok, c, 0.0) for ok, c in zip((row_ok, col_ok), cotangents))
    z_bar = jnp.zeros_like(z)
    for u0, v0, a, b in reversed(blocks):
        k = _kernel(z, u0, v0)

        def body(carry, xs, k=k):
            u_bar, v_bar = carry
            a_t, b_t, b_before = xs
            beta = v_bar * b_t / nu
            u_bar = u_bar - a_t * jnp.einsum("pij,pj->pi", k, beta)
            gamma = u_bar * a_t / mu
            v_before_bar = -b_before * jnp.einsum("pij,pi->pj", k, gamma)
            return (jnp.zeros_like(u_bar), v_before_bar), (beta, gamma)

        (u_bar, v_bar), (beta, gamma) = jax.lax.scan(body, (u_bar, v_bar), (a, b[1:], b[:-1]), reverse=True)
        left, right = jnp.concatenate([a, gamma], axis=0), jnp.concatenate([beta, b[:-1]], axis=0)
        z_bar = z_bar - k * jnp.einsum("spi,spj->pij", left, right)
    return z_bar, jnp.zeros_like(log_mu), jnp.zeros_like(log_nu)


_scaling.defvjp(_scaling_fwd, _scaling_bwd)


def log_optimal_transport(scores, row_masks, col_masks, alpha, num_iterations: int = 100,
                          backward: str = "custom", domain: str = "scaling"):
    if backward not in BACKWARDS:
        raise ValueError(f"log_optimal_transport: backward = {backward!r}, expected one of {BACKWARDS}")
    if domain not in DOMAINS:
        raise ValueError(f"log_optimal_transport: domain = {domain!r}, expected one of {DOMAINS}")
    p, m, n = scores.shape
    scores = scores.astype(jnp.float32)
    alpha = jnp.asarray(alpha, jnp.float32)
    log_mu, log_nu, norm, pad_row, pad_col = _marginals(row_masks, col_masks)
    z = jnp.concatenate([scores, jnp.broadcast_to(alpha, (p, m, 1))], axis=2)
    z = jnp.concatenate([z, jnp.broadcast_to(alpha, (p, 1, n + 1))], axis=1)
    z = jnp.where(pad_row[:, :, None] | pad_col[:, None, :], -INF, z)
    if domain == "scaling":
        if backward == "custom":
            u, v = _scaling(z, log_mu, log_nu, num_iterations)
        else:
            u, v = _scaling_iterate(z, log_mu, log_nu, num_iterations)[0]
    elif backward == "custom":
        u, v = _scaled(z, log_mu, log_nu, num_iterations)
    else:
        u, v = _iterate(z, log_mu, log_nu, num_iterations, remat=backward == "remat")
    return z + u[:, :, None] + v[:, None, :] - norm[:, None, None]
