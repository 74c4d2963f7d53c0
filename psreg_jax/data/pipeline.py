"""The grain input pipeline: source -> shuffle -> augment -> preprocess -> batch (-> workers).

Every random decision comes from grain's per-element generator (seeded by the pipeline seed and
the element's position), so a pipeline is deterministic for a seed and its iterator state
(`get_state`/`set_state`) resumes on exactly the next example.

A source is any random-access object (`len`, `[i]`) returning dicts with ref_points, src_points
[N, 3] and transform [4, 4] (src -> ref), e.g. `ThreeDMatchPairs` or `SyntheticPairs`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import grain
import numpy as np
from scipy.spatial.transform import Rotation

from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, collate_pairs
from psreg_jax.geometry.correspondences import node_correspondences, patch_points, sample_node_targets
from psreg_jax.priors.encode import PriorConfig, prior_arrays, training_prior


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    batch_size: int = 1
    seed: int = 0
    shuffle: bool = True
    num_epochs: int | None = None  # None = repeat forever
    workers: int = 0  # grain multiprocessing workers for preprocessing (0 = in process)
    augment: bool = True
    rotation: float = 1.0  # GeoTransformer's augmentation_rotation (1 = full range)
    noise: float = 0.005  # uniform noise of this total width on every coordinate
    matching_radius: float = 0.05  # ground-truth node correspondences
    max_gt_correspondences: int = 4096
    num_targets: int = 128  # fine-stage training pairs (overlap > target_overlap)
    target_overlap: float = 0.1
    prior: str = "none"  # none | gt | noisy_gt: prior correspondences and anchors from this source
    prior_noise: tuple[float, float, float] = (15.0, 0.1, 0.3)  # noisy_gt: degrees, translation, outlier p


class SyntheticPairs:
    """Generated room-corner pairs (tests, demos, benchmarks); pair i is fixed by its seed."""

    def __init__(self, num_pairs: int, points: int = 1500, seed: int = 0, overlap: float = 0.5):
        self.num_pairs, self.points, self.seed, self.overlap = num_pairs, points, seed, overlap

    def __len__(self):
        return self.num_pairs

    def __getitem__(self, i):
        ref, src, t = fragment_pair(self.points, seed=self.seed * 100003 + int(i), overlap=self.overlap)
        return {"ref_points": ref, "src_points": src, "transform": t, "index": int(i)}


def load_sample(source, index: int, rng: np.random.Generator | None) -> dict:
    """`source.sample(i, rng)` where the source draws per-epoch randomness (crops, point limits),
    else `source[i]`; rng None = the source's deterministic evaluation sample."""
    if rng is not None and hasattr(source, "sample"):
        return source.sample(index, rng)
    return source[index]


def augment(sample: dict, rng: np.random.Generator, rotation: float, noise: float) -> dict:
    """GeoTransformer's augmentation: rotate ref or src (coin flip) by Euler zyx angles
    U[0, 2 pi * rotation), update the transform, then add U[-noise/2, noise/2] noise to both."""
    ref, src, t = sample["ref_points"].copy(), sample["src_points"].copy(), sample["transform"].copy()
    aug = Rotation.from_euler("zyx", rng.random(3) * 2 * np.pi * rotation).as_matrix()
    if rng.random() > 0.5:
        ref = ref @ aug.T
        t[:3, :3], t[:3, 3] = aug @ t[:3, :3], aug @ t[:3, 3]
    else:
        src = src @ aug.T
        t[:3, :3] = t[:3, :3] @ aug.T
    ref += (rng.random(ref.shape) - 0.5) * noise
    src += (rng.random(src.shape) - 0.5) * noise
    return {**sample, "ref_points": ref, "src_points": src, "transform": t}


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


def preprocess(sample: dict, rng: np.random.Generator, pyramid: PyramidConfig, cfg: PipelineConfig,
               prior_cfg: PriorConfig) -> dict:
    """Pyramid, ground-truth node correspondences (padded), fine targets and the prior."""
    pair = build_pair_pyramid(sample["ref_points"], sample["src_points"], pyramid)
    f = pyramid.fine_stage
    parts = (pair.ref.partition, pair.src.partition)
    patches = [patch_points(c.points[f], p.node_knn_indices, p.node_knn_masks) for c, p in zip((pair.ref, pair.src), parts)]
    t = np.asarray(sample["transform"], np.float64)
    corr = node_correspondences(pair.ref.points[-1], pair.src.points[-1], patches[0], patches[1],
                                parts[0].node_knn_masks, parts[1].node_knn_masks, t, cfg.matching_radius,
                                parts[0].node_masks, parts[1].node_masks)
    g = cfg.max_gt_correspondences
    n = min(corr.ref_idx.shape[0], g)
    gt = {"gt_ref_idx": np.zeros(g, np.int32), "gt_src_idx": np.zeros(g, np.int32),
          "gt_overlaps": np.zeros(g, np.float32), "gt_mask": np.arange(g) < n}
    gt["gt_ref_idx"][:n], gt["gt_src_idx"][:n], gt["gt_overlaps"][:n] = corr.ref_idx[:n], corr.src_idx[:n], corr.overlaps[:n]
    ref_t, src_t, valid_t = sample_node_targets(corr, rng, cfg.num_targets, cfg.target_overlap)
    prior = None
    if cfg.prior == "gt":
        prior_t, _ = training_prior(pair, t, t)
        prior = prior_arrays(pair, prior_t, prior_cfg)
    elif cfg.prior == "noisy_gt":
        prior = prior_arrays(pair, noisy_prior(t, rng, *cfg.prior_noise), prior_cfg)
    elif cfg.prior != "none":
        raise ValueError(f"pipeline prior must be 'none', 'gt' or 'noisy_gt', got {cfg.prior!r}")
    return {"pair": pair, "prior": prior, "transform": t.astype(np.float32), "index": int(sample.get("index", -1)),
            "target_ref_idx": ref_t, "target_src_idx": src_t, "target_mask": valid_t, **gt}


def collate(elements: Sequence[dict], rule: BucketRule) -> dict[str, Any]:
    """B preprocessed pairs -> one padded batch (common bucket), leading [B] axis everywhere."""
    priors = [e["prior"] for e in elements]
    batch = collate_pairs([e["pair"] for e in elements], rule, priors=None if priors[0] is None else priors)
    for key in ("transform", "index", "target_ref_idx", "target_src_idx", "target_mask",
                "gt_ref_idx", "gt_src_idx", "gt_overlaps", "gt_mask"):
        batch[key] = np.stack([np.asarray(e[key]) for e in elements])
    return batch


def make_dataset(source, pyramid: PyramidConfig, rule: BucketRule, cfg: PipelineConfig,
                 prior_cfg: PriorConfig = PriorConfig(), train: bool = True) -> grain.IterDataset:
    """The full pipeline as a grain IterDataset of padded batches."""
    ds = grain.MapDataset.range(len(source)).seed(cfg.seed)
    if train and cfg.shuffle:
        ds = ds.shuffle()
    ds = ds.repeat(cfg.num_epochs) if train else ds
    ds = ds.random_map(lambda i, rng: load_sample(source, int(i), rng if train else None))
    if train and cfg.augment:
        ds = ds.random_map(lambda s, rng: augment(s, rng, cfg.rotation, cfg.noise))
    ds = ds.random_map(lambda s, rng: preprocess(s, rng, pyramid, cfg, prior_cfg))
    ds = ds.batch(cfg.batch_size, drop_remainder=train, batch_fn=lambda els: collate(els, rule))
    it = ds.to_iter_dataset()
    if cfg.workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.workers))
    return it
