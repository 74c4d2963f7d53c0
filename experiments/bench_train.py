"""Training-step benchmark: one full step (forward, losses, backward, Adam) of a config on given pairs.

    python experiments/bench_train.py [--config CFG ...] [--sizes 5000 20000] [--pair NPZ] [--json]
        [--repeats 5] [--epoch-shapes] [--dataset-pair] [--devices 1 2 4] [--dtype float32 bfloat16]
        [--expert-parallel K]

Rows: for each config (default: configs/geotransformer_3dmatch.py and configs/3dmatch.py on the
benchmark pairs `fragment_pair(n, seed=n)`, the pairs of shared/spec/peer_timings.md; configs/demo.py
on a packaged object and configs/packaged_scans.py on a packaged scan pair when the packaged data
is fetched), the step's median after compile (`step_ms`), with the input pipeline (preprocessing +
collate of the pair, then the step: `step_with_pipeline_ms`), steps/s, compile s, peak RSS, and
with --epoch-shapes the distinct padded shapes the config's bucket rule gives over one epoch of its
dataset (packaged data) or over a 3DMatch-like size spread (15k-30k points, synthetic).
`--pair NPZ` (arrays ref, src [N, 3] float32, transform [4, 4] src -> ref) times that pair instead.
Single given pairs (fragment_pair, --pair) are padded by the bucket multiple, not a config's ladder
(`pyramid.bucket_shapes`, fitted to a dataset); --epoch-shapes counts with the config's own rule.
Each row runs in a fresh process, so peak RSS and compile time belong to it alone.
--allocator mimalloc system: one row per malloc (default mimalloc, as the entry points run: see
psreg_jax/runtime/allocator.py; `system` is glibc's, which re-faults XLA's per-step buffers).
--devices N ...: one row per device count, a global batch of N copies of the pair (one per
device; on a CPU-only machine N forced host devices share the same cores, so this shows the
sharding's overhead, not a speed-up) and `pairs_per_s`; --dtype: model.dtype per row;
--expert-parallel K: experts sharded over K of the devices (MoE configs).
The official figures quoted beside ours (`official_step_ms`) are the official code's on the same
pairs, measured with experiments/bench_official.py on a 2-core machine. The ratio depends on the CPU; experiments/bench_official.py times
the official code and ours side by side in one run on the machine at hand.
"""

from __future__ import annotations

import os
import pathlib

from harness import REPO, bench_parser, emit, in_process, peak_rss_mb, time_calls, timed

# the official GeoTransformer training step on these pairs (median of its 2-3 runs, 2 cores), ms
OFFICIAL_STEP_MS = {("geotransformer_3dmatch", 5000): 1318, ("geotransformer_3dmatch", 20000): 12245}


def _has_gpu() -> bool:
    import importlib.util

    return any(importlib.util.find_spec(m) is not None for m in ("jax_cuda12_plugin", "jax_cuda13_plugin"))


def _pair_sample(spec: dict):
    import numpy as np

    if spec["kind"] == "npz":
        with np.load(spec["path"]) as z:
            return {"ref_points": z["ref"].astype(np.float64), "src_points": z["src"].astype(np.float64),
                    "transform": z["transform"].astype(np.float64), "index": 0}
    if spec["kind"] == "fragment":
        from psreg_jax.data.synthetic import fragment_pair

        ref, src, t = fragment_pair(spec["points"], seed=spec["points"])
        return {"ref_points": ref, "src_points": src, "transform": t, "index": 0}
    return spec["source"][0]


def _epoch_shapes(cfg, source) -> dict:
    """Distinct padded shapes (per-stage bucket sizes) over the pairs of `source` and the padding."""
    from psreg_jax.geometry import build_pair_pyramid
    from psreg_jax.geometry.pyramid import pair_bucket_sizes

    shapes, real, padded = set(), 0, 0
    for i in range(len(source)):
        s = source[i]
        pair = build_pair_pyramid(s["ref_points"], s["src_points"], cfg.pyramid)
        sizes = tuple(pair_bucket_sizes([pair], cfg.bucket))
        shapes.add(sizes)
        real += max(pair.ref.lengths[0], pair.src.lengths[0])
        padded += sizes[0]
    return {"epoch_shapes": len(shapes), "epoch_pairs": len(source),
            "padding_overhead": round(padded / max(real, 1) - 1.0, 3)}


class _SizeSpread:
    """12 synthetic 3DMatch-like pairs of 15k-30k points per fragment (for --epoch-shapes)."""

    def __init__(self):
        self.sizes = [15000 + 1364 * k for k in range(12)]

    def __len__(self):
        return len(self.sizes)

    def __getitem__(self, i):
        from psreg_jax.data.synthetic import fragment_pair

        ref, src, t = fragment_pair(self.sizes[i], seed=i)
        return {"ref_points": ref, "src_points": src, "transform": t}


def measure(config_path: str, spec: dict, repeats: int, epoch_shapes: bool) -> dict:
    import jax
    import numpy as np

    from psreg_jax.config import apply_overrides, load_config_file, translate
    from psreg_jax.data.pipeline import collate, preprocess
    from psreg_jax.runtime import distributed
    from psreg_jax.runtime.allocator import active_allocator
    from psreg_jax.runtime.distributed import training_mesh
    from psreg_jax.training import initial_state, make_optimizer, make_train_step, put_state

    devices = spec.get("devices", 1)
    overrides = [f"data.batch_size={devices}", f"model.dtype={spec.get('dtype', 'float32')}",
                 f"mesh.expert_parallel={spec.get('expert_parallel', 1)}"]
    surface = apply_overrides(load_config_file(config_path), overrides)
    epoch_cfg = translate(surface)
    if spec["kind"] in ("fragment", "npz"):  # one given pair: padded tightly, not to a dataset's ladder
        surface = apply_overrides(surface, ["pyramid.bucket_shapes=()"])
    cfg = translate(surface)
    source = None
    if spec["kind"] == "dataset":
        from psreg_jax.data.registry import make_source

        source = make_source(cfg, cfg.data.train_split, train=False)
        spec = {**spec, "source": source}
    sample = _pair_sample(spec)
    if cfg.prior.train_source in ("file", "model"):
        # a first model's estimate stands in as the ground truth: the same prior arrays and safeguard work
        sample = {**sample, "prior_transform": np.asarray(sample["transform"], np.float64)}
    rng = np.random.default_rng(0)
    loaded = collate([preprocess(sample, rng, cfg)] * devices, cfg.bucket)
    tx = make_optimizer(cfg, 1000)
    state = initial_state(cfg, loaded, tx)
    if jax.device_count() != devices:
        raise SystemExit(f"bench_train: {jax.device_count()} devices here, the row asks for {devices}")
    mesh = training_mesh(devices, cfg.mesh.expert_parallel)
    state = put_state(state, distributed.state_shardings(state, mesh))
    step = make_train_step(cfg, tx, mesh, state)
    compiled, compile_s = timed(lambda: step.lower(state, loaded.batch).compile())
    holder = {"state": state}

    def one_step(batch):
        holder["state"], holder["metrics"] = compiled(holder["state"], batch)
        return holder["metrics"]

    steps = time_calls(lambda: one_step(loaded.batch), repeats, warmup=2)  # two warm-ups, as the official timing
    with_pipeline = time_calls(lambda: one_step(collate([preprocess(sample, rng, cfg)] * devices, cfg.bucket).batch),
                               max(repeats // 2, 1), warmup=0)
    metrics = holder["metrics"]
    median = steps.median_ms / 1e3
    points = int(max(len(sample["ref_points"]), len(sample["src_points"])))
    row = {"config": cfg.name, "points": points, "pair": spec.get("label", spec["kind"]),
           "step_ms": round(steps.median_ms, 1), "step_min_ms": round(steps.min_ms, 1),
           "step_with_pipeline_ms": round(with_pipeline.median_ms, 1),
           "steps_per_s": round(1.0 / median, 3), "compile_s": round(compile_s, 1),
           "devices": devices, "device_kind": jax.devices()[0].device_kind, "dtype": cfg.model.dtype,
           "expert_parallel": cfg.mesh.expert_parallel, "allocator": active_allocator(),
           "pairs_per_s": round(devices / median, 3),
           "peak_rss_mb": peak_rss_mb(),
           "loss": float(metrics["loss"]),
           "official_step_ms": OFFICIAL_STEP_MS.get((cfg.name, spec.get("points"))) if devices == 1 else None}
    if epoch_shapes:
        row.update(_epoch_shapes(epoch_cfg, source if source is not None else _SizeSpread()))
    return row


def default_rows(sizes) -> list[tuple[str, dict]]:
    rows = []
    for name in ("geotransformer_3dmatch", "3dmatch"):
        rows += [(str(REPO / "configs" / f"{name}.py"), {"kind": "fragment", "points": n, "label": f"fragment_pair({n})"})
                 for n in sizes]
    from psreg_jax.runtime.cache_dir import default_cache_dir

    cache = default_cache_dir()
    if (cache / "objects").is_dir():
        rows.append((str(REPO / "configs" / "demo.py"), {"kind": "dataset", "label": "packaged object 0"}))
    if (cache / "scans" / "metadata").is_dir():
        rows.append((str(REPO / "configs" / "packaged_scans.py"), {"kind": "dataset", "label": "packaged scan pair 0"}))
    return rows


def main(argv=None):
    parser = bench_parser(__doc__, repeats=5, allocator=True)
    parser.add_argument("--config", nargs="+", help="config files (default: see the module docstring)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[5000], help="fragment_pair sizes")
    parser.add_argument("--pair", help="an .npz pair (ref, src, transform) instead of the benchmark pairs")
    parser.add_argument("--dataset-pair", action="store_true",
                        help="time pair 0 of each config's own training dataset instead of the benchmark pairs")
    parser.add_argument("--epoch-shapes", action="store_true", help="also count compiled shapes over an epoch")
    parser.add_argument("--devices", type=int, nargs="+", default=[1],
                        help="device counts (forced host devices on CPU); global batch = one pair per device")
    parser.add_argument("--dtype", nargs="+", default=["float32"], choices=["float32", "bfloat16"])
    parser.add_argument("--expert-parallel", type=int, default=1, help="mesh.expert_parallel of every row")
    args = parser.parse_args(argv)
    if args.pair:
        specs = [{"kind": "npz", "path": args.pair, "label": pathlib.Path(args.pair).name}]
    elif args.dataset_pair:
        specs = [{"kind": "dataset", "label": "dataset pair 0"}]
    else:
        specs = [{"kind": "fragment", "points": n, "label": f"fragment_pair({n})"} for n in args.sizes]
    configs = [str(pathlib.Path(c).resolve()) for c in args.config or []]  # the rows run in the repository root
    jobs = [(c, s) for c in configs for s in specs] if configs else default_rows(args.sizes)
    if args.pair and not args.config:
        jobs = [(str(REPO / "configs" / "geotransformer_3dmatch.py"), specs[0])]
    jobs = [(c, {**s, "devices": n, "dtype": dt, "expert_parallel": args.expert_parallel, "allocator": a})
            for c, s in jobs for n in args.devices for dt in args.dtype for a in args.allocator]
    rows = []
    for cfg_path, spec in jobs:  # a fresh process per row
        env = {}
        if spec["devices"] > 1 and not _has_gpu():
            env["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={spec['devices']}"
        row = in_process("bench_train:measure", cfg_path, spec, args.repeats, args.epoch_shapes,
                         allocator=spec["allocator"], env=env, errors="row")
        if "error" in row:
            row = {"config": pathlib.Path(cfg_path).stem, "pair": spec["label"], "points": spec.get("points"),
                   "step_ms": None, **row}
        rows.append(row)
    for r in rows:
        r["ratio"] = round(r["official_step_ms"] / r["step_ms"], 2) if r.get("official_step_ms") and r["step_ms"] else None
    columns = [("config", ""), ("pair", ""), ("points", ""), ("devices", ""), ("dtype", ""), ("allocator", ""),
               ("step_ms", ".0f"), ("pairs_per_s", ".2f"), ("step_with_pipeline_ms", ".0f"), ("compile_s", ".1f"),
               ("peak_rss_mb", ".0f"), ("official_step_ms", ""), ("ratio", "")]
    if any("error" in r for r in rows):
        columns.append(("error", ""))
    if args.epoch_shapes:
        columns += [("epoch_shapes", ""), ("epoch_pairs", ""), ("padding_overhead", ".3f")]
    emit(rows, args.json, columns)

if __name__ == "__main__":
    main()
