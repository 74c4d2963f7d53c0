"""Rigid KPConv on padded neighbour tables, and the KPConv-FPN blocks.

Shapes: a leading cloud axis [2] (ref, src) on everything; M query points, N support points,
H neighbour columns, K kernel points, C/O channels. Neighbour index N (one past the last support)
is the shadow: it gathers a zero feature row and a far-away point, so it has no influence.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from psreg_jax import kernels
from psreg_jax.kernels.reference import SHADOW_COORDINATE, gather_rows, linear_influence, pad_shadow  # noqa: F401
from psreg_jax.model.kernel_points import init_kernel_points
from psreg_jax.model.layers import GroupNorm, Linear, LinearWeights, leaky_relu, torch_uniform


def resolve_impl(impl: str, dtype) -> str:
    """"auto" -> "kernel" on one CPU device for float32 activations when the kernels build here,
    else "xla" (on several devices XLA's partitioner would replicate a custom call's operands)."""
    targets = kernels.tracing_platforms()
    cpu = jax.default_backend() == "cpu" if targets is None else set(targets) == {"cpu"}
    if impl == "xla" or (impl == "auto" and (jnp.dtype(dtype) != jnp.float32 or not cpu or jax.device_count() > 1)):
        return "xla"
    if impl == "kernel" and not cpu:
        raise ValueError(f"model.cpu_kernels='on' runs on CPU only (backend here: "
                         f"{jax.default_backend() if targets is None else ', '.join(targets)})")
    if impl == "kernel" or kernels.kernels_available():
        return "kernel"
    return "xla"


def kpconv(q_points, s_points, s_feats, neighbors, kernel_points, weights, sigma: float, impl: str = "xla"):
    """Rigid KPConv with linear influence and the reference's neighbour-count normalisation.

    Args:
      q_points: [2, M, 3]; s_points: [2, N, 3]; s_feats: [2, N, C]; neighbors: [2, M, H].
      kernel_points: [K, 3]; weights: [K, C, O].
      impl: "xla", "kernel" (the CPU kernel computes the influence and the neighbour weighting;
        float32) or "auto".

    Returns:
      [2, M, O], divided by the number of neighbours whose feature sum is > 0 (at least 1).
    """
    impl = resolve_impl(impl, s_feats.dtype)
    if impl == "kernel":
        # the influence is computed inside the kernel; the shadow index N is out of range there
        weighted = kernels.kpconv_point_weighting(q_points, s_points, neighbors, kernel_points, s_feats, sigma)
        b, m, k, c = weighted.shape
        out = jnp.dot(weighted.reshape(b, m, k * c), weights.reshape(k * c, -1))
        # the same count from per-row sums (the shadow row sums to 0)
        row_sums = pad_shadow(jnp.sum(s_feats, axis=-1)[..., None])
        count = jnp.sum(gather_rows(row_sums, neighbors)[..., 0] > 0.0, axis=-1)
        return out / jnp.maximum(count, 1)[..., None].astype(out.dtype)
    s_points = pad_shadow(s_points, SHADOW_COORDINATE)
    s_feats = pad_shadow(s_feats)
    influence = linear_influence(q_points, s_points, neighbors, kernel_points, sigma)
    nfeats = gather_rows(s_feats, neighbors)  # [2, M, H, C]
    weighted = jnp.einsum("bmkh,bmhc->bmkc", influence.astype(nfeats.dtype), nfeats)  # geometry in float32
    b, m, k, c = weighted.shape
    out = jnp.dot(weighted.reshape(b, m, k * c), weights.reshape(k * c, -1).astype(weighted.dtype))  # one GEMM
    count = jnp.sum(jnp.sum(nfeats, axis=-1) > 0.0, axis=-1)
    return out / jnp.maximum(count, 1)[..., None].astype(out.dtype)


def max_pool(feats, neighbors, impl: str = "xla"):
    """[2, N, C] pooled over [2, M, H] tables (shadow row = 0, as the reference) -> [2, M, C].

    The gradient goes to the first maximum, as torch's max(dim) does (jnp.max would split exact
    ties). "xla": the maximum is read back through its source row, so the gradient is a scatter of
    [2, M, C] (not a mask over the gathered [2, M, H, C]); "kernel": the CPU kernel (~5x faster
    forward + backward here: XLA:CPU's argmax is a slow variadic reduce).
    """
    padded = pad_shadow(feats)
    if resolve_impl(impl, feats.dtype) == "kernel":
        return kernels.max_pool(padded, neighbors).astype(feats.dtype)
    column = jnp.argmax(gather_rows(jax.lax.stop_gradient(padded), neighbors), axis=2)  # [2, M, C]
    rows = jax.vmap(jax.vmap(lambda table_row, col: table_row[col]))(neighbors, column)  # [2, M, C]
    return jnp.take_along_axis(padded, rows, axis=1)


def nearest_upsample(feats, upsampling):
    """[2, N_coarse, C] -> [2, M_fine, C] through column 0 of the upsampling table."""
    return gather_rows(pad_shadow(feats), upsampling[:, :, 0])


class KPConv(nn.Module):
    out_channels: int
    radius: float
    sigma: float
    kernel_size: int = 15
    impl: str = "xla"

    @nn.compact
    def __call__(self, q_points, s_points, s_feats, neighbors):
        c_in = s_feats.shape[-1]
        kernel_points = self.variable(
            "constants",
            "kernel_points",
            lambda: init_kernel_points(self.make_rng("params"), self.kernel_size, self.radius),
        ).value
        # torch's kaiming_uniform(a=sqrt 5) on a (K, C, O) tensor uses fan_in = C * O
        weights = self.param(
            "weights", torch_uniform(c_in * self.out_channels), (self.kernel_size, c_in, self.out_channels)
        )
        bias = self.param("bias", nn.initializers.zeros, (self.out_channels,))
        out = kpconv(q_points, s_points, s_feats, neighbors, kernel_points, weights, self.sigma, self.impl)
        return out + bias.astype(out.dtype)


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> (LeakyReLU)."""

    out_channels: int
    group_norm: int
    activation: bool = True
    impl: str = "xla"

    @nn.compact
    def __call__(self, x, mask):
        x = Linear(self.out_channels, name="mlp")(x)
        x = GroupNorm(self.group_norm, resolve_impl(self.impl, x.dtype), name="norm")(x, mask)
        return leaky_relu(x) if self.activation else x


class DecoderBlock(nn.Module):
    """Linear(concat(nearest_upsample(coarse), skip)) -> GroupNorm -> LeakyReLU, or, `last`, the
    Linear times the mask; computed without the concatenation: the coarse part of the Linear runs
    on the coarse rows and is then upsampled (a row gather commutes with a row-wise product), which
    cuts the decoder's GEMMs about in half. Parameters are those of one Linear on the concatenation
    (mlp/kernel [C_coarse + C_skip, O], mlp/bias) and, unless `last`, norm/scale and norm/bias.
    """

    out_channels: int
    group_norm: int
    last: bool = False
    impl: str = "xla"

    @nn.compact
    def __call__(self, coarse, upsampling, skip, mask):
        """coarse [2, N_c, C_c], upsampling [2, M, U], skip [2, M, C_s], mask [2, M] -> [2, M, O]."""
        c_coarse = coarse.shape[-1]
        kernel, bias = LinearWeights(c_coarse + skip.shape[-1], self.out_channels, name="mlp")()
        kernel = kernel.astype(skip.dtype)
        x = nearest_upsample(jnp.dot(coarse, kernel[:c_coarse]), upsampling) + jnp.dot(skip, kernel[c_coarse:])
        x = x + bias.astype(x.dtype)
        if self.last:
            return x * mask[..., None]
        return leaky_relu(GroupNorm(self.group_norm, resolve_impl(self.impl, x.dtype), name="norm")(x, mask))


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU."""

    out_channels: int
    radius: float
    sigma: float
    group_norm: int
    kernel_size: int = 15
    impl: str = "xla"

    @nn.compact
    def __call__(self, q_points, s_points, s_feats, neighbors, q_mask):
        x = KPConv(self.out_channels, self.radius, self.sigma, self.kernel_size, self.impl, name="KPConv")(
            q_points, s_points, s_feats, neighbors
        )
        self.sow("intermediates", "out:KPConv", x)
        return leaky_relu(GroupNorm(self.group_norm, resolve_impl(self.impl, x.dtype), name="norm")(x, q_mask))


class ResidualBlock(nn.Module):
    """Bottleneck residual block; `strided` max-pools the shortcut over the subsampling table."""

    out_channels: int
    radius: float
    sigma: float
    group_norm: int
    kernel_size: int = 15
    strided: bool = False
    impl: str = "xla"

    @nn.compact
    def __call__(self, q_points, s_points, s_feats, neighbors, q_mask, s_mask):
        """q/s masks: [2, M] / [2, N] validity of query and support points."""
        c_in = s_feats.shape[-1]
        mid = self.out_channels // 4
        if c_in != mid:
            x = UnaryBlock(mid, self.group_norm, impl=self.impl, name="unary1")(s_feats, s_mask)
        else:
            x = s_feats
        x = KPConv(mid, self.radius, self.sigma, self.kernel_size, self.impl, name="KPConv")(q_points, s_points, x, neighbors)
        x = leaky_relu(GroupNorm(self.group_norm, resolve_impl(self.impl, x.dtype), name="norm_conv")(x, q_mask))
        x = UnaryBlock(self.out_channels, self.group_norm, activation=False, impl=self.impl, name="unary2")(x, q_mask)
        shortcut = max_pool(s_feats, neighbors, self.impl) if self.strided else s_feats
        if c_in != self.out_channels:
            shortcut = UnaryBlock(
                self.out_channels, self.group_norm, activation=False, impl=self.impl, name="unary_shortcut"
            )(shortcut, q_mask)
        return leaky_relu(x + shortcut)

