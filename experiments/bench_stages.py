"""Benchmark: every stage of the forward and of the training step against this machine's roofline.

    python experiments/bench_stages.py [--sizes 5000 20000] [--repeats 5] [--json]

Per size (a synthetic 3DMatch-like pair of ~N points per cloud, random weights, the 3DMatch
GeoTransformer config, as bench_inference), each stage jitted on its own, on the inputs the stage
before it produced: the KPConv-FPN backbone, the geometric transformer (structure embedding,
attention, FFNs), superpoint matching, the patches' Sinkhorn and the top-k + LGR; then the forward
and backward of each trained stage (the gradient of the sum of its outputs with respect to its
parameters and float inputs, as the training step differentiates them; matching and LGR run under
stop_gradient there). Each row: the median time, XLA's own count of the compiled stage's FLOPs and
bytes accessed (`compiled.cost_analysis()`; XLA sees no FLOPs inside the CPU kernels, so the
count comes from the same stage compiled without them, model.cpu_kernels = "off"), the rates they imply, and the fraction of this
machine's roofline: peak FLOP/s from a float32 GEMM and peak bytes/s from a streaming multiply-add,
both measured in the same process first. `bound` names the roof that limits the stage at its
arithmetic intensity (FLOPs / byte), and `of_roof` is the achieved rate over that attainable one
(min(peak FLOP/s, intensity x peak bytes/s)). The whole jitted forward is the last row: the sum of
the stages against it shows what fusing across stages gains.
"""

from __future__ import annotations

from harness import bench_parser, emit, in_process, time_calls


def _cost(compiled) -> tuple[float, float]:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older JAX: one dict per computation
        cost = cost[0] if cost else {}
    return float(cost.get("flops", 0.0)), float(cost.get("bytes accessed", 0.0))


def machine_peaks(repeats: int) -> dict:
    """Peak float32 GEMM FLOP/s (4096^2 x 4096) and streaming bytes/s (y = a x + b over 256 MB)."""
    import jax
    import jax.numpy as jnp

    n = 4096
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    gemm = jax.jit(lambda x, y: x @ y).lower(a, b).compile()
    t_gemm = time_calls(lambda: gemm(a, b), repeats).min_ms / 1e3
    x = jnp.ones((2**26,), jnp.float32)
    stream = jax.jit(lambda v: 1.0001 * v + 1.0).lower(x).compile()
    t_stream = time_calls(lambda: stream(x), repeats).min_ms / 1e3
    return {"peak_gflops": round(2 * n**3 / t_gemm / 1e9, 1), "peak_gbs": round(2 * x.size * 4 / t_stream / 1e9, 1)}


def grad_of(fn, argnums=(0, 1)):
    """d sum(fn's float outputs) / d (its parameters, its float inputs)."""
    import jax
    import jax.numpy as jnp

    def loss(*args):
        leaves = jax.tree.leaves(fn(*args))
        return sum(jnp.sum(x.astype(jnp.float32)) for x in leaves if jnp.issubdtype(x.dtype, jnp.floating))
    return jax.grad(loss, argnums=argnums)


def _row(name: str, compiled, args, repeats: int, peaks: dict, cost: tuple[float, float]) -> dict:
    t = time_calls(lambda: compiled(*args), repeats)
    flops, nbytes = cost
    s = t.median_ms / 1e3
    intensity = flops / nbytes if nbytes else float("inf")
    attainable = min(peaks["peak_gflops"], intensity * peaks["peak_gbs"]) * 1e9
    bound = "compute" if peaks["peak_gflops"] <= intensity * peaks["peak_gbs"] else "memory"
    return {"stage": name, "median_ms": round(t.median_ms, 2), "gflop": round(flops / 1e9, 3),
            "mbytes": round(nbytes / 2**20, 1), "gflops": round(flops / s / 1e9, 2),
            "gbs": round(nbytes / s / 1e9, 2), "flop_per_byte": round(intensity, 2), "bound": bound,
            "of_roof": round(flops / s / attainable, 3) if attainable > 0 and flops else None}


def measure(points: int, repeats: int) -> list[dict]:
    import dataclasses

    import jax
    import jax.numpy as jnp

    from psreg_jax.data.synthetic import fragment_pair
    from psreg_jax.geometry import BucketRule, PyramidConfig, build_pair_pyramid, collate_pairs
    from psreg_jax.registration.inference import init_variables, registration_fn
    from psreg_jax.model.backbone import KPConvFPN
    from psreg_jax.model.config import ModelConfig
    from psreg_jax.model.geotransformer import patch_assignment, patch_registration
    from psreg_jax.model.matching import superpoint_matching
    from psreg_jax.model.transformer import GeometricTransformer

    peaks = machine_peaks(repeats)
    ref, src, _ = fragment_pair(points, seed=points)
    batch = collate_pairs([build_pair_pyramid(ref, src, PyramidConfig())], BucketRule(128))
    cfg = ModelConfig()
    variables = init_variables(cfg, batch)
    params, constants = variables["params"], variables["constants"]
    pyramid = jax.tree.map(jnp.asarray, batch.pair(0).pyramid)
    alpha = params["optimal_transport"]["alpha"]

    def stages(cfg):
        def backbone(p, pyr):
            return KPConvFPN(cfg).apply({"params": p, "constants": constants["backbone"]}, pyr)

        def transformer(p, feats_c):
            out, _ = GeometricTransformer(cfg).apply({"params": p}, pyramid.points[-1], feats_c, pyramid.masks[-1])
            return out

        def matching(out_c):
            norm = out_c / jnp.maximum(jnp.linalg.norm(out_c, axis=-1, keepdims=True), 1e-12)
            valid = pyramid.node_masks & pyramid.masks[-1]
            return superpoint_matching(norm[0], norm[1], valid[0], valid[1], cfg.num_correspondences,
                                       cfg.dual_normalization)

        def sinkhorn(a, feats_f, ref_idx, src_idx, corr_valid):
            return patch_assignment(cfg, pyramid, pyramid.points[cfg.fine_stage], feats_f, ref_idx, src_idx,
                                    corr_valid, a)

        def lgr(patches):
            return patch_registration(cfg, patches)

        return {"backbone": backbone, "transformer": transformer, "superpoint matching": matching,
                "patches + Sinkhorn": sinkhorn, "top-k + LGR": lgr,
                "backbone fwd+bwd": grad_of(backbone, 0), "transformer fwd+bwd": grad_of(transformer),
                "patches + Sinkhorn fwd+bwd": grad_of(sinkhorn)}

    run, count = stages(cfg), stages(dataclasses.replace(cfg, cpu_kernels="off"))
    rows = []

    def stage(name, *args):
        compiled = jax.jit(run[name]).lower(*args).compile()
        # XLA counts no FLOPs inside the CPU kernels (custom calls): the count is the same stage's without them
        twin = jax.jit(count[name]).lower(*args).compile() if cfg.kernel_impl() == "kernel" else compiled
        rows.append({"points": points, **_row(name, compiled, args, repeats, peaks, _cost(twin))})
        return compiled(*args)

    feats_c, feats_f = stage("backbone", params["backbone"], pyramid)
    out_c = stage("transformer", params["transformer"], feats_c)
    ref_idx, src_idx, _, corr_valid = stage("superpoint matching", out_c.astype(jnp.float32))
    fine = (alpha, feats_f.astype(jnp.float32), ref_idx, src_idx, corr_valid)
    patches = stage("patches + Sinkhorn", *fine)
    stage("top-k + LGR", patches)
    stage("backbone fwd+bwd", params["backbone"], pyramid)
    stage("transformer fwd+bwd", params["transformer"], feats_c)
    stage("patches + Sinkhorn fwd+bwd", *fine)
    whole = registration_fn(cfg).lower(variables, batch).compile()
    twin = registration_fn(dataclasses.replace(cfg, cpu_kernels="off")).lower(variables, batch).compile()
    rows.append({"points": points, **_row("whole forward (one jit)", whole, (variables, batch), repeats, peaks,
                                          _cost(twin))})
    forward = [r for r in rows if r["stage"] in ("backbone", "transformer", "superpoint matching",
                                                  "patches + Sinkhorn", "top-k + LGR")]
    rows.append({"points": points, "stage": "sum of the forward stages",
                 "median_ms": round(sum(r["median_ms"] for r in forward), 2)})
    for r in rows:
        r.update(peaks)
    return rows


def main(argv=None):
    parser = bench_parser(__doc__, repeats=5)
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000])
    args = parser.parse_args(argv)
    rows = []
    for n in args.sizes:  # a fresh process per size
        rows += in_process("bench_stages:measure", n, args.repeats)
    emit(rows, args.json, [("points", ""), ("stage", "<"), ("median_ms", ".1f"), ("gflop", ".2f"), ("mbytes", ".0f"),
                           ("gflops", ".1f"), ("gbs", ".1f"), ("flop_per_byte", ".1f"), ("bound", ""),
                           ("of_roof", ".2f")])
    if not args.json and rows:
        print(f"\npeaks measured first in each process: {rows[0]['peak_gflops']} GFLOP/s (float32 GEMM), "
              f"{rows[0]['peak_gbs']} GB/s (streaming multiply-add)")


if __name__ == "__main__":
    main()
