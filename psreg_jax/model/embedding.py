"""Sinusoidal embedding and GeoTransformer's geometric structure embedding.

For superpoints p_i of one cloud (N of them, cloud axis [2] in front):
  d_ij = |p_i - p_j| / sigma_d
  a_ijm = angle(x_im - p_i, p_j - p_i) * 180 / (sigma_a pi), x_im the m-th of the k nearest others
  r_ij = proj_d(emb(d_ij)) + max_m proj_a(emb(a_ijm))            [N, N, D]

Both branches are a fixed smooth function of one scalar followed by a linear map, so
`mode="table"` evaluates them on a dense grid once per forward and linearly interpolates
(error ~1e-6, far inside the parity tolerance) instead of N*N*(k+1) sinusoids and D x D matmuls;
`mode="exact"` computes them as the reference does. The self blocks share one embedding built
once per forward (as the reference does) unless it exceeds model.embedding_memory_mb; then rows are
produced in blocks, so nothing of size N*N*D needs to exist at once (RowEmbedding).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from psreg_jax import kernels

BIG = 1e9


def div_term(d_model: int) -> np.ndarray:
    """[D/2] frequencies exp(-2t ln(10000) / D), in float32 exactly as the reference builds them."""
    return np.exp(
        np.arange(0, d_model, 2, dtype=np.float32) * np.float32(-math.log(10000.0) / d_model)
    ).astype(np.float32)


def sinusoidal(x, d_model: int):
    """[...] -> [..., D], interleaved channels: 2t = sin(x w_t), 2t+1 = cos(x w_t)."""
    omegas = x[..., None] * jnp.asarray(div_term(d_model))
    emb = jnp.stack([jnp.sin(omegas), jnp.cos(omegas)], axis=-1)
    return jax.lax.stop_gradient(emb.reshape(*x.shape, d_model))


def pairwise_sq_distances(x, y):
    """The reference's |x|^2 - 2 x.y + |y|^2, clamped at 0 ([.., N, 3], [.., M, 3] -> [.., N, M])."""
    xy = jnp.einsum("...nc,...mc->...nm", x, y)
    x2 = jnp.sum(x * x, axis=-1)[..., :, None]
    y2 = jnp.sum(y * y, axis=-1)[..., None, :]
    return jnp.maximum(x2 - 2.0 * xy + y2, 0.0)


def knn_vectors(points, mask, k: int):
    """[2, N, k, 3]: vectors from each point to its k nearest *other* valid points."""
    dist = jnp.sqrt(pairwise_sq_distances(points, points))
    dist = jnp.where(mask[:, None, :], dist, BIG)
    _, idx = jax.lax.top_k(-dist, k + 1)
    idx = idx[..., 1:]  # the first is the point itself
    knn = jax.vmap(lambda p, i: p[i])(points, idx)
    return knn - points[:, :, None, :]


def index_rows(points, knn_vec, rows, sigma_d: float, sigma_a: float):
    """Distance and angle indices of a block of rows.

    points [2, N, 3], knn_vec [2, N, k, 3], rows [R] -> d [2, R, N], a [2, R, N, k].
    """
    p_rows = points[:, rows]  # [2, R, 3]
    d = jnp.sqrt(pairwise_sq_distances(p_rows, points)) / sigma_d
    # per coordinate: reductions over a trailing axis of 3 (cross, norm, dot) are slow on XLA:CPU
    rx, ry, rz = (knn_vec[:, rows][:, :, None, :, c] for c in range(3))  # [2, R, 1, k]
    ax, ay, az = ((points[:, None, :, c] - p_rows[:, :, None, c])[..., None] for c in range(3))  # [2, R, N, 1]
    cx, cy, cz = ry * az - rz * ay, rz * ax - rx * az, rx * ay - ry * ax
    sin = jnp.sqrt(cx * cx + cy * cy + cz * cz)
    cos = rx * ax + ry * ay + rz * az
    cos = jnp.where(cos == 0.0, 0.0, cos)  # +0 as a reduction gives: atan2(0, -0) would be pi, not 0
    a = jnp.arctan2(sin, cos) * (180.0 / (sigma_a * math.pi))
    return d, a


def interpolate(table, step, x):
    """Linear interpolation of table [T, D] sampled at 0, step, 2 step, ... at x [...] -> [..., D]."""
    t = table.shape[0]
    pos = jnp.clip(x / step, 0.0, t - 1.0)
    i0 = jnp.minimum(jnp.floor(pos).astype(jnp.int32), t - 2)
    frac = (pos - i0)[..., None]
    return table[i0] * (1.0 - frac) + table[i0 + 1] * frac


def make_row_embedding(
    points,
    mask,
    proj_d: tuple,
    proj_a: tuple,
    *,
    hidden_dim: int,
    sigma_d: float,
    sigma_a: float,
    angle_k: int,
    reduction_a: str = "max",
    mode: str = "table",
    table_size: int = 8192,
    use_kernel: bool = False,
) -> Callable:
    """Build `rows -> r[2, R, N, D]` for the clouds `points` [2, N, 3] (mask [2, N]).

    proj_d / proj_a: (kernel [D, D], bias [D]) of the two linear maps.
    use_kernel: table mode with the max over angles through the CPU kernel
    (psreg_jax.kernels.embedding_lookup: the same lookups, ~3x faster forward + backward here).
    """
    if mode not in ("table", "exact"):
        raise ValueError(f"embedding mode must be 'table' or 'exact', got {mode!r}")
    if reduction_a not in ("max", "mean"):
        raise ValueError(f"reduction_a must be 'max' or 'mean', got {reduction_a!r}")
    knn_vec = knn_vectors(points, mask, angle_k)

    def lin(params, e):
        return jnp.dot(e, params[0]) + params[1]

    if mode == "exact":
        d_fn = lambda d: lin(proj_d, sinusoidal(d, hidden_dim))
        a_fn = lambda a: lin(proj_a, sinusoidal(a, hidden_dim))
    else:
        # any pairwise distance is at most twice the largest distance to the centroid
        m = mask[..., None].astype(points.dtype)
        centre = jnp.sum(points * m, axis=1, keepdims=True) / jnp.maximum(jnp.sum(m, axis=1, keepdims=True), 1.0)
        radius = jnp.max(jnp.where(mask, jnp.linalg.norm(points - centre, axis=-1), 0.0))
        d_max = jnp.maximum(2.0 * radius / sigma_d, 1e-3) * 1.0001
        step_d = d_max / (table_size - 1)
        table_d = lin(proj_d, sinusoidal(jnp.arange(table_size) * step_d, hidden_dim))
        a_max = 180.0 / sigma_a
        step_a = a_max / (table_size - 1)
        table_a = lin(proj_a, sinusoidal(jnp.arange(table_size) * step_a, hidden_dim))
        d_fn = lambda d: interpolate(table_d, step_d, d)
        a_fn = lambda a: interpolate(table_a, step_a, a)

    if use_kernel and mode == "table" and reduction_a == "max":
        def rows_fn(rows):
            d, a = index_rows(points, knn_vec, rows, sigma_d, sigma_a)
            pos_d = jnp.clip(d / step_d, 0.0, table_size - 1.0)
            pos_a = jnp.clip(a / step_a, 0.0, table_size - 1.0)
            out = kernels.embedding_lookup(table_d, table_a, pos_d.reshape(-1), pos_a.reshape(-1, angle_k))
            return out.reshape(d.shape + (hidden_dim,))

        return rows_fn

    def rows_fn(rows):
        d, a = index_rows(points, knn_vec, rows, sigma_d, sigma_a)
        r_a = a_fn(a[..., 0])
        for m in range(1, angle_k):
            nxt = a_fn(a[..., m])
            # the first maximum takes the gradient, as torch's max(dim) does; jnp.maximum would split
            # ties, and its JVP costs a select and a division per element of [2, R, N, D]
            r_a = jnp.where(nxt > r_a, nxt, r_a) if reduction_a == "max" else r_a + nxt
        if reduction_a == "mean":
            r_a = r_a / angle_k
        return d_fn(d) + r_a

    return rows_fn


@dataclasses.dataclass(frozen=True)
class RowEmbedding:
    """Rows r [2, R, N, D] of the structure embedding of both clouds.

    `full` [2, N, N, D] is the whole embedding when it was built once for all self blocks (it fit
    model.embedding_memory_mb); otherwise None and each block computes its rows with `rows_fn`.
    """

    rows_fn: Callable
    full: jax.Array | None = None

    def __call__(self, rows):
        return self.rows_fn(rows) if self.full is None else self.full[:, rows]


def structure_indices(points, mask, sigma_d: float, sigma_a: float, angle_k: int):
    """Full d [2, N, N] and a [2, N, N, k] indices (for inspection and parity checks)."""
    n = points.shape[1]
    return index_rows(points, knn_vectors(points, mask, angle_k), jnp.arange(n), sigma_d, sigma_a)
