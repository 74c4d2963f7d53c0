"""Benchmark: build the full pyramid (+ partition + padding) of a pair.

    python experiments/bench_preprocess.py [--sizes 5000 20000 40000] [--repeats 7] [--json]

Synthetic 3DMatch-like fragment pairs (2.5 cm voxels) with ~N points per cloud; 3DMatch pyramid
config (4 stages, 0.025 m, radius 2.5 voxels, limits [38, 36, 36, 38], patches of 64).
Reference: the official GeoTransformer collate on these very pairs (shared/spec/peer_timings.md):
70.8 ms at 5k, 248-261 ms at 20k, 788 ms at 40k (the 2026-12-14 machine).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time


from psreg_jax.data.synthetic import fragment_pair
from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, pad_pair

REFERENCE_MS = {5000: 70.8, 20000: 254.5, 40000: 788.0}


def bench(points: int, repeats: int, config: PyramidConfig, rule: BucketRule) -> dict:
    ref, src, _ = fragment_pair(points, seed=points)
    pad_pair(build_pair_pyramid(ref, src, config), rule)  # warm-up (numba kernels, caches)
    build_ms, total_ms = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pair = build_pair_pyramid(ref, src, config)
        t1 = time.perf_counter()
        pad_pair(pair, rule)
        t2 = time.perf_counter()
        build_ms.append((t1 - t0) * 1e3)
        total_ms.append((t2 - t0) * 1e3)
    return {
        "points": points,
        "ref_points": int(ref.shape[0]),
        "src_points": int(src.shape[0]),
        "superpoints": [pair.ref.lengths[-1], pair.src.lengths[-1]],
        "median_ms": round(statistics.median(total_ms), 2),
        "build_median_ms": round(statistics.median(build_ms), 2),
        "min_ms": round(min(total_ms), 2),
        "reference_ms": REFERENCE_MS.get(points),
    }


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 40000])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--upsampling-width", type=int, default=1,
                        help="columns of the upsampling tables (0 = the reference's full limit)")
    parser.add_argument("--json", action="store_true", help="print one JSON list of rows")
    args = parser.parse_args(argv)
    config = PyramidConfig(upsampling_width=args.upsampling_width or None)
    rows = [bench(n, args.repeats, config, BucketRule(128)) for n in args.sizes]
    if args.json:
        print(json.dumps(rows))
    else:
        print(f"{'points/cloud':>12} {'ref+src':>13} {'superpts':>10} {'median ms':>10} "
              f"{'build ms':>9} {'reference ms':>13} {'speed-up':>9}")
        for r in rows:
            ref_ms = r["reference_ms"]
            speed = f"{ref_ms / r['median_ms']:.1f}x" if ref_ms else "-"
            print(f"{r['points']:>12} {r['ref_points']:>6}+{r['src_points']:<6} "
                  f"{r['superpoints'][0]:>4}+{r['superpoints'][1]:<5} {r['median_ms']:>10.1f} "
                  f"{r['build_median_ms']:>9.1f} {ref_ms or '-':>13} {speed:>9}")
    return rows


if __name__ == "__main__":
    main()
