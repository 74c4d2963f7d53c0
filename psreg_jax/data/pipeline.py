"""The grain input pipeline: source -> shuffle -> augment -> preprocess -> batch (-> workers).

Every random decision comes from grain's per-element generator (seeded by the pipeline seed and
the element's position), so a pipeline is deterministic for a seed and its iterator state
(`get_state`/`set_state`) resumes on exactly the next example.

A source is any random-access object (`len`, `[i]`) returning dicts with ref_points, src_points
[N, 3] and transform [4, 4] (src -> ref), e.g. `ThreeDMatchPairs` or `data.synthetic.SyntheticPairs`.
It yields `psreg_jax.batch.LoadedBatch`: a `PairBatch` with pyramid, prior and targets.
"""

from __future__ import annotations

from typing import Sequence

import grain
import numpy as np
from scipy.spatial.transform import Rotation

from psreg_jax.batch import LoadedBatch, TrainTargets
from psreg_jax.config import Config
from psreg_jax.geometry import BucketRule, build_pair_pyramid, collate_pairs
from psreg_jax.geometry.correspondences import node_correspondences, patch_points, sample_node_targets
from psreg_jax.geometry.pyramid import stack_trees
from psreg_jax.priors.encode import prior_arrays, training_prior
from psreg_jax.priors.first_model import FilePriors, ModelPriors


def load_sample(source, index: int, rng: np.random.Generator | None) -> dict:
    """`source.sample(i, rng)` where the source draws per-epoch randomness (crops, point limits),
    else `source[i]`; rng None = the source's deterministic evaluation sample."""
    if rng is not None and hasattr(source, "sample"):
        return source.sample(index, rng)
    return source[index]


def augment(sample: dict, rng: np.random.Generator, rotation: float, noise: float) -> dict:
    """GeoTransformer's augmentation: rotate ref or src (coin flip) by Euler zyx angles
    U[0, 2 pi * rotation), update the transform, then add U[-noise/2, noise/2] noise to both.
    A sample's prior_transform (src -> ref, like transform) moves with the clouds."""
    ref, src = sample["ref_points"].copy(), sample["src_points"].copy()
    aug = np.eye(4)
    aug[:3, :3] = Rotation.from_euler("zyx", rng.random(3) * 2 * np.pi * rotation).as_matrix()
    if rng.random() > 0.5:  # ref' = A ref: T' = A T
        ref = ref @ aug[:3, :3].T
        left, right = aug, np.eye(4)
    else:  # src' = A src: T' = T A^T
        src = src @ aug[:3, :3].T
        left, right = np.eye(4), aug.T
    ref += (rng.random(ref.shape) - 0.5) * noise
    src += (rng.random(src.shape) - 0.5) * noise
    out = {**sample, "ref_points": ref, "src_points": src, "transform": left @ sample["transform"] @ right}
    if "prior_transform" in sample:
        out["prior_transform"] = left @ sample["prior_transform"] @ right
    return out


def noisy_prior(t: np.ndarray, rng: np.random.Generator, max_deg: float, max_trans: float,
                outlier: float) -> np.ndarray:
    """An imperfect prior: T_gt followed by a rotation of angle U[0, max_deg] about a random axis
    and a translation of length U[0, max_trans]; with probability `outlier` a random rigid motion
    instead (a failed prior)."""
    if rng.random() < outlier:
        out = np.eye(4)
        out[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        out[:3, 3] = t[:3, 3] + rng.uniform(-1, 1, 3) * max(max_trans, 1e-6) * 5
        return out
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    delta = np.eye(4)
    delta[:3, :3] = Rotation.from_rotvec(axis * np.deg2rad(rng.uniform(0, max_deg))).as_matrix()
    d = rng.standard_normal(3)
    delta[:3, 3] = d / np.linalg.norm(d) * rng.uniform(0, max_trans)
    return delta @ t


def sample_prior(pair, sample: dict, t: np.ndarray, rng: np.random.Generator, cfg: Config) -> tuple[dict | None, bool]:
    """The training prior of a pair (prior.train_source) as prior arrays, and whether PEAL's
    safeguard replaced it by the ground truth."""
    source = cfg.prior.train_source
    if source == "none":
        return None, False
    if source == "gt":
        prior_transform, replaced = training_prior(pair, t, t, cfg.prior)
    elif source == "noisy_gt":  # imperfect or wrong on purpose, so no safeguard
        prior_transform, replaced = noisy_prior(t, rng, cfg.prior.noise_deg, cfg.prior.noise_trans,
                                                cfg.prior.noise_outlier), False
    else:  # file / model: the first model's estimate, in this (augmented) sample's frame
        given = np.asarray(sample["prior_transform"], np.float64)
        prior_transform, replaced = training_prior(pair, given, t, cfg.prior)
    return prior_arrays(pair, prior_transform, cfg.prior), replaced


def preprocess(sample: dict, rng: np.random.Generator, cfg: Config) -> dict:
    """Pyramid, ground-truth node correspondences (padded), fine targets and the prior."""
    d = cfg.data
    pair = build_pair_pyramid(sample["ref_points"], sample["src_points"], cfg.pyramid)
    f = cfg.pyramid.fine_stage
    parts = (pair.ref.partition, pair.src.partition)
    patches = [patch_points(c.points[f], p.node_knn_indices, p.node_knn_masks) for c, p in zip((pair.ref, pair.src), parts)]
    t = np.asarray(sample["transform"], np.float64)
    corr = node_correspondences(pair.ref.points[-1], pair.src.points[-1], patches[0], patches[1],
                                parts[0].node_knn_masks, parts[1].node_knn_masks, t, d.matching_radius,
                                parts[0].node_masks, parts[1].node_masks)
    g = d.max_gt_correspondences
    n = min(corr.ref_idx.shape[0], g)
    gt = {"gt_ref_idx": np.zeros(g, np.int32), "gt_src_idx": np.zeros(g, np.int32),
          "gt_overlaps": np.zeros(g, np.float32), "gt_mask": np.arange(g) < n}
    gt["gt_ref_idx"][:n], gt["gt_src_idx"][:n], gt["gt_overlaps"][:n] = corr.ref_idx[:n], corr.src_idx[:n], corr.overlaps[:n]
    ref_t, src_t, valid_t = sample_node_targets(corr, rng, d.num_targets, d.target_overlap)
    prior, replaced = sample_prior(pair, sample, t, rng, cfg)
    targets = TrainTargets(transform=t.astype(np.float32), target_ref_idx=ref_t, target_src_idx=src_t,
                           target_mask=valid_t, **gt)
    return {"pair": pair, "prior": prior, "targets": targets, "index": int(sample.get("index", -1)),
            "prior_replaced": replaced}


def collate(elements: Sequence[dict], rule: BucketRule) -> LoadedBatch:
    """B preprocessed pairs -> one padded batch (common bucket), leading [B] axis everywhere."""
    priors = [e["prior"] for e in elements]
    batch = collate_pairs([e["pair"] for e in elements], rule, priors=None if priors[0] is None else priors)
    batch = batch.replace(targets=stack_trees([e["targets"] for e in elements]))
    return LoadedBatch(batch, np.array([e["index"] for e in elements]),
                       np.array([e["prior_replaced"] for e in elements]))


def make_dataset(source, cfg: Config, train: bool = True, shuffle: bool = True,
                 num_epochs: int | None = None, shard: tuple[int, int] = (0, 1),
                 load_prior_model=None) -> grain.IterDataset:
    """The full pipeline as a grain IterDataset of `LoadedBatch`es (num_epochs None = forever).

    load_prior_model: how prior.train_source = 'model' loads its prior model
    (`psreg_jax.registration.api.load_prior_model`).

    shard (index, count): this process's share of every global batch of data.batch_size pairs
    (batches of data.batch_size / count): element j of the global stream goes to process j % count,
    taken after the random maps, so every pair gets the augmentation and targets it gets in one
    process and the global batches hold the same pairs for any process count."""
    d = cfg.data
    index, count = shard
    if not 0 <= index < count or d.batch_size % count:
        raise ValueError(f"shard {index} of {count}: data.batch_size {d.batch_size} must be a multiple of the "
                         f"process count")
    ds = grain.MapDataset.range(len(source)).seed(cfg.seed)
    if train and shuffle:
        ds = ds.shuffle()
    ds = ds.repeat(num_epochs) if train else ds
    # the first model's prior: read with the pair (file), or computed on the augmented pair (model);
    # inside the same maps, so that every source gets the same per-element random streams
    with_file = FilePriors(cfg.prior.file_root) if cfg.prior.train_source == "file" else (lambda s: s)
    with_model = (ModelPriors(cfg.prior.model_checkpoint, load_prior_model) if cfg.prior.train_source == "model"
                  else (lambda s: s))
    ds = ds.random_map(lambda i, rng: with_file(load_sample(source, int(i), rng if train else None)))
    if train and d.augment:
        ds = ds.random_map(lambda s, rng: augment(s, rng, d.rotation, d.noise))
    ds = ds.random_map(lambda s, rng: preprocess(with_model(s), rng, cfg))
    if count > 1:
        ds = ds[index::count]
    ds = ds.batch(d.batch_size // count, drop_remainder=train, batch_fn=lambda els: collate(els, cfg.bucket))
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=d.read_threads, prefetch_buffer_size=d.prefetch))
    if d.workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=d.workers))
    return it
