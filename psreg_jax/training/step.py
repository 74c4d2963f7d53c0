"""The train step: optimiser and schedule, the loss and gradient (data- and expert-parallel), the
jitted train and eval steps, the device mesh."""

from __future__ import annotations

import dataclasses
from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from psreg_jax.batch import PairBatch
from psreg_jax.config import Config, translate
from psreg_jax.losses import registration_losses
from psreg_jax.model.geotransformer import GeoTransformer
from psreg_jax.registration.inference import forward_pair
from psreg_jax.runtime import distributed
from psreg_jax.runtime.distributed import BATCH_AXES


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    constants: Any
    opt_state: Any


def lr_schedule(cfg: Config, steps_per_epoch: int) -> optax.Schedule:
    """exponential: lr x decay_rate every epoch (the 3DMatch reference); warmup_cosine: linear
    warm-up from warmup_init x lr, then cosine to min_lr_ratio x lr (GeoTransformer's ModelNet)."""
    cfg = translate(cfg)
    o = cfg.optim
    if o.schedule == "exponential":
        return optax.exponential_decay(o.learning_rate, transition_steps=max(steps_per_epoch, 1),
                                       decay_rate=o.decay_rate, staircase=True)
    warm = min(o.warmup_steps, max(cfg.train.num_steps - 1, 1))
    return optax.warmup_cosine_decay_schedule(
        o.warmup_init * o.learning_rate, o.learning_rate, warm, max(cfg.train.num_steps, warm + 1),
        end_value=o.min_lr_ratio * o.learning_rate)


def make_optimizer(cfg: Config, steps_per_epoch: int) -> optax.GradientTransformation:
    cfg = translate(cfg)
    o = cfg.optim
    schedule = lr_schedule(cfg, steps_per_epoch)
    if o.name == "adam":  # torch.optim.Adam: weight decay added to the gradient (coupled L2)
        tx = optax.chain(optax.add_decayed_weights(o.weight_decay), optax.scale_by_adam(),
                         optax.scale_by_learning_rate(schedule))
    else:
        tx = optax.adamw(schedule, weight_decay=o.weight_decay)
    if o.grad_clip is not None:
        tx = optax.chain(optax.clip_by_global_norm(o.grad_clip), tx)
    return tx


def pair_losses(params, constants, pair: PairBatch, cfg: Config, train: bool = True):
    """Total loss and its terms for one padded pair (cloud axis [2]), trained on its targets."""
    t = pair.targets
    node_corr = (t.target_ref_idx, t.target_src_idx, t.target_mask)

    out = GeoTransformer(cfg.model).apply({"params": params, "constants": constants}, pair.pyramid, pair.prior,
                                          node_corr, train=train)
    return registration_losses(out, pair.pyramid, t, cfg.loss)


def make_grad_fn(cfg: Config, mesh: Mesh):
    """(params, constants, global batch) -> ((loss, metrics), grads), the batch mean.

    One `expert` device: plain jit (GSPMD splits the pairs). mesh.expert_parallel > 1: the loss
    runs in a shard_map over (data, expert), each device on its pairs and its experts, SwitchMoE
    exchanging tokens by all-to-all; the means are pmeans, so the result is the unsharded one."""
    if mesh.shape["expert"] == 1:
        def loss_fn(params, constants, batch):
            totals, metrics = jax.vmap(lambda p: pair_losses(params, constants, p, cfg))(batch)
            return jnp.mean(totals), jax.tree.map(jnp.mean, metrics)

        return jax.value_and_grad(loss_fn, has_aux=True)

    moe = dataclasses.replace(cfg.model.moe, expert_axis="expert")
    local_cfg = dataclasses.replace(cfg, model=cfg.model.replace(moe=moe))

    def local_loss(params, constants, batch):
        totals, metrics = jax.vmap(lambda p: pair_losses(params, constants, p, local_cfg))(batch)
        mean = lambda x: jax.lax.pmean(jnp.mean(x), BATCH_AXES)  # noqa: E731 (equal pairs per device)
        return mean(totals), jax.tree.map(mean, metrics)

    def loss_fn(params, constants, batch):
        specs = (distributed.expert_spec(params, mesh), PartitionSpec(), PartitionSpec(BATCH_AXES))
        return jax.shard_map(local_loss, mesh=mesh, in_specs=specs,
                             out_specs=(PartitionSpec(), PartitionSpec()))(params, constants, batch)

    return jax.value_and_grad(loss_fn, has_aux=True)


def make_train_step(cfg: Config, tx, mesh: Mesh, state: TrainState | None = None):
    """jit(state, PairBatch) -> (state, metrics); pairs sharded over the mesh, expert weights (and
    their Adam moments) over its expert axis. `state` (any tree of its structure) is needed only
    to place expert weights when mesh.expert_parallel > 1."""
    grad_fn = make_grad_fn(cfg, mesh)

    def step(state: TrainState, batch):
        (_, metrics), grads = grad_fn(state.params, state.constants, batch)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {**metrics, "grad_norm": optax.tree.norm(grads)}
        return TrainState(state.step + 1, params, state.constants, opt_state), metrics

    replicated = NamedSharding(mesh, PartitionSpec())
    if state is None:
        if mesh.shape["expert"] > 1:
            raise ValueError("make_train_step needs the state to shard experts (mesh.expert_parallel > 1)")
        state_sharding = replicated
    else:
        state_sharding = distributed.state_shardings(state, mesh)
    data = distributed.batch_sharding(mesh)
    return jax.jit(step, in_shardings=(state_sharding, data), out_shardings=(state_sharding, replicated),
                   donate_argnums=0)


def make_eval_step(cfg: Config, mesh: Mesh | None = None):
    """jit(state, PairBatch) -> per-pair validation metrics: the loss terms (eval capacity) and the
    transform the model predicts with its own superpoint matching. With a mesh the outputs are
    replicated, so every process can read them."""

    def one(params, constants, pair):
        _, metrics = pair_losses(params, constants, pair, cfg, train=False)
        out = forward_pair({"params": params, "constants": constants}, pair, cfg.model)
        return {k: metrics[k] for k in ("loss", "coarse_loss", "fine_loss")}, out["transform"]

    out = None if mesh is None else NamedSharding(mesh, PartitionSpec())
    return jax.jit(lambda s, b: jax.vmap(lambda p: one(s.params, s.constants, p))(b), out_shardings=out)
