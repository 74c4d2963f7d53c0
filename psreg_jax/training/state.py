"""The training state on disk and on the devices: orbax checkpoints (latest, best, the iterator
states), the initial state (fresh, or from pretrained weights) and its placement."""

from __future__ import annotations

import json
import math
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from etils import epath
from jax.sharding import NamedSharding

from psreg_jax.batch import LoadedBatch
from psreg_jax.checkpoints import CheckpointError, check_compatible, load_model
from psreg_jax.config import Config
from psreg_jax.registration.inference import init_variables
from psreg_jax.registration.shipped import SHIPPED_MODELS, shipped_model_path
from psreg_jax.runtime import distributed
from psreg_jax.training.step import TrainState
from psreg_jax.training.workdir import IncompatibleCheckpointError, is_writer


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
        if is_writer():
            damaged.mkdir(exist_ok=True)
            target = damaged / str(step)
            if target.exists():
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
        if is_writer():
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


# a MoE expert parameter [E, ...] -> the dense FFN parameter it is upcycled from, and whether it is
# scaled by E (the output side: y = p_e E_e(x) with p_e ~ 1/E for a fresh router)
UPCYCLE_FROM = {"['moe']['w1']": ("['expand']['kernel']", False), "['moe']['b1']": ("['expand']['bias']", False),
                "['moe']['w2']": ("['squeeze']['kernel']", True), "['moe']['b2']": ("['squeeze']['bias']", True)}


def upcycled(name: str, expected, got: dict):
    """The value of MoE expert parameter `name` (shape [E, ...]) tiled from the dense FFN of the
    same layer in `got`, or None when `name` is no expert parameter or `got` has no such FFN."""
    for suffix, (dense, scaled) in UPCYCLE_FROM.items():
        if name.endswith(suffix):
            v = got.get(name[: -len(suffix)] + dense)
            e = np.shape(expected)[0]
            if v is None or np.shape(v) != np.shape(expected)[1:]:
                return None
            v = np.asarray(v, np.asarray(expected).dtype) * (e if scaled else 1)
            return np.ascontiguousarray(np.broadcast_to(v, np.shape(expected)))
    return None


def pretrained_variables(source: str, expected: dict, partial: bool = False,
                         upcycle: bool = False) -> tuple[dict, dict]:
    """The variables of `source` (a shipped model's name, an export file or a workdir) in place of
    `expected` (same tree and shapes: CheckpointError otherwise), as float32 host arrays; with
    `partial`, only the parameters whose path and shape both share, the rest as in `expected`;
    with `upcycle` too, MoE experts copied from the dense FFN `source` has in their place.
    Returns (variables, report {copied, upcycled, fresh, ignored: [paths], copied_fraction})."""
    if upcycle and not partial:
        raise CheckpointError("train.init_upcycle needs train.init_from_partial (the MoE and the FFN differ in shape)")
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
    leaves, copied, grown, fresh, size, total = [], [], [], [], 0, 0
    for k, e in want:
        name, v = keystr(k), got.get(keystr(k))
        total += int(np.size(e))
        up = upcycled(name, e, got) if upcycle and partial else None
        if v is not None and np.shape(v) == np.shape(e):
            leaves.append(np.asarray(v, np.asarray(e).dtype))
            copied.append(name)
            size += int(np.size(e))
        elif up is not None:
            leaves.append(up)
            grown.append(name)
            size += int(np.size(e))
        else:
            leaves.append(e)
            fresh.append(name)
    if not copied:
        raise CheckpointError(f"train.init_from {source} shares no parameter (path and shape) with this model")
    out = dict(expected)
    out["params"] = jax.tree_util.tree_unflatten(treedef, leaves)
    used = set(copied) | {n[: -len(sfx)] + UPCYCLE_FROM[sfx][0] for n in grown for sfx in UPCYCLE_FROM if n.endswith(sfx)}
    ignored = sorted(set(got) - used)
    return out, {"source": str(path), "copied": copied, "upcycled": grown, "fresh": fresh, "ignored": ignored,
                 "copied_fraction": size / max(total, 1)}


def initial_state(cfg: Config, first: LoadedBatch, tx, workdir: pathlib.Path | None = None) -> TrainState:
    """Step 0: fresh variables, or train.init_from's (a fine-tuning start; the optimizer is new;
    with train.init_from_partial, what was copied goes to WORKDIR/init_from.json)."""
    variables = init_variables(cfg.model, first.batch, seed=cfg.seed)
    if cfg.train.init_from:
        variables, report = pretrained_variables(cfg.train.init_from, variables, cfg.train.init_from_partial,
                                                 cfg.train.init_upcycle)
        if cfg.train.init_from_partial and is_writer():
            print(f"train.init_from {cfg.train.init_from}: {len(report['copied'])} parameter arrays copied, "
                  f"{len(report['upcycled'])} upcycled "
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
