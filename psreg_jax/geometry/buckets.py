"""A bucket ladder from a dataset's pyramid sizes: at most K padded shapes for a whole epoch.

    psreg-fit-buckets --config CFG ...   (psreg_jax/cli/fit_buckets.py)

fits one to a dataset split.

Per-stage rounding (`bucket_multiple`) gives a new shape for almost every real fragment, and a
geometric ladder per stage multiplies shapes across stages (their point ratios vary: a sparse
lidar scan keeps most of its points at every voxel size). Here the shapes are fitted to the
pairs themselves: pairs sorted by their normalised size, split into at most K contiguous groups
by dynamic programming (least total padded size), each group's shape the element-wise maximum of
its pairs plus `slack` (training augmentation moves counts a little), rounded to the multiples.
The result goes into `pyramid.bucket_shapes`; a pair beyond the ladder falls back to the rule.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from psreg_jax.geometry.pyramid import BucketRule


def pair_counts(pairs) -> np.ndarray:
    """PairPyramids -> [n, S] int: the larger cloud's point count of each stage."""
    return np.array([[max(p.ref.lengths[s], p.src.lengths[s]) for s in range(p.config.num_stages)] for p in pairs])


def _round(counts: np.ndarray, multiples: Sequence[int], slack: float) -> tuple[int, ...]:
    return tuple(int(m * math.ceil(c * (1.0 + slack) / m)) for c, m in zip(counts, multiples))


def bucket_ladder(counts, max_shapes: int = 6, multiples: Sequence[int] | int = 16, slack: float = 0.05):
    """counts [n, S] (per pair, per stage) -> shapes, cheapest first (at most max_shapes), that hold
    every pair: contiguous groups of the pairs sorted by size, chosen by dynamic programming to
    minimise the summed normalised padded size of all pairs."""
    counts = np.asarray(counts, dtype=np.int64)
    if counts.ndim != 2 or counts.shape[0] == 0:
        raise ValueError(f"counts must be [pairs, stages] with at least one pair, got shape {counts.shape}")
    if max_shapes < 1:
        raise ValueError(f"max_shapes must be >= 1, got {max_shapes}")
    n, stages = counts.shape
    multiples = [multiples] * stages if isinstance(multiples, int) else list(multiples)
    scale = np.maximum(counts.mean(axis=0), 1.0)
    counts = counts[np.argsort((counts / scale).sum(axis=1), kind="stable")]
    # prefix maxima are not decomposable, so group costs come from running maxima per start
    group_cost = np.full((n, n), np.inf)  # [first, last] inclusive
    for i in range(n):
        running = np.maximum.accumulate(counts[i:], axis=0)
        sizes = np.ceil(running * (1.0 + slack) / multiples) * multiples
        group_cost[i, i:] = (sizes / scale).sum(axis=1) * np.arange(1, n - i + 1)
    k_max = min(max_shapes, n)
    best = np.full((k_max + 1, n + 1), np.inf)
    cut = np.zeros((k_max + 1, n + 1), dtype=np.int64)
    best[0, 0] = 0.0
    for k in range(1, k_max + 1):
        for j in range(1, n + 1):  # the first j pairs in k groups, the last group [i, j)
            options = best[k - 1, :j] + group_cost[np.arange(j), j - 1]
            i = int(np.argmin(options))
            best[k, j], cut[k, j] = options[i], i
    k = int(np.argmin(best[1:, n])) + 1
    shapes, j = [], n
    while k > 0:
        i = cut[k, j]
        shapes.append(_round(counts[i:j].max(axis=0), multiples, slack))
        j, k = i, k - 1
    return tuple(sorted(set(shapes), key=lambda s: float((np.asarray(s) / scale).sum())))


def ladder_report(counts, rule: BucketRule) -> dict:
    """Distinct shapes the rule gives `counts` [n, S] and the padding: stage 0 and summed over stages."""
    counts = np.asarray(counts)
    sizes = np.array([rule.sizes(list(c)) for c in counts])
    return {"pairs": int(len(counts)), "shapes": len({tuple(s) for s in sizes}),
            "padding_stage0": float(sizes[:, 0].sum() / counts[:, 0].sum() - 1.0),
            "padding_all_stages": float(sizes.sum() / counts.sum() - 1.0)}

