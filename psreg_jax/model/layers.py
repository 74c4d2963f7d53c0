"""Small building blocks with PyTorch's numerics: Linear init, masked GroupNorm, LayerNorm.

Mixed precision follows the activations: weights are stored float32 and cast to the dtype of the
input they multiply (bf16 activations -> bf16 matmuls); the norms compute their statistics in
float32 and return the input's dtype."""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from psreg_jax import kernels

LEAKY_SLOPE = 0.1
NORM_EPS = 1e-5


def torch_uniform(fan_in: int):
    """U(+-1/sqrt(fan_in)): torch's default for Linear weights (kaiming a=sqrt 5) and biases."""
    bound = 1.0 / math.sqrt(max(fan_in, 1))

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Linear(nn.Module):
    """y = x W + b with torch.nn.Linear's initialisation. kernel [in, out] (= torch weight.T)."""

    features: int
    use_bias: bool = True

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        kernel = self.param("kernel", torch_uniform(fan_in), (fan_in, self.features))
        y = jnp.dot(x, kernel.astype(x.dtype))
        if self.use_bias:
            y = y + self.param("bias", torch_uniform(fan_in), (self.features,)).astype(x.dtype)
        return y


class LinearWeights(nn.Module):
    """The (kernel [in, out], bias [out]) of a Linear, for layers that apply it in a fused way."""

    in_features: int
    features: int

    @nn.compact
    def __call__(self):
        init = torch_uniform(self.in_features)
        kernel = self.param("kernel", init, (self.in_features, self.features))
        return kernel, self.param("bias", init, (self.features,))


def group_norm(x, mask, num_groups: int, scale, bias, eps: float = NORM_EPS):
    """GroupNorm of [..., N, C] features over all valid rows of all leading axes together.

    The reference normalises the stacked (ref + src) feature matrix as one sample, so statistics
    pool both clouds; padded rows (mask False) are excluded and come out as zeros.
    """
    channels = x.shape[-1]
    if channels % num_groups:
        raise ValueError(f"{channels} channels do not split into {num_groups} groups")
    xf = x.astype(jnp.float32)
    m = mask[..., None].astype(jnp.float32)
    grouped = (xf * m).reshape(*x.shape[:-1], num_groups, channels // num_groups)
    axes = tuple(range(x.ndim - 1)) + (x.ndim,)
    count = jnp.maximum(jnp.sum(m) * (channels // num_groups), 1.0)
    mean = jnp.sum(grouped, axis=axes, keepdims=True) / count
    centred = (xf.reshape(grouped.shape) - mean) * m[..., None]
    var = jnp.sum(centred * centred, axis=axes, keepdims=True) / count
    normed = (centred * jax.lax.rsqrt(var + eps)).reshape(x.shape)
    return (normed * scale + bias).astype(x.dtype) * m.astype(x.dtype)


class GroupNorm(nn.Module):
    num_groups: int
    impl: str = "xla"  # "kernel": the CPU kernel (float32; psreg_jax.kernels.group_norm)

    @nn.compact
    def __call__(self, x, mask):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        if self.impl == "kernel" and x.dtype == jnp.float32:
            return kernels.group_norm(x, mask, self.num_groups, scale, bias, NORM_EPS)
        return group_norm(x, mask, self.num_groups, scale, bias)


def layer_norm(name: str, dtype=None) -> nn.LayerNorm:
    """torch.nn.LayerNorm numerics (eps 1e-5, two-pass variance); statistics in float32, output
    in `dtype` (None: promoted with the float32 scale, i.e. float32)."""
    return nn.LayerNorm(epsilon=NORM_EPS, use_fast_variance=False, dtype=dtype, name=name)


def leaky_relu(x):
    return jax.nn.leaky_relu(x, LEAKY_SLOPE)
