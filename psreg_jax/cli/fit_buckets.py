"""Fit a bucket ladder to a dataset split's pyramid sizes (`geometry.buckets.bucket_ladder`).

    psreg-fit-buckets --config CFG [--config.x=y ...] [--split train]
        [--max-shapes 6] [--sample 256] [--slack 0.05] [--train-draws K]

--train-draws K measures K training draws of every pair (crops, point limits) instead of the
evaluation samples: for configs whose training pairs differ from the stored ones (data.crop_radius).
The ladder it prints goes into `pyramid.bucket_shapes`.
"""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from psreg_jax.cli import ArgumentParser, add_config_flags, load_config, parse_args, run_main
from psreg_jax.data.pipeline import load_sample
from psreg_jax.data.registry import make_source
from psreg_jax.geometry.buckets import bucket_ladder, ladder_report, pair_counts
from psreg_jax.geometry.pyramid import BucketRule, build_pair_pyramid


def dataset_counts(cfg, split: str, sample: int | None = None, seed: int = 0, train_draws: int = 0) -> np.ndarray:
    """Pyramid counts of (a sample of) a dataset split, without augmentation (progress on stderr):
    the evaluation samples, or `train_draws` training draws of each pair (random crops and limits)."""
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
    parser = ArgumentParser(prog="psreg-fit-buckets", description=__doc__.splitlines()[0])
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
