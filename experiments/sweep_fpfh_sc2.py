"""FPFH + RANSAC against FPFH + spectral consistency (SC2-PCR's estimator) on a validation split,
on the same FPFH settings, RR as 3DMatch scores it (non-consecutive pairs, scene mean).

    python experiments/sweep_fpfh_sc2.py --dataset packaged_scans --split val --max-pairs 60 \
        --settings 0.05,2,5,centroid 0.025,2,8,centroid [--max-correspondences 3000] [--max-points 0 2000]
        [--json out.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np
from tqdm.auto import tqdm

from psreg_jax import baselines
from psreg_jax.config import config_with
from psreg_jax.data.registry import make_source
from psreg_jax.data.subsets import pair_subset
from psreg_jax.metrics import rmse_under, rotation_error_deg, threedmatch_recall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="packaged_scans")
    ap.add_argument("--root", default="")
    ap.add_argument("--split", default="val")
    ap.add_argument("--max-pairs", type=int, default=60)
    ap.add_argument("--settings", nargs="+", default=["0.05,2,5,centroid"], help="voxel,normal_factor,feature_factor,orient")
    ap.add_argument("--max-correspondences", type=int, nargs="+", default=[3000])
    ap.add_argument("--max-points", type=int, nargs="+", default=[0],
                    help="the adaptive voxel's cap (baselines.adaptive_voxel; 0 = the fixed voxel)")
    ap.add_argument("--no-ransac", action="store_true")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.split in ("3DMatch", "3DLoMatch", "test"):
        raise SystemExit("a test split chooses nothing: sweep on a validation split")
    cfg = config_with(f"data.dataset={args.dataset}", f"data.root={args.root}", "data.eval_splits=()")
    source = make_source(cfg, args.split, train=False)
    indices = pair_subset(source, args.max_pairs)
    samples = [source[int(i)] for i in indices]
    meta = ([s["scene"] for s in samples], [s["ref_frame"] for s in samples], [s["src_frame"] for s in samples])
    rows = []
    for setting, cap in itertools.product(args.settings, args.max_points):
        v, nf, ff, orient = setting.split(",")
        v, nf, ff = float(v), float(nf), float(ff)
        methods = [] if args.no_ransac else [("ransac", None)]
        methods += [("sc2", k) for k in args.max_correspondences]
        for name, k in methods:
            ok, rre, secs = [], [], 0.0
            for s in tqdm(samples, desc=f"{name} {setting} {k or ''}", leave=False):
                t0 = time.perf_counter()
                if name == "ransac":
                    t = baselines.fpfh_ransac(s["ref_points"], s["src_points"], v, 50000, 0.999, 0, nf, ff, orient, cap)
                else:
                    t = baselines.fpfh_sc2(s["ref_points"], s["src_points"], v, nf, ff, orient, k, cap)
                secs += time.perf_counter() - t0
                ok.append(rmse_under(t, s["transform"], s["src_points"]) < cfg.eval.rr_rmse)
                rre.append(rotation_error_deg(t[:3, :3], s["transform"][:3, :3]))
            rr = threedmatch_recall(ok, *meta)
            rows.append({"estimator": name, "setting": setting, "max_correspondences": k, "max_points": cap, "rr": rr["rr"],
                         "rr_pairs": rr["rr_pairs"], "pairs": len(ok), "scored": rr["rr_scored"],
                         "rre_median": float(np.median(rre)), "s_per_pair": secs / len(ok)})
            print(f"| {name} | {setting} | {k or '-'} | {cap} | {100 * rr['rr']:.1f} % | {100 * rr['rr_pairs']:.1f} % | "
                  f"{np.median(rre):.1f} | {secs / len(ok):.2f} |", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"dataset": args.dataset, "split": args.split, "pairs": len(samples), "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
