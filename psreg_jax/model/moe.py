"""A Switch-style top-1 mixture of experts with capacity and static-shape dispatch.

One routing group = the S tokens given (in PSReg: the superpoints of both clouds of a pair).
Router in float32: logits = (x + prior) W_g, p = softmax(logits), expert e = argmax p, output
y = p_e * E_e(x) (no renormalisation). Each expert takes at most c tokens, in token order:

  c = max(min_capacity, ceil(capacity_factor * n_valid / E))     (n_valid = real tokens)

Buffers have the static size C = max(min_capacity, ceil(capacity_factor * S / E)) >= c, so
the capacity, and with it every output and loss, depends on the real tokens only, never on
padding; padding tokens take no slot. Tokens over capacity get a zero output (the residual
outside the layer carries them). Experts are stacked weights with a leading [E] axis.
The router returns a dispatcher (a pytree with `dispatch`/`combine`) and its metrics, as vmoe's do.

Expert parallelism (`MoEConfig.expert_axis`, inside a shard_map over that mesh axis of size k):
each device holds E / k experts; the [E, C, D] buffer of every pair goes through one all-to-all
(device j receives every device's slots of its experts), the local experts run, and a second
all-to-all brings the outputs home. Routing, capacity and the combine stay per pair, unchanged.
"""

from __future__ import annotations

import math

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from psreg_jax.model.config import Dispatcher, MoEConfig
from psreg_jax.model.layers import torch_uniform


def expert_capacity(num_tokens, num_experts: int, capacity_factor: float | None, min_capacity: int = 4):
    """Capacity per expert; capacity_factor None = unlimited (every token fits)."""
    if capacity_factor is None:
        return num_tokens
    if isinstance(num_tokens, int):
        return max(min_capacity, math.ceil(capacity_factor * num_tokens / num_experts))
    c = jnp.ceil(capacity_factor * num_tokens.astype(jnp.float32) / num_experts).astype(jnp.int32)
    return jnp.maximum(c, min_capacity)


@flax.struct.dataclass
class IndexDispatcher:
    """Moves tokens by slot index (scatter in, gather out). slot [S] = expert * C + position,
    E * C for tokens not dispatched; gate [S]; kept [S]."""

    slot: jax.Array
    gate: jax.Array
    kept: jax.Array
    num_slots: int = flax.struct.field(pytree_node=False)

    def dispatch(self, x):
        """[S, D] -> [E * C, D] buffer (dropped tokens fall off the end)."""
        return jnp.zeros((self.num_slots, x.shape[-1]), x.dtype).at[self.slot].set(x, mode="drop")

    def combine(self, out):
        """Expert outputs [E * C, D] -> [S, D] scaled by the gate; zeros where not kept."""
        y = out[jnp.minimum(self.slot, out.shape[0] - 1)]
        return jnp.where(self.kept[:, None], y * self.gate[:, None].astype(y.dtype), 0.0)


@flax.struct.dataclass
class EinsumDispatcher(IndexDispatcher):
    """The same moves as one-hot matrix products (vmoe's einsum dispatcher)."""

    def dispatch(self, x):
        onehot = jax.nn.one_hot(self.slot, self.num_slots, dtype=x.dtype)  # out-of-range slots: zero rows
        return jnp.einsum("sn,sd->nd", onehot, x)

    def combine(self, out):
        weight = (self.kept * self.gate)[:, None].astype(out.dtype)
        return jnp.einsum("sn,nd->sd", jax.nn.one_hot(self.slot, out.shape[0], dtype=out.dtype) * weight, out)


DISPATCHERS = {Dispatcher.INDEX: IndexDispatcher, Dispatcher.EINSUM: EinsumDispatcher}


def load_balancing_loss(probs, expert, mask):
    """Switch loss E * sum_e f_e P_e over valid tokens (1 for uniform routing) and f [E]."""
    num_experts = probs.shape[-1]
    m = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(m), 1.0)
    f = jnp.sum(jax.nn.one_hot(expert, num_experts) * m[:, None], axis=0) / n
    p = jnp.sum(probs * m[:, None], axis=0) / n
    return num_experts * jnp.sum(jax.lax.stop_gradient(f) * p), f


def switch_route(logits, mask, capacity, buffer_size: int, dispatcher: Dispatcher = Dispatcher.INDEX):
    """Top-1 routing with capacity. logits [S, E] float32, mask [S], capacity (dynamic) <= buffer.

    Returns (dispatcher, metrics): the dispatcher moves tokens in and out of [E * C] buffers;
    metrics holds the load-balancing and router z losses, expert_load [E], dropped_fraction,
    router_entropy, expert_index [S] (-1 for padding) and capacity.
    """
    num_experts = logits.shape[-1]
    probs = jax.nn.softmax(logits, axis=-1)
    expert = jnp.argmax(probs, axis=-1)
    gate = jnp.take_along_axis(probs, expert[:, None], axis=-1)[:, 0]
    onehot = jax.nn.one_hot(expert, num_experts, dtype=jnp.int32) * mask[:, None]
    position = jnp.sum(jnp.cumsum(onehot, axis=0) * onehot, axis=-1) - 1  # -1 for padding
    kept = mask & (position < capacity) & (position >= 0)
    slot = jnp.where(kept, expert * buffer_size + position, num_experts * buffer_size)
    m = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(m), 1.0)
    lb, load = load_balancing_loss(probs, expert, mask)
    metrics = {
        "load_balancing_loss": lb,
        "router_z_loss": jnp.sum(jax.nn.logsumexp(logits, axis=-1) ** 2 * m) / n,
        "expert_load": load,
        "dropped_fraction": jnp.sum((mask & ~kept).astype(jnp.float32)) / n,
        "router_entropy": jnp.sum(-jnp.sum(probs * jnp.log(probs + 1e-9), axis=-1) * m) / n,
        "expert_index": jnp.where(mask, expert, -1),
        "capacity": capacity,
    }
    return DISPATCHERS[dispatcher](slot, gate, kept, num_experts * buffer_size), metrics


class SwitchMoE(nn.Module):
    """Drop-in FFN replacement: [S, D] tokens (+ optional prior [S, D]) -> ([S, D], metrics)."""

    config: MoEConfig
    expert_dim: int

    @nn.compact
    def __call__(self, x, mask, prior=None, train: bool = False):
        cfg = self.config
        s, d = x.shape
        e, f = cfg.num_experts, self.expert_dim
        cf = cfg.capacity_factor(train)
        buffer_size = expert_capacity(s, e, cf, cfg.min_capacity)
        capacity = expert_capacity(jnp.sum(mask), e, cf, cfg.min_capacity)

        router = self.param("router", nn.initializers.normal(cfg.router_init_std), (d, e), jnp.float32)
        route_in = x.astype(jnp.float32)
        if prior is not None:
            route_in = route_in + prior.astype(jnp.float32)
        dispatcher, metrics = switch_route(route_in @ router, mask, capacity, buffer_size, cfg.dispatcher)

        axis = cfg.expert_axis
        k = 1 if axis is None else jax.lax.axis_size(axis)  # = mesh.expert_parallel, a divisor of e (Config)
        local = e // k  # experts held here
        w1 = self.param("w1", torch_uniform(d), (local, d, f))
        b1 = self.param("b1", torch_uniform(d), (local, f))
        w2 = self.param("w2", torch_uniform(f), (local, f, d))
        b2 = self.param("b2", torch_uniform(f), (local, d))
        buf = dispatcher.dispatch(x).reshape(e, buffer_size, d)
        if axis is not None:  # [E, C, D] -> [k sources x local experts, C, D]
            buf = jax.lax.all_to_all(buf, axis, 0, 0, tiled=True)
        buf = buf.reshape(k, local, buffer_size, d)
        hidden = jax.nn.relu(jnp.einsum("kecd,edf->kecf", buf, w1.astype(buf.dtype)) + b1[:, None].astype(buf.dtype))
        out = jnp.einsum("kecf,efd->kecd", hidden, w2.astype(buf.dtype)) + b2[:, None].astype(buf.dtype)
        out = out.reshape(e, buffer_size, d)
        if axis is not None:
            out = jax.lax.all_to_all(out, axis, 0, 0, tiled=True)
        return dispatcher.combine(out.reshape(e * buffer_size, d)), metrics
