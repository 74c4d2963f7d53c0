"""Benchmark: input-pipeline throughput (pairs/s) with 0, 1, 2 grain workers and reader options.

    python experiments/bench_pipeline.py [--workers 0 1 2] [--batches 12] [--settings ...]
        [--prior-model random|EXPORT] [--read-options 1:2 16:500] [--json]

Settings: "3dmatch" = ~20k-point synthetic fragment pairs with the 3DMatch pyramid (the real
3DMatch training pairs are capped at 30k points); "modelnet" = 717-point pairs with the ModelNet
pyramid (3 stages, 0.05 m, patches of 128); "objects" / "scans" = the packaged real data
(ModelNet protocol over the pybullet meshes / the PCL scan fragments, ~16k points; run
`psreg-fetch` first). Augmentation, pyramid, ground-truth node
correspondences, fine targets and ground-truth priors included; batch size 1; "demo" = the
packaged objects with configs/demo.py's pyramid. --prior-model adds rows with
prior.train_source = model (the first model registers every augmented pair in the pipeline, then
PEAL's safeguard): an export of a prior model, or `random` = a GeoTransformer of the setting's own
config with random weights (the cost is the same). Rows: `points` = points per cloud, `prior` (gt
or model), `median_ms` = milliseconds per pair.

--read-options THREADS:PREFETCH ...: one row per grain reader setting (data.read_threads,
data.prefetch; default 1:2, the configs' default; grain's own default is 16:500). Each row runs in
a fresh process and also gives `first_batch_s` (iterator start to the first batch), `contention`
(a fixed pure-Python workload on the main thread right after the first batch, as tracing a step
would be, relative to the same workload before the pipeline started) and `rss_mb` (resident size
2 s later), measured in a second process: the costs of reading far ahead that a training loop pays.
"""

from __future__ import annotations

import itertools
import pathlib
import time

from psreg_jax.config import config_with
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.synthetic import SyntheticPairs

from harness import bench_parser, emit, in_process, timed

SETTINGS = {  # points per cloud and the config overrides of each setting
    "3dmatch": (20000, ("pyramid.bucket_multiple=128",)),
    "modelnet": (717, ("pyramid.num_stages=3", "pyramid.init_voxel_size=0.05", "pyramid.neighbor_limits=(24, 24, 24)",
                       "pyramid.fine_stage=0", "pyramid.patch_size=128", "pyramid.bucket_multiple=64")),
}


def _packaged(setting, workers: int):
    from psreg_jax.config import load_config_file
    from psreg_jax.data.registry import make_source

    root = pathlib.Path(__file__).resolve().parents[1] / "configs"
    name = {"objects": "packaged_objects.py", "demo": "demo.py", "scans": "packaged_scans.py"}[setting]
    c = load_config_file(root / name)
    from psreg_jax.data.fetch import fetch

    fetch(only="scans" if setting == "scans" else "objects")  # a no-op once built
    cfg = config_with("data.batch_size=1", "seed=0", f"data.workers={workers}", "prior.train_source='gt'", base=c)
    source = make_source(cfg, "train", train=True)
    points = 717 if setting != "scans" else int(sum(len(source[i]["ref_points"]) for i in range(8)) / 8)
    return source, points, cfg


def random_prior_model(cfg, source, out) -> str:
    """An export of a GeoTransformer (no prior input) of cfg's architecture with random weights."""
    import jax
    import numpy as np

    from psreg_jax.checkpoints import export_params
    from psreg_jax.config import apply_overrides
    from psreg_jax.geometry import build_pair_pyramid, collate_pairs
    from psreg_jax.registration.inference import init_variables

    surface = apply_overrides(cfg.surface(), ["model.moe='none'", "model.one_way_attention=False",
                                              "prior.train_source='none'", "prior.eval_source='none'"])
    from psreg_jax.config import translate

    geotr = translate(surface)
    s = source[0]
    batch = collate_pairs([build_pair_pyramid(s["ref_points"], s["src_points"], geotr.pyramid)], geotr.bucket)
    variables = jax.tree.map(np.asarray, init_variables(geotr.model, batch))
    return str(export_params(out, variables, surface, "random-weight prior model (benchmark)"))


def _python_workload() -> float:
    """Seconds of a fixed pure-Python loop (holds the GIL, as tracing does)."""
    def loop():
        x = 0
        for i in range(2_000_000):
            x += i % 7
        return x

    return timed(loop)[1]


def _rss_mb() -> int:
    with open("/proc/self/status") as f:
        return int(f.read().split("VmRSS:")[1].split()[0]) // 1024


def measure(setting: str, workers: int, batches: int, prior_model: str | None = None,
            read_options: str = "1:2", mode: str = "throughput") -> dict:
    if setting in ("objects", "demo", "scans"):
        source, points, cfg = _packaged(setting, workers)
    else:
        points, overrides = SETTINGS[setting]
        cfg = config_with(*overrides, "data.batch_size=1", "seed=0", f"data.workers={workers}",
                          "prior.train_source='gt'")
        # ModelNet-size pairs: the generator's scale is arbitrary, so shrink the voxel instead
        source = SyntheticPairs(64, points=points, seed=1)
    if prior_model is not None:
        import tempfile

        if prior_model == "random":
            prior_model = random_prior_model(cfg, source, pathlib.Path(tempfile.mkdtemp()) / "prior.psreg")
        cfg = config_with("prior.train_source='model'", f"prior.model_checkpoint='{prior_model}'",
                          base=cfg.surface())
    threads, prefetch = (int(v) for v in read_options.split(":"))
    cfg = config_with(f"data.read_threads={threads}", f"data.prefetch={prefetch}", base=cfg.surface())
    row = {"setting": setting, "workers": workers, "read_options": read_options, "points": points,
           "prior": "gt" if prior_model is None else "model"}
    if mode == "contention":  # what reading ahead costs the main thread and memory
        alone = _python_workload()
        _, first_s = timed(lambda: next(iter(make_dataset(source, cfg))))
        row["first_batch_s"] = round(first_s, 2)
        row["contention"] = round(_python_workload() / alone, 2)
        time.sleep(2.0)
        row["rss_mb"] = _rss_mb()
        return row
    # numba kernels compiled (and the prior model loaded) in this process first; then timed from
    # the iterator's start: parallel readers prepare later pairs while the first one is prepared,
    # so timing from the first batch would flatter them
    list(itertools.islice(iter(make_dataset(source, config_with("data.read_threads=0", base=cfg.surface()))), 1))
    def read():
        it = iter(make_dataset(source, cfg))
        for _ in range(batches):
            next(it)

    _, dt = timed(read)
    return {**row, "pairs_per_s": round(batches / dt, 2), "median_ms": round(dt / batches * 1e3, 1)}


def measure_row(*args) -> dict:
    """One row: throughput and contention, each in a fresh process (threads, buffers and resident
    size of its own; a buffer filled during the contention probe would inflate the throughput)."""
    row = {}
    for mode in ("throughput", "contention"):
        row.update(in_process("bench_pipeline:measure", *args, mode))
    return row


def main(argv=None):
    parser = bench_parser(__doc__, repeats=None)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--batches", type=int, default=12)
    parser.add_argument("--settings", nargs="+", default=[*SETTINGS, "objects", "scans"])
    parser.add_argument("--prior-model", help="also time prior.train_source=model: an export, or 'random'")
    parser.add_argument("--read-options", nargs="+", default=["1:2"], metavar="THREADS:PREFETCH",
                        help="grain reader threads and prefetched batches per row (grain's default: 16:500)")
    args = parser.parse_args(argv)
    for r in args.read_options:
        if len(r.split(":")) != 2 or not all(v.isdigit() for v in r.split(":")):
            parser.error(f"--read-options {r!r}: expected THREADS:PREFETCH, e.g. 1:2")
    priors = [None] + ([args.prior_model] if args.prior_model else [])
    rows = [measure_row(s, w, args.batches, p, r) for s in args.settings for w in args.workers
            for p in priors for r in args.read_options]
    emit(rows, args.json, [("setting", ""), ("workers", ""), ("read_options", ""), ("points", ""), ("prior", ""),
                           ("pairs_per_s", ".2f"), ("median_ms", ".1f"), ("first_batch_s", ".2f"),
                           ("contention", ".2f"), ("rss_mb", "")])

if __name__ == "__main__":
    main()
