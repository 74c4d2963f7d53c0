"""Benchmark: jitted inference of the 3DMatch GeoTransformer core (random weights).

    python experiments/bench_inference.py [--sizes 5000 20000 40000] [--repeats 5] [--json]
                                          [--superpoint-scan] [--allocator mimalloc system]
                                          [--batched 1 4 8 [--batched-points 5000]]

Per size (synthetic 3DMatch-like pair, ~N points per cloud): forward time per pair (median after
compile, preprocessing excluded), compile time, XLA's peak temporary buffer size of the compiled
forward, and the peak RSS of a fresh process that ran it. `--superpoint-scan` adds the
transformer's temporary memory against the number of superpoints (it grows linearly: the
N x N x D geometric embedding is never materialised, rows are processed in blocks).
`--batched B ...`: pairs per second through the jitted function (it vmaps over the batch axis) with
B different pairs of --batched-points in one call, against the same B pairs one call each
(padded to the same bucket, so each pair's work is the same).
`--allocator`: the malloc of each row's process, one row each (default mimalloc, as the entry
points run; `system`: glibc's, which faults XLA's per-call buffers in again; psreg_jax/runtime/allocator.py).

Reference: the official code on these very pairs (shared/spec/peer_timings.md; torch 2.13 CPU,
2 threads, random weights): 5k 0.99 s; 20k 6.26-6.79 s (backbone 2.1-2.3 s, transformer 3.7-4.0 s);
40k 21.5 s, peak RSS 4.95 GB. Those were measured on the 2026-12-14 machine; the ratio depends on the
CPU, so experiments/bench_official.py times both sides in one run on the machine at hand.
"""

from __future__ import annotations

from harness import bench_parser, emit, in_process, peak_rss_mb, time_calls, timed

# official GeoTransformer forward on these very pairs, torch CPU 2 threads (experiments/bench_official.py
# --modes forward; median; 20k: the mean of its two rounds)
REFERENCE_S = {5000: 0.986, 20000: 6.525, 40000: 21.488}


def measure(points: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from psreg_jax.data.synthetic import fragment_pair
    from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, collate_pairs
    from psreg_jax.registration.inference import init_variables, registration_fn
    from psreg_jax.model.geotransformer import ModelConfig

    ref, src, _ = fragment_pair(points, seed=points)
    batch = collate_pairs([build_pair_pyramid(ref, src, PyramidConfig())], BucketRule(128))
    config = ModelConfig()
    variables = init_variables(config, batch)
    fn = registration_fn(config)
    compiled, compile_s = timed(lambda: fn.lower(variables, batch).compile())
    temp = compiled.memory_analysis().temp_size_in_bytes
    timing = time_calls(lambda: compiled(variables, batch), repeats, warmup=1)
    out = jax.block_until_ready(compiled(variables, batch))
    return {
        "points": points,
        "ref_points": int(ref.shape[0]), "src_points": int(src.shape[0]),
        "superpoints": [int(x) for x in np.asarray(batch.pyramid.lengths)[0, :, -1]],
        **timing.row(),  # min_ms: on a noisy machine the least disturbed run
        "compile_s": round(compile_s, 2),
        "xla_temp_mb": round(temp / 2**20, 1),
        "peak_rss_mb": peak_rss_mb(),
        "num_correspondences": int(np.asarray(out.num_correspondences)[0]),
        "reference_ms": REFERENCE_S[points] * 1e3 if points in REFERENCE_S else None,
    }


def measure_batched(points: int, batches: list[int], repeats: int) -> list[dict]:
    import jax

    from psreg_jax.data.synthetic import fragment_pair
    from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, collate_pairs
    from psreg_jax.geometry.pyramid import pair_bucket_sizes
    from psreg_jax.registration.inference import init_variables, registration_fn
    from psreg_jax.model.geotransformer import ModelConfig

    pairs = [build_pair_pyramid(*fragment_pair(points, seed=points + i)[:2], PyramidConfig()) for i in range(max(batches))]
    sizes = pair_bucket_sizes(pairs, BucketRule(128))
    config = ModelConfig()
    fn = registration_fn(config)
    one = [collate_pairs([p], sizes=sizes) for p in pairs]
    variables = init_variables(config, one[0])
    single = fn.lower(variables, one[0]).compile()
    rows = []
    for b in batches:
        batch = collate_pairs(pairs[:b], sizes=sizes)
        compiled = fn.lower(variables, batch).compile()
        together = time_calls(lambda: compiled(variables, batch), repeats)
        apart = time_calls(lambda: [jax.block_until_ready(single(variables, x)) for x in one[:b]], repeats)
        rows.append({"points": points, "batch": b, "batched_ms": round(together.median_ms, 1),
                     "one_at_a_time_ms": round(apart.median_ms, 1),
                     "pairs_per_s": round(b / together.median_ms * 1e3, 2),
                     "pairs_per_s_one_at_a_time": round(b / apart.median_ms * 1e3, 2),
                     "gain": round(apart.median_ms / together.median_ms, 2)})
    return rows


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
    parser = bench_parser(__doc__, repeats=5, allocator=True)
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 40000])
    parser.add_argument("--superpoint-scan", action="store_true")
    parser.add_argument("--batched", type=int, nargs="+", metavar="B", help="pairs per call instead (e.g. 1 4 8)")
    parser.add_argument("--batched-points", type=int, default=5000)
    args = parser.parse_args(argv)
    if args.batched:
        rows = in_process("bench_inference:measure_batched", args.batched_points, args.batched, args.repeats)
        emit(rows, args.json, [("points", ""), ("batch", ""), ("batched_ms", ".0f"), ("one_at_a_time_ms", ".0f"),
                               ("pairs_per_s", ".2f"), ("pairs_per_s_one_at_a_time", ".2f"), ("gain", ".2f")])
        return
    rows = []
    for n in args.sizes:  # a fresh process per size, so peak RSS belongs to that size alone
        for alloc in args.allocator:
            rows.append({**in_process("bench_inference:measure", n, args.repeats, allocator=alloc), "allocator": alloc})
    for r in rows:
        r["speedup"] = round(r["reference_ms"] / r["median_ms"], 1) if r["reference_ms"] else None
    scan = superpoint_scan() if args.superpoint_scan else None
    if args.json:
        emit(rows if scan is None else rows + [{"superpoint_scan": scan}], True)
        return
    emit(rows, False, [("points", ""), ("allocator", ""), ("superpoints", ""), ("median_ms", ".0f"),
                       ("compile_s", ".1f"), ("xla_temp_mb", ".0f"), ("peak_rss_mb", ".0f"), ("reference_ms", ""),
                       ("speedup", "")])
    if scan:
        print("\ntransformer temporary memory vs superpoints (per cloud pair):")
        emit(scan, False, [("superpoints", ""), ("transformer_temp_mb", ".1f"), ("dense_embedding_mb", ".0f")])

if __name__ == "__main__":
    main()
