"""The training loop: device batches, the step program (exported and reloaded), stopping on a
signal or a time budget, checkpoints and validation on schedule."""

from __future__ import annotations

import json
import math
import pathlib
import signal
import threading
import time

import jax
import numpy as np
from jax.sharding import Mesh
from tqdm.auto import tqdm

from psreg_jax.batch import LoadedBatch, PairBatch
from psreg_jax.config import Config, translate
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.geometry.pyramid import repad_batch
from psreg_jax.registration.api import load_prior_model
from psreg_jax.runtime import distributed
from psreg_jax.runtime.compile_cache import CacheStats, CompileTimer
from psreg_jax.training.exported_step import ExportedStep, StepPrewarmer, resolved_computation, stale_reason
from psreg_jax.training.metric_log import MetricLog
from psreg_jax.training.state import Checkpoints, initial_state, put_state
from psreg_jax.training.step import TrainState, lr_schedule, make_optimizer, make_train_step
from psreg_jax.training.validation import Validator
from psreg_jax.training.workdir import WorkdirLock, is_writer, prepare_workdir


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
            if is_writer():
                (workdir / "nan_batch.json").write_text(json.dumps(bad))
            raise FloatingPointError(f"non-finite loss at step {row['step']} (batch {bad['batch_index']}); "
                                     f"the last good checkpoint is kept in {workdir / 'checkpoints'}")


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

    salt, base, computation = _step_salt(cfg), _step_salt(cfg, False), resolved_computation(cfg.model)
    if is_writer():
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
    mesh = distributed.training_mesh(cfg.data.batch_size, cfg.mesh.expert_parallel)
    workdir = pathlib.Path(workdir).absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    lock = WorkdirLock(workdir).acquire() if is_writer() else None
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
        if is_writer():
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
            return loop.run(state, it, first, progress and is_writer())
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
        jax.block_until_ready(metrics)
        if not is_writer():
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
                    if self.stop.signal is not None and is_writer():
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
