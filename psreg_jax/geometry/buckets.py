"""A bucket ladder from a dataset's pyramid sizes: at most K padded shapes for a whole epoch.

    python -m psreg_jax.geometry.buckets --config CFG [--config.x=y ...] [--split train]
        [--max-shapes 6] [--sample 256] [--slack 0.05] [--train-draws K]

--train-draws K measures K training draws of every pair (crops, point limits) instead of the
evaluation samples: for configs whose training pairs differ from the stored ones (data.crop_radius).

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
import sys
from typing import Sequence

import numpy as np

from psreg_jax.geometry.pyramid import BucketRule, build_pair_pyramid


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


def dataset_counts(cfg, split: str, sample: int | None = None, seed: int = 0, train_draws: int = 0) -> np.ndarray:
    """Pyramid counts of (a sample of) a dataset split, without augmentation (progress on stderr):
    the evaluation samples, or `train_draws` training draws of each pair (random crops and limits)."""
    from tqdm import tqdm

    from psreg_jax.data.pipeline import load_sample
    from psreg_jax.data.registry import make_source

    source = make_source(cfg, split, train=train_draws > 0)
    index = np.arange(len(source))
    if sample and sample < len(index):
        index = np.sort(np.random.default_rng(seed).choice(index, sample, replace=False))
    rng = np.random.default_rng(seed)
    pairs = []
    for i in tqdm(np.repeat(index, max(train_draws, 1)), desc=f"pyramids of {split}", file=sys.stderr):
        s = load_sample(source, int(i), rng if train_draws else None)
        pairs.append(build_pair_pyramid(s["ref_points"], s["src_points"], cfg.pyramid))
    return pair_counts(pairs)


def main(argv=None):
    from psreg_jax.cli import ArgumentParser, add_config_flags, load_config, parse_args, run_main

    parser = ArgumentParser(description=__doc__.splitlines()[0])
    add_config_flags(parser)
    parser.add_argument("--split", default=None, help="dataset split (default: data.train_split)")
    parser.add_argument("--max-shapes", type=int, default=6)
    parser.add_argument("--sample", type=int, default=256, help="pairs to measure (0 = all)")
    parser.add_argument("--train-draws", type=int, default=0,
                        help="measure this many training draws per pair (random crops) instead of the stored pairs")
    parser.add_argument("--slack", type=float, default=0.05, help="headroom for augmentation, fraction")
    parser.add_argument("--multiple", type=int, default=16, help="rounding of every stage's size")

    args, overrides = parse_args(parser, argv)

    def run():
        _, cfg = load_config(args.config, overrides)
        counts = dataset_counts(cfg, args.split or cfg.data.train_split, args.sample or None,
                                train_draws=args.train_draws)
        shapes = bucket_ladder(counts, args.max_shapes, args.multiple, args.slack)
        report = ladder_report(counts, BucketRule(cfg.bucket.multiple, cfg.bucket.growth, shapes))
        before = ladder_report(counts, BucketRule(cfg.bucket.multiple, cfg.bucket.growth))
        print(f"{report['pairs']} pairs: {before['shapes']} shapes with the rule alone "
              f"(padding {100 * before['padding_stage0']:.1f} % at stage 0), {report['shapes']} with the ladder "
              f"(padding {100 * report['padding_stage0']:.1f} % at stage 0, "
              f"{100 * report['padding_all_stages']:.1f} % over all stages)")
        print(f"c.pyramid.bucket_shapes = {shapes!r}")
        return 0

    return run_main("buckets", run, args.debug)


if __name__ == "__main__":
    sys.exit(main())
