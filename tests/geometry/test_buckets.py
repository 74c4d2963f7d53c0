"""Bucket ladders: at most K compiled shapes over a generated size spread, every pair held."""

from __future__ import annotations

import numpy as np
import pytest

from psreg_jax.config import config_with
from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, collate_pairs
from psreg_jax.cli.fit_buckets import main
from psreg_jax.geometry.buckets import bucket_ladder, ladder_report, pair_counts
from psreg_jax.geometry.pyramid import pair_bucket_sizes


@pytest.fixture(scope="module")
def spread():
    """A 3DMatch-like spread of fragment sizes, scaled down (1.2k-3.2k points per fragment)."""
    cfg = PyramidConfig()
    return [build_pair_pyramid(*fragment_pair(1200 + 180 * k, seed=k)[:2], cfg) for k in range(12)]


def test_the_ladder_bounds_the_shapes_of_a_size_spread(spread):
    counts = pair_counts(spread)
    assert len({tuple(c) for c in counts}) == 12
    plain = BucketRule(16)
    assert len({tuple(pair_bucket_sizes([p], plain)) for p in spread}) > 6
    shapes = bucket_ladder(counts, max_shapes=6, multiples=16, slack=0.0)
    rule = BucketRule(16, None, shapes)
    used = set()
    for pair, c in zip(spread, counts):
        sizes = pair_bucket_sizes([pair], rule)
        assert tuple(sizes) in shapes and all(s >= n for s, n in zip(sizes, c))
        used.add(tuple(sizes))
    assert len(used) <= 6
    report = ladder_report(counts, rule)
    assert report["shapes"] == len(used) and 0.0 <= report["padding_stage0"] < 0.5
    # the padded batches really have the ladder's shapes, and padding leaves the points intact
    batch = collate_pairs([spread[3]], rule)
    assert batch.pyramid.points[0].shape[2] == pair_bucket_sizes([spread[3]], rule)[0]


def test_ladder_extremes_and_fallback():
    counts = np.array([[100, 30], [220, 50], [400, 120], [410, 90]])
    one = bucket_ladder(counts, max_shapes=1, multiples=10, slack=0.0)
    assert one == ((410, 120),)  # one group: the element-wise maximum
    many = bucket_ladder(counts, max_shapes=10, multiples=10, slack=0.0)
    assert set(many) == {(100, 30), (220, 50), (400, 120), (410, 90)}  # every pair its own tight shape
    slack = bucket_ladder(counts, max_shapes=1, multiples=10, slack=0.1)
    assert slack == ((460, 140),)
    rule = BucketRule(64, None, one)
    assert rule.sizes([500, 10]) == [512, 64]  # beyond the ladder: the multiple rule
    with pytest.raises(ValueError, match="at least one pair"):
        bucket_ladder(np.zeros((0, 2)), 3)
    with pytest.raises(ValueError, match="max_shapes"):
        bucket_ladder(counts, 0)


def test_bucket_shapes_in_the_config():
    cfg = config_with("pyramid.bucket_shapes=((1024, 256, 128, 64), (2048, 512, 256, 128))")
    assert cfg.bucket.shapes == ((1024, 256, 128, 64), (2048, 512, 256, 128))
    assert config_with().bucket.shapes == ()
    from psreg_jax.config import translate

    assert translate(cfg.surface()).bucket == cfg.bucket
    with pytest.raises(ValueError, match="pyramid.bucket_shapes.*one size per stage"):
        config_with("pyramid.bucket_shapes=((1024, 256),)")


def test_the_command_prints_a_ladder_for_a_config(capsys):
    from conftest import REPO

    rc = main([f"--config={REPO / 'configs' / 'test.py'}", "--sample=6", "--max-shapes=2",
               "--config.data.synthetic_pairs=6"])
    out = capsys.readouterr().out
    assert rc == 0 and "c.pyramid.bucket_shapes = ((" in out and "with the ladder" in out
    assert main(["--config=/nonexistent.py"]) == 2
