"""The XLA formulations the CPU kernels are checked against and differentiate through: the shadow
row of padded neighbour tables and KPConv's linear influence. Pure jax.numpy; the model uses them
as they are (model/kpconv.py) and the kernels' backward passes reuse them."""

from __future__ import annotations

import jax
import jax.numpy as jnp

SHADOW_COORDINATE = 1e6


def pad_shadow(x, value: float = 0.0):
    """Append the shadow row: [..., N, C] -> [..., N + 1, C]."""
    pad = [(0, 0)] * (x.ndim - 2) + [(0, 1), (0, 0)]
    return jnp.pad(x, pad, constant_values=value)


def gather_rows(x, index):
    """x [2, N, C], index [2, M, ...] -> [2, M, ..., C] (per cloud)."""
    return jax.vmap(lambda a, i: a[i])(x, index)


def linear_influence(q_points, s_points, neighbors, kernel_points, sigma: float):
    """[2, M, K, H] = max(1 - |s[nbr] - q - kp| / sigma, 0); s_points [2, N + 1, 3] with the shadow row."""
    rel = gather_rows(s_points, neighbors) - q_points[:, :, None, :]  # [2, M, H, 3]
    # per-coordinate differences (XLA vectorises a trailing axis of 3 badly), laid out [K, H] so
    # the weighting is a plain [K, H] x [H, C] product per point: its forward is 1.4x faster
    # than the [H, K] layout's transposed one on XLA:CPU, its backward the same
    sq = sum((rel[:, :, None, :, c] - kernel_points[:, c, None]) ** 2 for c in range(3))  # [2, M, K, H]
    return jnp.maximum(1.0 - jnp.sqrt(sq) / sigma, 0.0)
