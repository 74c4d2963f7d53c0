"""Benchmark: input-pipeline throughput (pairs/s) with 0, 1, 2 grain workers.

    python experiments/bench_pipeline.py [--workers 0 1 2] [--batches 12] [--settings ...]
        [--prior-model random|EXPORT] [--json]

Settings: "3dmatch" = ~20k-point synthetic fragment pairs with the 3DMatch pyramid (the real
3DMatch training pairs are capped at 30k points); "modelnet" = 717-point pairs with the ModelNet
pyramid (3 stages, 0.05 m, patches of 128); "objects" / "scans" = the packaged real data
(ModelNet protocol over the pybullet meshes / the PCL scan fragments, ~16k points; run
`python -m psreg_jax.data.fetch` first). Augmentation, pyramid, ground-truth node
correspondences, fine targets and ground-truth priors included; batch size 1; "demo" = the
packaged objects with configs/demo.py's pyramid. --prior-model adds rows with
prior.train_source = model (the first model registers every augmented pair in the pipeline, then
PEAL's safeguard): an export of a prior model, or `random` = a GeoTransformer of the setting's own
config with random weights (the cost is the same). Rows: `points` = points per cloud, `prior` (gt
or model), `median_ms` = milliseconds per pair.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

from psreg_jax.config import config_with
from psreg_jax.data.pipeline import make_dataset
from psreg_jax.data.synthetic import SyntheticPairs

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
    from psreg_jax.inference import init_variables

    surface = apply_overrides(cfg.surface(), ["model.moe='none'", "model.one_way_attention=False",
                                              "prior.train_source='none'", "prior.eval_source='none'"])
    from psreg_jax.config import translate

    geotr = translate(surface)
    s = source[0]
    batch = collate_pairs([build_pair_pyramid(s["ref_points"], s["src_points"], geotr.pyramid)], geotr.bucket)
    variables = jax.tree.map(np.asarray, init_variables(geotr.model, batch))
    return str(export_params(out, variables, surface, "random-weight prior model (benchmark)"))


def measure(setting: str, workers: int, batches: int, prior_model: str | None = None) -> dict:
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
    it = iter(make_dataset(source, cfg))
    next(it)  # start-up (workers, numba kernels)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    dt = time.perf_counter() - t0
    if hasattr(it, "close"):
        it.close()
    return {"setting": setting, "workers": workers, "points": points, "prior": "gt" if prior_model is None else "model",
            "pairs_per_s": round(batches / dt, 2), "median_ms": round(dt / batches * 1e3, 1)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--batches", type=int, default=12)
    parser.add_argument("--settings", nargs="+", default=[*SETTINGS, "objects", "scans"])
    parser.add_argument("--prior-model", help="also time prior.train_source=model: an export, or 'random'")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    priors = [None] + ([args.prior_model] if args.prior_model else [])
    rows = [measure(s, w, args.batches, p) for s in args.settings for w in args.workers for p in priors]
    if args.json:
        print(json.dumps(rows))
        return
    print(f"{'setting':>9} {'workers':>8} {'points':>7} {'prior':>6} {'pairs/s':>8} {'ms/pair':>8}")
    for r in rows:
        print(f"{r['setting']:>9} {r['workers']:>8} {r['points']:>7} {r['prior']:>6} {r['pairs_per_s']:>8.2f} "
              f"{r['median_ms']:>8.1f}")


if __name__ == "__main__":
    main()
