"""Training: optax optimiser, jitted (data-parallel) train step, orbax checkpoints, resume.

`train_and_evaluate(config, workdir)` is what `python -m psreg_jax.train` calls. The fine stage
is trained on ground-truth node correspondences (sampled targets), as the reference does.
"""

from __future__ import annotations

import json
import math
import pathlib
import time
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from psreg_jax.config import bucket_rule, check_consistency, model_config, prior_config, pyramid_config
from psreg_jax.data.pipeline import PipelineConfig, make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.inference import init_variables
from psreg_jax.losses import moe_auxiliary_losses, overlap_circle_loss, point_matching_nll
from psreg_jax.model.geotransformer import GeoTransformer, ModelConfig


class IncompatibleCheckpointError(ValueError):
    """The workdir holds a run of another configuration."""


@flax.struct.dataclass
class TrainState:
    step: jax.Array
    params: Any
    constants: Any
    opt_state: Any


def lr_schedule(c: ml_collections.ConfigDict, steps_per_epoch: int) -> optax.Schedule:
    """exponential: lr x decay_rate every epoch (the 3DMatch reference); warmup_cosine: linear
    warm-up from warmup_init x lr, then cosine to min_lr_ratio x lr (GeoTransformer's ModelNet)."""
    o = c.optim
    if o.schedule == "exponential":
        return optax.exponential_decay(o.learning_rate, transition_steps=max(steps_per_epoch, 1),
                                       decay_rate=o.decay_rate, staircase=True)
    if o.schedule == "warmup_cosine":
        warm = min(o.warmup_steps, max(c.train.num_steps - 1, 1))
        return optax.warmup_cosine_decay_schedule(
            o.warmup_init * o.learning_rate, o.learning_rate, warm, max(c.train.num_steps, warm + 1),
            end_value=o.min_lr_ratio * o.learning_rate)
    raise ValueError(f"optim.schedule must be 'exponential' or 'warmup_cosine', got {o.schedule!r}")


def make_optimizer(c: ml_collections.ConfigDict, steps_per_epoch: int) -> optax.GradientTransformation:
    o = c.optim
    schedule = lr_schedule(c, steps_per_epoch)
    if o.name == "adam":  # torch.optim.Adam: weight decay added to the gradient (coupled L2)
        tx = optax.chain(optax.add_decayed_weights(o.weight_decay), optax.scale_by_adam(),
                         optax.scale_by_learning_rate(schedule))
    elif o.name == "adamw":
        tx = optax.adamw(schedule, weight_decay=o.weight_decay)
    else:
        raise ValueError(f"optim.name must be 'adam' or 'adamw', got {o.name!r}")
    if o.grad_clip is not None:
        tx = optax.chain(optax.clip_by_global_norm(o.grad_clip), tx)
    return tx


def pair_losses(params, constants, pair, mc: ModelConfig, lc: ml_collections.ConfigDict):
    """Total loss and its terms for one padded pair (cloud axis [2])."""
    node_corr = (pair["target_ref_idx"], pair["target_src_idx"], pair["target_mask"])
    out, aux = GeoTransformer(mc).apply({"params": params, "constants": constants}, pair, node_corr,
                                        train=True, mutable=["aux"])
    masks = pair["masks"][-1]
    coarse = overlap_circle_loss(out["feats_c"][0], out["feats_c"][1], masks[0], masks[1], pair["gt_ref_idx"],
                                 pair["gt_src_idx"], pair["gt_overlaps"], pair["gt_mask"])
    fine = point_matching_nll(out["matching_scores"], out["ref_node_corr_knn_points"],
                              out["src_node_corr_knn_points"], out["ref_node_corr_knn_masks"],
                              out["src_node_corr_knn_masks"], pair["transform"])
    moe = moe_auxiliary_losses(aux.get("aux", {}))
    total = (lc.coarse_weight * coarse + lc.fine_weight * fine + lc.balance_weight * moe["load_balancing_loss"]
             + lc.router_z_weight * moe["router_z_loss"])
    metrics = {"loss": total, "coarse_loss": coarse, "fine_loss": fine,
               "balance_loss": moe["load_balancing_loss"], "router_z_loss": moe["router_z_loss"]}
    for k, layer in enumerate(moe["layers"]):  # per PSMoE layer: token share of each expert, drops
        metrics[f"moe{k}/dropped_fraction"] = layer["dropped_fraction"]
        for e in range(layer["expert_load"].shape[-1]):
            metrics[f"moe{k}/load_e{e}"] = layer["expert_load"][e]
    return total, metrics


MODEL_KEYS = ("points", "masks", "neighbors", "subsampling", "upsampling", "lengths", "point_to_node",
              "node_masks", "node_knn_indices", "node_knn_masks", "prior_ref_idx", "prior_src_idx",
              "prior_overlaps", "prior_mask", "anchor_masks", "transform", "target_ref_idx", "target_src_idx",
              "target_mask", "gt_ref_idx", "gt_src_idx", "gt_overlaps", "gt_mask")


def device_batch(batch: dict) -> dict:
    return {k: batch[k] for k in MODEL_KEYS if k in batch}


def make_train_step(mc: ModelConfig, c: ml_collections.ConfigDict, tx, mesh: Mesh):
    """jit(state, batch) -> (state, metrics); batch sharded over the mesh's data axis."""
    lc = c.loss

    def loss_fn(params, constants, batch):
        totals, metrics = jax.vmap(lambda p: pair_losses(params, constants, p, mc, lc))(batch)
        return jnp.mean(totals), jax.tree.map(jnp.mean, metrics)

    def step(state: TrainState, batch):
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state.constants, batch)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {**metrics, "grad_norm": optax.global_norm(grads)}
        return TrainState(state.step + 1, params, state.constants, opt_state), metrics

    replicated = NamedSharding(mesh, PartitionSpec())
    data = NamedSharding(mesh, PartitionSpec("data"))
    return jax.jit(step, in_shardings=(replicated, data), out_shardings=(replicated, replicated), donate_argnums=0)


def pipeline_config(c: ml_collections.ConfigDict) -> PipelineConfig:
    d = c.data
    return PipelineConfig(batch_size=d.batch_size, seed=c.seed, workers=d.workers, augment=d.augment,
                          rotation=d.rotation, noise=d.noise, max_gt_correspondences=d.max_gt_correspondences,
                          num_targets=d.num_targets, prior=c.prior.train_source,
                          prior_noise=(c.prior.noise_deg, c.prior.noise_trans, c.prior.noise_outlier))


def _model_signature(c) -> str:
    return json.dumps({"model": c.model.to_dict(), "pyramid": c.pyramid.to_dict()}, sort_keys=True, default=str)


def train_and_evaluate(c: ml_collections.ConfigDict, workdir: str | pathlib.Path, progress: bool = True) -> dict:
    """Train for c.train.num_steps (resuming from the latest checkpoint in workdir)."""
    check_consistency(c)
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    sig_path = workdir / "model_signature.json"
    if sig_path.exists() and sig_path.read_text() != _model_signature(c):
        raise IncompatibleCheckpointError(
            f"{workdir} holds a run with another model/pyramid configuration; use a new --workdir")
    sig_path.write_text(_model_signature(c))
    (workdir / "config.json").write_text(c.to_json_best_effort(indent=1))

    mc, pyr, rule = model_config(c), pyramid_config(c), bucket_rule(c)
    source = make_source(c)
    pc = pipeline_config(c)
    devices = jax.devices()
    if pc.batch_size % len(devices):
        raise ValueError(f"data.batch_size {pc.batch_size} must be a multiple of the {len(devices)} devices")
    mesh = Mesh(np.array(devices), ("data",))
    dataset = make_dataset(source, pyr, rule, pc, prior_config(c), train=True)
    it = iter(dataset)
    steps_per_epoch = c.optim.steps_per_epoch or math.ceil(len(source) / pc.batch_size)
    tx = make_optimizer(c, steps_per_epoch)

    first = next(it)
    variables = init_variables(mc, first, seed=c.seed)
    state = TrainState(jnp.zeros((), jnp.int32), variables["params"], variables.get("constants", {}),
                       tx.init(variables["params"]))
    manager = ocp.CheckpointManager(
        workdir / "checkpoints",
        options=ocp.CheckpointManagerOptions(max_to_keep=c.train.max_to_keep, save_interval_steps=1),
    )
    latest = manager.latest_step()
    if latest is not None:
        restored = manager.restore(latest, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(jax.tree.map(np.asarray, state)), data=ocp.args.JsonRestore()))
        state = restored["state"]
        it = iter(dataset)
        it.set_state(restored["data"])
        first = None
    # commit the state to the mesh up front, so step 2 sees the same input signature as step 1
    state = jax.device_put(state, NamedSharding(mesh, PartitionSpec()))
    train_step = make_train_step(mc, c, tx, mesh)
    schedule = lr_schedule(c, steps_per_epoch)
    log_path = workdir / "metrics.jsonl"
    writer = None
    if c.train.tensorboard:
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(str(workdir / "tensorboard"))
    num_steps = c.train.num_steps
    start = int(state.step)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_steps, initial=start, desc="train", unit="step", dynamic_ncols=True)
    history = []
    t0 = time.perf_counter()
    stopped_early = False

    def save(step_):
        manager.save(step_, args=ocp.args.Composite(
            state=ocp.args.StandardSave(jax.tree.map(np.asarray, state)), data=ocp.args.JsonSave(it.get_state())),
            force=True)
        manager.wait_until_finished()

    try:
        for step in range(start, num_steps):
            batch = first if first is not None else next(it)
            first = None
            state, metrics = train_step(state, device_batch(batch))
            metrics = {k: float(v) for k, v in metrics.items()}
            if not math.isfinite(metrics["loss"]):
                bad = {"step": step + 1, "batch_index": np.asarray(batch["index"]).tolist(), "metrics": metrics}
                (workdir / "nan_batch.json").write_text(json.dumps(bad))
                raise FloatingPointError(f"non-finite loss at step {step + 1} (batch {bad['batch_index']}); "
                                         f"the last good checkpoint is kept in {workdir / 'checkpoints'}")
            row = {"step": step + 1, **metrics, "lr": float(schedule(step)),
                   "steps_per_s": (step + 1 - start) / (time.perf_counter() - t0)}
            history.append(row)
            if (step + 1) % c.train.log_every == 0 or step + 1 == num_steps:
                with open(log_path, "a") as f:
                    f.write(json.dumps(row) + "\n")
                if writer is not None:
                    for k, v in row.items():
                        if k != "step":
                            writer.add_scalar(f"train/{k}", v, step + 1)
                    writer.flush()
            elapsed = time.perf_counter() - t0
            out_of_time = c.train.max_seconds is not None and elapsed > c.train.max_seconds
            if (step + 1) % c.train.ckpt_every == 0 or step + 1 == num_steps or out_of_time:
                save(step + 1)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{metrics['loss']:.4f}")
            if out_of_time:
                stopped_early = True
                break
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        manager.wait_until_finished()
        manager.close()
    return {"state": state, "history": history, "stopped_early": stopped_early}
