"""Benchmark: jitted inference of the 3DMatch GeoTransformer core (random weights).

    python experiments/bench_inference.py [--sizes 5000 20000 40000] [--repeats 5] [--json]
                                          [--superpoint-scan] [--allocator mimalloc system]

Per size (synthetic 3DMatch-like pair, ~N points per cloud): forward time per pair (median after
compile, preprocessing excluded), compile time, XLA's peak temporary buffer size of the compiled
forward, and the peak RSS of a fresh process that ran it. `--superpoint-scan` adds the
transformer's temporary memory against the number of superpoints (it grows linearly: the
N x N x D geometric embedding is never materialised, rows are processed in blocks).
`--allocator`: the malloc of each row's process, one row each (default mimalloc, as the entry
points run; `system`: glibc's, which faults XLA's per-call buffers in again; psreg_jax/runtime/allocator.py).

Reference: the official code on these very pairs (shared/spec/peer_timings.md; torch 2.13 CPU,
2 threads, random weights): 5k 0.99 s; 20k 6.26-6.79 s (backbone 2.1-2.3 s, transformer 3.7-4.0 s);
40k 21.5 s, peak RSS 4.95 GB. Those were measured on the 2026-12-14 machine; the ratio depends on the
CPU, so experiments/bench_official.py times both sides in one run on the machine at hand.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

# official GeoTransformer forward on these very pairs, torch CPU 2 threads (shared/spec/peer_timings.md,
# median; 20k: the mean of its two rounds)
REFERENCE_S = {5000: 0.986, 20000: 6.525, 40000: 21.488}


def measure(points: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from psreg_jax.data.synthetic import fragment_pair
    from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, collate_pairs
    from psreg_jax.inference import init_variables, registration_fn
    from psreg_jax.model.geotransformer import ModelConfig

    ref, src, _ = fragment_pair(points, seed=points)
    batch = collate_pairs([build_pair_pyramid(ref, src, PyramidConfig())], BucketRule(128))
    config = ModelConfig()
    variables = init_variables(config, batch)
    fn = registration_fn(config)
    t0 = time.perf_counter()
    compiled = fn.lower(variables, batch).compile()
    compile_s = time.perf_counter() - t0
    temp = compiled.memory_analysis().temp_size_in_bytes
    times = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(variables, batch))
        times.append(time.perf_counter() - t0)
    return {
        "points": points,
        "ref_points": int(ref.shape[0]), "src_points": int(src.shape[0]),
        "superpoints": [int(x) for x in np.asarray(batch.pyramid.lengths)[0, :, -1]],
        "median_ms": round(statistics.median(times[1:]) * 1e3, 1),
        "min_ms": round(min(times[1:]) * 1e3, 1),  # on a noisy machine the least disturbed run
        "compile_s": round(compile_s, 2),
        "xla_temp_mb": round(temp / 2**20, 1),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "num_correspondences": int(np.asarray(out.num_correspondences)[0]),
        "reference_ms": REFERENCE_S[points] * 1e3 if points in REFERENCE_S else None,
    }


def superpoint_scan(sizes=(256, 512, 1024, 2048)) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from psreg_jax.model.config import ModelConfig
    from psreg_jax.model.transformer import GeometricTransformer

    rows = []
    model = GeometricTransformer(ModelConfig())
    for n in sizes:
        pts = jax.random.uniform(jax.random.key(0), (2, n, 3)) * 5.0
        feats = jnp.zeros((2, n, 1024))
        mask = jnp.ones((2, n), bool)
        variables = jax.eval_shape(lambda: model.init(jax.random.key(0), pts, feats, mask))
        compiled = jax.jit(model.apply).lower(variables, pts, feats, mask).compile()
        temp = compiled.memory_analysis().temp_size_in_bytes
        dense = 2 * n * n * 256 * 4  # what one materialised N x N x 256 embedding per cloud would take
        rows.append({"superpoints": n, "transformer_temp_mb": round(temp / 2**20, 1),
                     "dense_embedding_mb": round(dense / 2**20, 1)})
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 40000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print one JSON list of rows")
    parser.add_argument("--superpoint-scan", action="store_true")
    parser.add_argument("--allocator", nargs="+", default=["mimalloc"], choices=["mimalloc", "system"],
                        help="malloc of each row's process (mimalloc: as the entry points run; psreg_jax.runtime.allocator)")
    parser.add_argument("--_one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args._one:
        print(json.dumps(measure(args._one, args.repeats)))
        return
    rows = []
    from psreg_jax.runtime.allocator import process_environment

    for n in args.sizes:  # a fresh process per size, so peak RSS belongs to that size alone
        for alloc in args.allocator:
            proc = subprocess.run([sys.executable, __file__, "--_one", str(n), "--repeats", str(args.repeats)],
                                  capture_output=True, text=True, check=True, env=process_environment(alloc))
            rows.append({**json.loads(proc.stdout.strip().splitlines()[-1]), "allocator": alloc})
    scan = superpoint_scan() if args.superpoint_scan else None
    if args.json:
        print(json.dumps(rows if scan is None else rows + [{"superpoint_scan": scan}]))
        return
    print(f"{'points/cloud':>12} {'malloc':>8} {'superpts':>10} {'median ms':>10} {'compile s':>10} {'XLA temp MB':>12} "
          f"{'peak RSS MB':>12} {'reference ms':>13} {'speed-up':>9}")
    for r in rows:
        ref = r["reference_ms"]
        speed = f"{ref / r['median_ms']:.1f}x" if ref else "-"
        print(f"{r['points']:>12} {r['allocator']:>8} {r['superpoints'][0]:>4}+{r['superpoints'][1]:<5} {r['median_ms']:>10.0f} "
              f"{r['compile_s']:>10.1f} {r['xla_temp_mb']:>12.0f} {r['peak_rss_mb']:>12.0f} "
              f"{ref or '-':>13} {speed:>9}")
    if scan:
        print("\ntransformer temporary memory vs superpoints (per cloud pair):")
        for r in scan:
            print(f"  N={r['superpoints']:>5}: {r['transformer_temp_mb']:>8.1f} MB "
                  f"(one dense N x N x 256 embedding per cloud: {r['dense_embedding_mb']:.0f} MB)")


if __name__ == "__main__":
    main()
