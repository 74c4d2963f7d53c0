"""A Switch-style top-1 mixture of experts with capacity and static-shape dispatch.

One routing group = the S tokens given (in PSReg: the superpoints of both clouds of a pair).
Router in float32: logits = (x + prior) W_g, p = softmax(logits), expert e = argmax p, output
y = p_e * E_e(x) (no renormalisation). Each expert takes at most c tokens, in token order:

  c = max(min_capacity, ceil(capacity_factor * n_valid / E))     (n_valid = real tokens)

Buffers have the static size C = max(min_capacity, ceil(capacity_factor * S / E)) >= c, so
the capacity, and with it every output and loss, depends on the real tokens only, never on
padding; padding tokens take no slot. Tokens over capacity get a zero output (the residual
outside the layer carries them). Experts are stacked weights with a leading [E] axis.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from psreg_jax.model.layers import torch_uniform


def expert_capacity(num_tokens, num_experts: int, capacity_factor: float | None, min_capacity: int = 4):
    """Capacity per expert; capacity_factor None = unlimited (every token fits)."""
    if capacity_factor is None:
        return num_tokens
    if isinstance(num_tokens, int):
        return max(min_capacity, math.ceil(capacity_factor * num_tokens / num_experts))
    c = jnp.ceil(capacity_factor * num_tokens.astype(jnp.float32) / num_experts).astype(jnp.int32)
    return jnp.maximum(c, min_capacity)


def switch_route(logits, mask, capacity, buffer_size: int):
    """Top-1 routing with capacity. logits [S, E] float32, mask [S], capacity (dynamic) <= buffer.

    Returns expert [S], gate [S], probs [S, E], slot [S] (expert * C + position, E * C if not
    dispatched) and kept [S].
    """
    num_experts = logits.shape[-1]
    probs = jax.nn.softmax(logits, axis=-1)
    expert = jnp.argmax(probs, axis=-1)
    gate = jnp.take_along_axis(probs, expert[:, None], axis=-1)[:, 0]
    onehot = jax.nn.one_hot(expert, num_experts, dtype=jnp.int32) * mask[:, None]
    position = jnp.sum(jnp.cumsum(onehot, axis=0) * onehot, axis=-1) - 1  # -1 for padding
    kept = mask & (position < capacity) & (position >= 0)
    slot = jnp.where(kept, expert * buffer_size + position, num_experts * buffer_size)
    return expert, gate, probs, slot, kept


def dispatch_index(x, slot, num_slots: int):
    """[S, D] -> [num_slots, D] buffer (dropped tokens fall off the end)."""
    return jnp.zeros((num_slots, x.shape[-1]), x.dtype).at[slot].set(x, mode="drop")


def combine_index(out, slot, kept, gate):
    """Expert outputs [num_slots, D] -> [S, D] scaled by the gate; zeros where not kept."""
    y = out[jnp.minimum(slot, out.shape[0] - 1)]
    return jnp.where(kept[:, None], y * gate[:, None].astype(y.dtype), 0.0)


def dispatch_einsum(x, slot, num_slots: int):
    onehot = jax.nn.one_hot(slot, num_slots, dtype=x.dtype)  # out-of-range slots give zero rows
    return jnp.einsum("sn,sd->nd", onehot, x)


def combine_einsum(out, slot, kept, gate):
    onehot = jax.nn.one_hot(slot, out.shape[0], dtype=out.dtype) * (kept * gate)[:, None].astype(out.dtype)
    return jnp.einsum("sn,nd->sd", onehot, out)


def load_balancing_loss(probs, expert, mask):
    """Switch loss E * sum_e f_e P_e over valid tokens (1 for uniform routing)."""
    num_experts = probs.shape[-1]
    m = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(m), 1.0)
    f = jnp.sum(jax.nn.one_hot(expert, num_experts) * m[:, None], axis=0) / n
    p = jnp.sum(probs * m[:, None], axis=0) / n
    return num_experts * jnp.sum(jax.lax.stop_gradient(f) * p), f


class SwitchMoE(nn.Module):
    """Drop-in FFN replacement: [S, D] tokens (+ optional prior [S, D]) -> ([S, D], aux)."""

    num_experts: int = 8
    expert_dim: int = 512
    capacity_factor_train: float | None = 1.25
    capacity_factor_eval: float | None = 2.0
    min_capacity: int = 4
    dispatcher: str = "index"
    router_init_std: float = 0.02

    @nn.compact
    def __call__(self, x, mask, prior=None, train: bool = False):
        s, d = x.shape
        e, f = self.num_experts, self.expert_dim
        cf = self.capacity_factor_train if train else self.capacity_factor_eval
        buffer_size = expert_capacity(s, e, cf, self.min_capacity)
        capacity = expert_capacity(jnp.sum(mask), e, cf, self.min_capacity)

        router = self.param("router", nn.initializers.normal(self.router_init_std), (d, e), jnp.float32)
        route_in = x.astype(jnp.float32)
        if prior is not None:
            route_in = route_in + prior.astype(jnp.float32)
        logits = route_in @ router
        expert, gate, probs, slot, kept = switch_route(logits, mask, capacity, buffer_size)

        w1 = self.param("w1", torch_uniform(d), (e, d, f))
        b1 = self.param("b1", torch_uniform(d), (e, f))
        w2 = self.param("w2", torch_uniform(f), (e, f, d))
        b2 = self.param("b2", torch_uniform(f), (e, d))
        if self.dispatcher == "index":
            dispatch, combine = dispatch_index, combine_index
        elif self.dispatcher == "einsum":
            dispatch, combine = dispatch_einsum, combine_einsum
        else:
            raise ValueError(f"dispatcher must be 'index' or 'einsum', got {self.dispatcher!r}")
        buf = dispatch(x, slot, e * buffer_size).reshape(e, buffer_size, d)
        hidden = jax.nn.relu(jnp.einsum("ecd,edf->ecf", buf, w1) + b1[:, None])
        out = jnp.einsum("ecf,efd->ecd", hidden, w2) + b2[:, None]
        y = combine(out.reshape(e * buffer_size, d), slot, kept, gate)

        m = mask.astype(jnp.float32)
        n = jnp.maximum(jnp.sum(m), 1.0)
        lb, load = load_balancing_loss(probs, expert, mask)
        aux: dict[str, Any] = {
            "load_balancing_loss": lb,
            "router_z_loss": jnp.sum(jax.nn.logsumexp(logits, axis=-1) ** 2 * m) / n,
            "expert_load": load,
            "dropped_fraction": jnp.sum((mask & ~kept).astype(jnp.float32)) / n,
            "router_entropy": jnp.sum(-jnp.sum(probs * jnp.log(probs + 1e-9), axis=-1) * m) / n,
            "expert_index": jnp.where(mask, expert, -1),
            "capacity": capacity,
        }
        return y, aux
