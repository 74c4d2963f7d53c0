"""Training: optax optimiser, jitted (data-parallel) train step, orbax checkpoints, resume, periodic
validation with the best checkpoint kept.

`train_and_evaluate(config, workdir)` is what `python -m psreg_jax.train` calls. The fine stage
is trained on ground-truth node correspondences (sampled targets), as the reference does.
Several processes (`psreg_jax.distributed.initialize`) train one model on a global mesh: each
loads its share of every batch, only process 0 writes metrics, TensorBoard and config files,
orbax writes the checkpoints together with every process's iterator state.
Metrics stay on the device between log points: they are fetched every `train.log_every` steps
(and before every checkpoint, so a non-finite step is never saved).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import pathlib
import signal
import threading
import time
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from psreg_jax import distributed
from psreg_jax.api import load_prior_model
from psreg_jax.batch import LoadedBatch, PairBatch
from psreg_jax.compile_cache import CompileTimer
from psreg_jax.config import Config, translate
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.data.subsets import pair_subset
from psreg_jax.distributed import BATCH_AXES
from psreg_jax.geometry.pyramid import repad_batch
from psreg_jax.inference import forward_pair, init_variables
from psreg_jax.losses import registration_losses
from psreg_jax.metrics import rmse_under, rotation_error_deg, translation_error


class IncompatibleCheckpointError(ValueError):
    """The workdir holds a run of another configuration."""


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
    from psreg_jax.model.geotransformer import GeoTransformer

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


def _model_signature(cfg: Config) -> str:
    s = cfg.surface()
    return json.dumps({"model": s.model.to_dict(), "pyramid": s.pyramid.to_dict()}, sort_keys=True, default=str)


def _is_writer() -> bool:
    """Process 0 writes the workdir's files (metrics, TensorBoard, config); orbax coordinates the rest."""
    return jax.process_index() == 0


def _same_model(signature: str, cfg: Config) -> bool:
    """Whether a stored signature describes cfg's model (compared typed, so a signature written by
    an earlier version with the old duplicate geometry names still matches)."""
    if signature == _model_signature(cfg):
        return True
    from psreg_jax.config import config_from_json

    try:
        old = translate(config_from_json(signature, base=cfg.surface()))
    except (ValueError, TypeError):
        return False
    return old.model.network().replace(dtype=cfg.model.dtype) == cfg.model.network() and old.bucket == cfg.bucket


class WorkdirBusyError(ValueError):
    """Another training process holds the workdir."""


class WorkdirLock:
    """An exclusive lock on WORKDIR/train.lock (flock, held while the training runs; the file holds
    the holder's pid and host). The kernel drops the lock of a process that dies, so a lock left by
    a killed run is simply taken over. Taken by process 0 of a multi-process run only."""

    def __init__(self, workdir: pathlib.Path):
        self.path, self._file = workdir / "train.lock", None

    def acquire(self) -> "WorkdirLock":
        import fcntl
        import os
        import socket

        f = open(self.path, "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            f.close()
            raise WorkdirBusyError(f"{self.path.parent} is in use by a running training ({holder}); wait for it, "
                                   f"stop it, or use another --workdir") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def prepare_workdir(cfg: Config, workdir) -> pathlib.Path:
    """Create the workdir, refuse one that holds another model, write config.json."""
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    sig_path = workdir / "model_signature.json"
    if sig_path.exists() and not _same_model(sig_path.read_text(), cfg):
        raise IncompatibleCheckpointError(
            f"{workdir} holds a run with another model/pyramid configuration; use a new --workdir")
    if _is_writer():  # atomically: the other processes may be reading the signature right now
        for path, text in ((sig_path, _model_signature(cfg)), (workdir / "config.json",
                                                               cfg.surface().to_json_best_effort(indent=1))):
            tmp = path.with_suffix(".tmp")
            tmp.write_text(text)
            tmp.replace(path)
    return workdir


def data_mesh(batch_size: int, expert_parallel: int = 1, num_experts: int | None = None) -> Mesh:
    """The training mesh (axes data, expert) over every device of every process."""
    return distributed.training_mesh(batch_size, expert_parallel, num_experts)


class Checkpoints:
    """The run's orbax checkpoints (state + every process's grain iterator state) and the best one
    by a validation figure (`metric`, lower is better; best.json says which). The state is saved as the global (possibly expert-sharded) arrays it is,
    each process writing its shards; restore places it on `shardings`."""

    def __init__(self, workdir: pathlib.Path, max_to_keep: int, metric: str = "loss"):
        opts = lambda n: ocp.CheckpointManagerOptions(max_to_keep=n, save_interval_steps=1)  # noqa: E731
        self.workdir, self.metric = workdir, metric
        self.manager = ocp.CheckpointManager(workdir / "checkpoints", options=opts(max_to_keep))
        self.best = ocp.CheckpointManager(workdir / "best", options=opts(1))
        best_json = workdir / "best.json"
        best = json.loads(best_json.read_text()) if best_json.is_file() else {}
        # a best chosen by another figure (or a file from before best_metric, keyed val_loss) is not
        # comparable: the next validation replaces it
        self.best_value = best.get("value", math.inf) if best.get("metric", "loss") == metric and \
            "value" in best else (best["val_loss"] if metric == "loss" and "val_loss" in best else math.inf)

    def latest_step(self) -> int | None:
        self.manager.wait_until_finished()
        return self.manager.latest_step()

    def _set_aside(self, step: int, err: Exception) -> None:
        """A checkpoint that cannot be read (truncated, corrupted) moves to checkpoints_damaged/<step>
        with one line; the run goes on from the one before it."""
        damaged = self.workdir / "checkpoints_damaged"
        if _is_writer():
            damaged.mkdir(exist_ok=True)
            target = damaged / str(step)
            if target.exists():
                import shutil

                shutil.rmtree(target)
            (self.workdir / "checkpoints" / str(step)).rename(target)
            detail = " ".join(str(err).split())[:160]
            print(f"train: checkpoint {step} is unreadable ({type(err).__name__}: {detail}); moved to {target}, "
                  f"resuming from the one before it", flush=True)
        distributed.synchronize(f"damaged checkpoint {step}")
        self.manager.reload()

    def abstract_state(self, tx) -> TrainState | None:
        """The latest readable checkpoint's TrainState as ShapeDtypeStructs, read from its metadata
        (params and constants as stored, the optimizer state's structure from tx): a resumed run
        needs no model init (its trace and compile were ~6 s of the restart at the demo size).
        None: no checkpoint."""
        while (latest := self.latest_step()) is not None:
            try:
                return self._abstract_state(tx, latest)
            except Exception as err:  # noqa: BLE001 - orbax / tensorstore raise many types for damaged files
                self._set_aside(latest, err)
        return None

    def _abstract_state(self, tx, latest: int) -> TrainState:
        from etils import epath

        tree = ocp.StandardCheckpointHandler().metadata(epath.Path(self.manager.directory) / str(latest) / "state")
        tree = getattr(tree, "tree", tree)
        sds = lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype)  # noqa: E731
        is_meta = lambda m: hasattr(m, "shape") and hasattr(m, "dtype")  # noqa: E731
        params = jax.tree.map(sds, dict(tree["params"]), is_leaf=is_meta)
        constants = jax.tree.map(sds, dict(tree.get("constants") or {}), is_leaf=is_meta)
        return TrainState(jax.ShapeDtypeStruct((), jnp.int32), params, constants, jax.eval_shape(tx.init, params))

    def restore(self, state: TrainState, shardings=None):
        """(state, this process's iterator state, step) of the latest readable checkpoint, or None.
        `state`: arrays or ShapeDtypeStructs of the expected structure."""
        while (latest := self.latest_step()) is not None:
            try:
                return self._restore(state, shardings, latest)
            except IncompatibleCheckpointError:
                raise
            except Exception as err:  # noqa: BLE001 - damaged files fail in many ways
                self._set_aside(latest, err)
        return None

    def _restore(self, state: TrainState, shardings, latest: int):
        if shardings is None:
            target = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), state)
        else:
            target = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=s),
                                  state, shardings)
        restored = self.manager.restore(latest, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target), data=ocp.args.JsonRestore()))
        return restored["state"], _own_iterator_state(restored["data"], latest), latest

    @staticmethod
    def _args(state, iterator_state):
        # a copy the next step cannot donate; host numpy on one process, global arrays on several
        if jax.process_count() == 1:
            copy = jax.tree.map(np.array, state)
        else:
            copy = jax.jit(lambda t: jax.tree.map(jnp.copy, t))(state)
        return ocp.args.Composite(state=ocp.args.StandardSave(copy),
                                  data=ocp.args.JsonSave({"processes": distributed.allgather_json(iterator_state)}))

    def save(self, step: int, state: TrainState, iterator_state) -> None:
        """Asynchronous: returns once the state is copied to the host; orbax writes it in the
        background (atomically: a killed write leaves the previous checkpoint the latest)."""
        self.manager.save(step, args=self._args(state, iterator_state), force=True)

    def offer_best(self, step: int, state: TrainState, iterator_state, row: dict) -> bool:
        """Keep this state as the best if its validation row's `metric` beats the best so far."""
        value = row[self.metric]
        if not value < self.best_value:
            return False
        self.best.save(step, args=self._args(state, iterator_state), force=True)
        self.best.wait_until_finished()
        self.best_value = value
        if _is_writer():
            (self.workdir / "best.json").write_text(json.dumps({"step": step, "metric": self.metric, "value": value,
                                                                "val_loss": row["loss"]}))
        return True

    def close(self) -> None:
        for m in (self.manager, self.best):
            m.wait_until_finished()
            m.close()


def _own_iterator_state(data: dict, step: int) -> dict:
    """This process's entry of a checkpoint's iterator states (older checkpoints: one bare state)."""
    if "processes" not in data:
        states = [data]
    else:
        states = data["processes"]
    if len(states) != jax.process_count():
        raise IncompatibleCheckpointError(
            f"checkpoint {step} was written by {len(states)} process(es); resume it with --num_processes "
            f"{len(states)} (the data shards would differ)")
    return states[jax.process_index()]


class MetricLog:
    """metrics.jsonl (train) / metrics_val.jsonl (validation) and TensorBoard scalars train/*, val/*."""

    def __init__(self, workdir: pathlib.Path, tensorboard: bool):
        self.workdir = workdir
        self.writer = None
        self.enabled = _is_writer()
        if tensorboard and self.enabled:
            from tensorboardX import SummaryWriter

            self.writer = SummaryWriter(str(workdir / "tensorboard"))

    def write(self, rows: list[dict], prefix: str = "train") -> None:
        if not rows or not self.enabled:
            return
        name = "metrics.jsonl" if prefix == "train" else f"metrics_{prefix}.jsonl"
        with open(self.workdir / name, "a") as f:
            for row in rows:
                f.write(json.dumps(row) + "\n")
        if self.writer is not None:
            for row in rows:
                for k, v in row.items():
                    if k != "step":
                        self.writer.add_scalar(f"{prefix}/{k}", v, row["step"])
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


class SubsetPairs:
    """`n` pairs of a source drawn per scene (`data.subsets.pair_subset`; all of it when n >= its
    length), so that a validation subset spans the split's scenes rather than the first one."""

    def __init__(self, source, n: int):
        self.source = source
        self.indices = pair_subset(source, n)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        return self.source[int(self.indices[i])]


class Validator:
    """Periodic validation on train.eval_pairs pairs of data.val_split drawn per scene
    (preprocessed once); RR counts the pairs whose source RMSE under T_gt^-1 T_est is below
    eval.rr_rmse."""

    def __init__(self, cfg: Config, mesh: Mesh | None = None):
        source = SubsetPairs(make_source(cfg, cfg.data.val_split, train=False), cfg.train.eval_pairs)
        n = len(source)
        if n == 0:
            raise ValueError(f"data.val_split {cfg.data.val_split!r} has no pairs to validate on")
        one = dataclass_replace(cfg, batch_size=1)
        self.batches = list(itertools.islice(make_dataset(source, one, train=False, load_prior_model=load_prior_model), n))
        self.gts = [np.asarray(b.batch.targets.transform[0], np.float64) for b in self.batches]
        pyr = [b.batch.pyramid for b in self.batches]  # the source cloud of each pair (cloud axis 1)
        self.sources = [np.asarray(p.points[0][0, 1], np.float64)[np.asarray(p.masks[0][0, 1])] for p in pyr]
        self.rr_rmse = cfg.eval.rr_rmse
        self.step_fn = make_eval_step(one, mesh)
        self.mesh = mesh

    def __call__(self, state: TrainState, step: int) -> dict:
        losses, rre, rte, registered = [], [], [], []
        for lb, gt, src in zip(self.batches, self.gts, self.sources):
            batch = lb.batch
            if jax.process_count() > 1:  # every process validates the same pairs: replicated global arrays
                batch = put_state(batch, NamedSharding(self.mesh, PartitionSpec()))
            metrics, t = self.step_fn(state, batch)
            losses.append({k: float(v[0]) for k, v in metrics.items()})
            t = np.asarray(t[0], np.float64)
            rre.append(rotation_error_deg(t[:3, :3], gt[:3, :3]))
            rte.append(translation_error(t[:3, 3], gt[:3, 3]))
            registered.append(rmse_under(t, gt, src) < self.rr_rmse)
        row = {k: float(np.mean([m[k] for m in losses])) for k in losses[0]}
        rr = float(np.mean(registered))
        return {"step": step, **row, "rre_median": float(np.median(rre)), "rte_median": float(np.median(rte)),
                "rr": rr, "rr_error": 1.0 - rr, "pairs": len(losses)}


def dataclass_replace(cfg: Config, **data) -> Config:
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **data))


def _fetch(pending: list) -> list[dict]:
    """Device metrics of the steps since the last fetch -> host rows (one transfer)."""
    if not pending:
        return []
    host = jax.device_get([m for _, m, _ in pending])
    return [{"step": step, **{k: float(v) for k, v in m.items()}, "lr": lr} for (step, _, lr), m in zip(pending, host)]


def _check_finite(rows: list[dict], indices: dict, workdir: pathlib.Path) -> None:
    for row in rows:
        if not math.isfinite(row["loss"]):
            bad = {"step": row["step"], "batch_index": indices[row["step"]], "metrics": row}
            if _is_writer():
                (workdir / "nan_batch.json").write_text(json.dumps(bad))
            raise FloatingPointError(f"non-finite loss at step {row['step']} (batch {bad['batch_index']}); "
                                     f"the last good checkpoint is kept in {workdir / 'checkpoints'}")


def pretrained_variables(source: str, expected: dict, partial: bool = False) -> tuple[dict, dict]:
    """The variables of `source` (a shipped model's name, an export file or a workdir) in place of
    `expected` (same tree and shapes: CheckpointError otherwise), as float32 host arrays; with
    `partial`, only the parameters whose path and shape both share, the rest as in `expected`.
    Returns (variables, report {copied, fresh, ignored: [paths], copied_fraction})."""
    from psreg_jax.checkpoints import CheckpointError, check_compatible, load_model
    from psreg_jax.shipped import SHIPPED_MODELS, shipped_model_path

    path = shipped_model_path(source) if source in SHIPPED_MODELS else pathlib.Path(source)
    if not path.exists():
        raise CheckpointError(f"train.init_from: {path} not found (a shipped model name: "
                              f"{', '.join(SHIPPED_MODELS)}; an export file; or a workdir)")
    variables, _, _ = load_model(path)
    keystr = jax.tree_util.keystr
    if not partial:
        check_compatible({"params": variables["params"]}, {"params": expected["params"]}, f"train.init_from {source}")
    got = {keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(variables["params"])[0]}
    want, treedef = jax.tree_util.tree_flatten_with_path(expected["params"])
    leaves, copied, fresh, size, total = [], [], [], 0, 0
    for k, e in want:
        name, v = keystr(k), got.get(keystr(k))
        total += int(np.size(e))
        if v is not None and np.shape(v) == np.shape(e):
            leaves.append(np.asarray(v, np.asarray(e).dtype))
            copied.append(name)
            size += int(np.size(e))
        else:
            leaves.append(e)
            fresh.append(name)
    if not copied:
        raise CheckpointError(f"train.init_from {source} shares no parameter (path and shape) with this model")
    out = dict(expected)
    out["params"] = jax.tree_util.tree_unflatten(treedef, leaves)
    ignored = sorted(set(got) - set(copied))
    return out, {"source": str(path), "copied": copied, "fresh": fresh, "ignored": ignored,
                 "copied_fraction": size / max(total, 1)}


def initial_state(cfg: Config, first: LoadedBatch, tx, workdir: pathlib.Path | None = None) -> TrainState:
    """Step 0: fresh variables, or train.init_from's (a fine-tuning start; the optimizer is new;
    with train.init_from_partial, what was copied goes to WORKDIR/init_from.json)."""
    variables = init_variables(cfg.model, first.batch, seed=cfg.seed)
    if cfg.train.init_from:
        variables, report = pretrained_variables(cfg.train.init_from, variables, cfg.train.init_from_partial)
        if cfg.train.init_from_partial and _is_writer():
            print(f"train.init_from {cfg.train.init_from}: {len(report['copied'])} parameter arrays copied "
                  f"({100 * report['copied_fraction']:.1f} % of the parameters), {len(report['fresh'])} fresh, "
                  f"{len(report['ignored'])} of the source unused", flush=True)
            if workdir is not None:
                (workdir / "init_from.json").write_text(json.dumps(report, indent=1))
    # jitted: eagerly, each optimizer-state leaf would be a small compile of its own
    return TrainState(jnp.zeros((), jnp.int32), variables["params"], variables.get("constants", {}),
                      jax.jit(tx.init)(variables["params"]))


def put_state(state: TrainState, shardings) -> TrainState:
    """Host (or local) state -> global arrays on `shardings` (identical values on every process)."""
    if jax.process_count() == 1:
        return jax.device_put(state, shardings)
    host = jax.tree.map(np.asarray, state)
    if isinstance(shardings, NamedSharding):
        shardings = jax.tree.map(lambda _: shardings, host)
    return jax.tree.map(lambda x, s: jax.make_array_from_callback(x.shape, s, lambda idx: x[idx]), host, shardings)


class DeviceBatches:
    """This process's LoadedBatches -> global PairBatches on the mesh. Several processes first
    agree on the batch's shape (the bucket of the largest pair anywhere; `repad_batch`), and on
    the host facts (safeguard replacements) of the whole global batch."""

    def __init__(self, cfg: Config, mesh: Mesh):
        self.cfg, self.sharding = cfg, distributed.batch_sharding(mesh)

    def __call__(self, loaded: LoadedBatch) -> tuple[PairBatch, float | None]:
        replaced = loaded.prior_replaced
        if jax.process_count() == 1:
            return loaded.batch, None if replaced is None else float(np.mean(replaced))
        lengths = np.asarray(loaded.batch.pyramid.lengths)
        local = np.concatenate([lengths.reshape(-1, lengths.shape[-1]).max(axis=0),
                                [0 if replaced is None else int(np.sum(replaced)), len(loaded.index)]])
        gathered = distributed.host_allgather(local.astype(np.int64))
        sizes = self.cfg.bucket.sizes(gathered[:, :-2].max(axis=0).tolist())
        batch = repad_batch(loaded.batch, sizes, self.cfg.pyramid.fine_stage)
        rate = None if replaced is None else float(gathered[:, -2].sum() / gathered[:, -1].sum())
        return distributed.global_batch(batch, self.sharding), rate


def _exports_step(cfg: Config) -> bool:
    return cfg.train.export_step and jax.process_count() == 1 and jax.device_count() == 1


def _step_salt(cfg: Config, with_computation: bool = True) -> str:
    """The resolved config as far as it shapes the train step's program (the exported step's salt);
    with_computation: with what the computation fields resolved to here (kernels, their build)."""
    surface = cfg.surface()
    salt = {k: v for k, v in json.loads(surface.to_json_best_effort()).items() if k not in ("train", "compile_cache")}
    salt["train.num_steps"] = cfg.train.num_steps  # the schedule's length is part of the program
    from psreg_jax.exported_step import resolved_computation

    if with_computation:
        salt["computation"] = resolved_computation(cfg.model)  # "auto" is not a program: what it became is
    for key in ("read_threads", "prefetch"):  # how batches are read is not (salts stay those of older workdirs)
        salt["data"].pop(key, None)
    return json.dumps(salt, sort_keys=True, default=str)


def _train_step(cfg: Config, tx, mesh: Mesh, state: TrainState, workdir: pathlib.Path, prewarmer=None):
    """The jitted step; on one device (train.export_step) wrapped so that each input shape's program
    is traced once per workdir and deserialised by later runs (loaded ahead by `prewarmer`)."""
    step = make_train_step(cfg, tx, mesh, state)
    if not _exports_step(cfg):
        return step
    from psreg_jax.exported_step import ExportedStep, resolved_computation, stale_reason

    salt, base, computation = _step_salt(cfg), _step_salt(cfg, False), resolved_computation(cfg.model)
    if _is_writer():
        reason = stale_reason(workdir / "compiled", salt, base, computation)
        if reason:
            print(f"train: {reason}", flush=True)
    return ExportedStep(step, workdir / "compiled", salt, prewarmer, computation, base)


def train_and_evaluate(config, workdir: str | pathlib.Path, progress: bool = True) -> dict:
    """Train for train.num_steps (resuming from the latest checkpoint in workdir), validating every
    train.eval_every steps when set. `config`: a surface ConfigDict or a typed Config. Under
    jax.distributed every process calls it with the same config and (shared) workdir."""
    cfg = translate(config)
    t_start = time.perf_counter()
    mesh = data_mesh(cfg.data.batch_size, cfg.mesh.expert_parallel, cfg.model.moe.num_experts)
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    lock = WorkdirLock(workdir).acquire() if _is_writer() else None
    try:
        return _locked_train(cfg, workdir, progress, t_start, mesh)
    finally:
        if lock is not None:
            lock.release()


def _locked_train(cfg: Config, workdir: pathlib.Path, progress: bool, t_start: float, mesh: Mesh) -> dict:
    workdir = prepare_workdir(cfg, workdir)
    prewarmer = None
    if _exports_step(cfg) and cfg.train.prewarm_step and (workdir / "compiled").is_dir():
        # a resumed run: XLA loads its compiled steps while the state is restored and data read
        from psreg_jax.exported_step import StepPrewarmer

        prewarmer = StepPrewarmer(workdir / "compiled", _step_salt(cfg))
    try:
        return _train_and_evaluate(cfg, workdir, progress, t_start, mesh, prewarmer)
    finally:
        if prewarmer is not None:
            prewarmer.close()


def _train_and_evaluate(cfg: Config, workdir: pathlib.Path, progress: bool, t_start: float, mesh: Mesh,
                        prewarmer) -> dict:
    source = make_source(cfg)
    dataset = make_dataset(source, cfg, train=True, shard=(jax.process_index(), jax.process_count()),
                           load_prior_model=load_prior_model)
    steps_per_epoch = cfg.optim.steps_per_epoch or math.ceil(len(source) / cfg.data.batch_size)
    tx = make_optimizer(cfg, steps_per_epoch)
    it = iter(dataset)
    distributed.synchronize("checkpoints")  # orbax's first collective comes next
    ckpt = Checkpoints(workdir, cfg.train.max_to_keep, cfg.train.best_metric)
    state = ckpt.abstract_state(tx)  # resuming: the structure from the checkpoint, no model init
    first = None
    if state is None:
        first = next(it)
        state = initial_state(cfg, first, tx, workdir)
    shardings = distributed.state_shardings(state, mesh)
    restored = ckpt.restore(state, shardings)
    if restored is not None:
        state, data_state, latest = restored
        it = iter(dataset)
        it.set_state(data_state)
        first = None
        if _is_writer():
            print(f"resumed from step {latest} ({workdir})", flush=True)
    # commit the state to the mesh up front, so step 2 sees the same input signature as step 1
    state = put_state(state, shardings)
    step = _train_step(cfg, tx, mesh, state, workdir, prewarmer)
    loop = _Loop(cfg, workdir, step, lr_schedule(cfg, steps_per_epoch), ckpt,
                 MetricLog(workdir, cfg.train.tensorboard), Validator(cfg, mesh) if cfg.train.eval_every else None,
                 DeviceBatches(cfg, mesh))
    loop.t_start = t_start
    try:
        with loop.stop:
            return loop.run(state, it, first, progress and _is_writer())
    finally:
        loop.close()


class StopRequest:
    """SIGTERM or Ctrl-C asks the loop to save a checkpoint after the current step and stop (rerun
    the command to resume); a second one stops at once. One process only: under jax.distributed a
    lone process leaving would hang the others' collectives, so the default handlers stay."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signal: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread() and jax.process_count() == 1:
            for sig in self.SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signal is not None:  # the second request: no more waiting
            self.__exit__()
            raise KeyboardInterrupt
        self.signal = signum
        print(f"\n{signal.Signals(signum).name}: saving a checkpoint after this step, then stopping "
              "(again to stop at once)", flush=True)

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}


class _Loop:
    """The step loop: run steps, fetch metrics at log points, checkpoint, validate, stop on time."""

    def __init__(self, cfg: Config, workdir, train_step, schedule, ckpt: Checkpoints, log: MetricLog, validator,
                 device_batches):
        self.cfg, self.workdir, self.train_step, self.schedule = cfg, workdir, train_step, schedule
        self.ckpt, self.log, self.validator, self.device_batches = ckpt, log, validator, device_batches
        self.history: list[dict] = []
        self.validations: list[dict] = []
        self.t_start = time.perf_counter()
        self.stop = StopRequest()

    def _first_step_done(self, metrics, t_data: float) -> None:
        """Say how long the run took to its first step (from the start and from its first batch being
        ready), and whether it compiled or loaded."""
        from psreg_jax.compile_cache import CacheStats

        jax.block_until_ready(metrics)
        if not _is_writer():
            return
        now = time.perf_counter()
        ahead = getattr(self.train_step, "prewarmed", 0)
        print(f"first step {now - self.t_start:.1f} s after start, {now - t_data:.1f} s after its batch was "
              f"ready (compile cache: {CacheStats.hits} hits, {CacheStats.misses} misses"
              f"{'; step program loaded ahead' if ahead else ''})", flush=True)

    def _flush(self, pending: list, indices: dict, start: int, t0: float) -> None:
        rows = _fetch(pending)
        pending.clear()
        _check_finite(rows, indices, self.workdir)
        for row in rows:
            row["steps_per_s"] = (row["step"] - start) / max(time.perf_counter() - t0, 1e-9)
        self.history += rows
        every = self.cfg.train.log_every
        self.log.write([r for r in rows if r["step"] % every == 0 or r["step"] == self.cfg.train.num_steps])

    def run(self, state: TrainState, it, first, progress: bool) -> dict:
        tc = self.cfg.train
        start, num_steps = int(state.step), tc.num_steps
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=num_steps, initial=start, desc="train", unit="step", dynamic_ncols=True)
        pending, indices, t0, stopped_early = [], {}, time.perf_counter(), False
        compiles = CompileTimer().__enter__() if tc.max_seconds_excludes_compile else None
        try:
            for step in range(start + 1, num_steps + 1):
                loaded = first if first is not None else next(it)
                first = None
                batch, replaced = self.device_batches(loaded)
                t_data = time.perf_counter() if step == start + 1 else None
                if step == start + 1 and jax.process_count() > 1:
                    # compile first (the jit call below reuses it), then meet: see distributed.synchronize
                    self.train_step.lower(state, batch).compile()
                    distributed.synchronize("first step", self.device_batches.sharding.mesh)
                state, metrics = self.train_step(state, batch)
                if step == start + 1:
                    self._first_step_done(metrics, t_data)
                if replaced is not None and self.cfg.prior.train_source != "none":
                    # a host fact: the share of this batch whose prior PEAL's safeguard replaced by the truth
                    metrics = {**metrics, "prior_safeguard_rate": replaced}
                pending.append((step, metrics, float(self.schedule(step - 1))))
                indices[step] = np.asarray(loaded.index).tolist()
                held_up = 0.0 if compiles is None else (
                    compiles.seconds + getattr(self.train_step, "prewarm_wait_seconds", 0.0))
                spent = time.perf_counter() - t0 - held_up
                out_of_time = (tc.max_seconds is not None and spent > tc.max_seconds) or self.stop.signal is not None
                save = step % tc.ckpt_every == 0 or step == num_steps or out_of_time
                validate = self.validator is not None and (step % tc.eval_every == 0 or step == num_steps)
                if step % tc.log_every == 0 or save or validate:
                    self._flush(pending, indices, start, t0)
                    if bar is not None:
                        bar.set_postfix(loss=f"{self.history[-1]['loss']:.4f}")
                if save:
                    self.ckpt.save(step, state, it.get_state())
                if validate:
                    self._validate(state, step, it)
                if bar is not None:
                    bar.update(1)
                if out_of_time:
                    stopped_early = True
                    if self.stop.signal is not None and _is_writer():
                        print(f"stopped at step {step} (checkpoint saved in {self.workdir}); rerun the same "
                              "command to resume", flush=True)
                    break
        finally:
            if bar is not None:
                bar.close()
            if compiles is not None:
                compiles.__exit__(None, None, None)
        return {"state": state, "history": self.history, "validations": self.validations,
                "stopped_early": stopped_early, "compile_s": None if compiles is None else compiles.seconds}

    def _validate(self, state: TrainState, step: int, it) -> None:
        row = self.validator(state, step)
        row["best"] = self.ckpt.offer_best(step, state, it.get_state(), row)
        self.validations.append(row)
        self.log.write([row], prefix="val")

    def close(self) -> None:
        self.log.close()
        self.ckpt.close()
