"""Benchmark: build the full pyramid (+ partition + padding) of a pair.

    python experiments/bench_preprocess.py [--sizes 5000 20000 40000] [--repeats 7] [--json]

Synthetic 3DMatch-like fragment pairs (2.5 cm voxels) with ~N points per cloud; 3DMatch pyramid
config (4 stages, 0.025 m, radius 2.5 voxels, limits [38, 36, 36, 38], patches of 64).
Reference: the official GeoTransformer collate on these very pairs (experiments/bench_official.py
--modes collate, 2 CPU cores): 70.8 ms at 5k, 248-261 ms at 20k, 788 ms at 40k.
"""

from __future__ import annotations

import time

from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, pad_pair

from harness import Timing, bench_parser, emit

REFERENCE_MS = {5000: 70.8, 20000: 254.5, 40000: 788.0}


def bench(points: int, repeats: int, config: PyramidConfig, rule: BucketRule) -> dict:
    ref, src, _ = fragment_pair(points, seed=points)
    pad_pair(build_pair_pyramid(ref, src, config), rule)  # warm-up (numba kernels, caches)
    build, total = Timing([]), Timing([])
    for _ in range(repeats):  # the build and the padding timed apart
        t0 = time.perf_counter()
        pair = build_pair_pyramid(ref, src, config)
        t1 = time.perf_counter()
        pad_pair(pair, rule)
        build.times_s.append(t1 - t0)
        total.times_s.append(time.perf_counter() - t0)
    return {
        "points": points,
        "ref_points": int(ref.shape[0]),
        "src_points": int(src.shape[0]),
        "superpoints": [pair.ref.lengths[-1], pair.src.lengths[-1]],
        **total.row(digits=2),
        "build_median_ms": round(build.median_ms, 2),
        "reference_ms": REFERENCE_MS.get(points),
    }


def measure(points: int, repeats: int, upsampling_width: int = 1) -> dict:
    """One row at the 3DMatch pyramid (what experiments/bench_official.py compares with the collate)."""
    return bench(points, repeats, PyramidConfig(upsampling_width=upsampling_width or None), BucketRule(128))


def main(argv=None) -> list[dict]:
    parser = bench_parser(__doc__, repeats=7)
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 40000])
    parser.add_argument("--upsampling-width", type=int, default=1,
                        help="columns of the upsampling tables (0 = the reference's full limit)")
    args = parser.parse_args(argv)
    config = PyramidConfig(upsampling_width=args.upsampling_width or None)
    rows = [bench(n, args.repeats, config, BucketRule(128)) for n in args.sizes]
    for r in rows:
        r["speedup"] = round(r["reference_ms"] / r["median_ms"], 1) if r["reference_ms"] else None
    emit(rows, args.json, [("points", ""), ("ref_points", ""), ("src_points", ""), ("superpoints", ""),
                           ("median_ms", ".1f"), ("build_median_ms", ".1f"), ("reference_ms", ""), ("speedup", "")])
    return rows


if __name__ == "__main__":
    main()
