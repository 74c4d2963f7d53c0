"""Periodic validation on a fixed, scene-stratified subset of the validation split."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from psreg_jax.config import Config
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.registry import make_source
from psreg_jax.data.subsets import pair_frames, pair_scenes, pair_subset
from psreg_jax.metrics import rmse_under, rotation_error_deg, threedmatch_recall, translation_error
from psreg_jax.registration.api import load_prior_model
from psreg_jax.training.state import put_state
from psreg_jax.training.step import TrainState, make_eval_step


class SubsetPairs:
    """`n` pairs of a source drawn per scene (`data.subsets.pair_subset`; all of it when n >= its
    length), so that a validation subset spans the split's scenes rather than the first one."""

    def __init__(self, source, n: int):
        self.source = source
        self.indices = pair_subset(source, n)
        scenes, (ref_frames, src_frames) = pair_scenes(source), pair_frames(source)
        self.scenes = [scenes[i] for i in self.indices]
        self.frames = ([ref_frames[i] for i in self.indices], [src_frames[i] for i in self.indices])

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        return self.source[int(self.indices[i])]


class Validator:
    """Periodic validation on train.eval_pairs pairs of data.val_split drawn per scene
    (preprocessed once); RR counts the pairs whose source RMSE under T_gt^-1 T_est is below
    eval.rr_rmse: on 3DMatch-format data as 3DMatch scores it (non-consecutive pairs, per scene,
    then the mean of scenes), elsewhere over every pair."""

    def __init__(self, cfg: Config, mesh: Mesh | None = None):
        source = SubsetPairs(make_source(cfg, cfg.data.val_split, train=False), cfg.train.eval_pairs)
        self.scenes, self.frames, self.scans = source.scenes, source.frames, cfg.data.kind == "scans"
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
        if self.scans and len(registered) == len(self.scenes):
            rr = threedmatch_recall(registered, self.scenes, *self.frames)["rr"]
            rr = float(np.mean(registered)) if np.isnan(rr) else rr  # no non-consecutive pair among them
        return {"step": step, **row, "rre_median": float(np.median(rre)), "rte_median": float(np.median(rte)),
                "rr": rr, "rr_error": 1.0 - rr, "pairs": len(losses)}


def dataclass_replace(cfg: Config, **data) -> Config:
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, **data))
