"""The default `psreg_jax.register(src, ref)` against tuned FPFH + RANSAC, warm, pair by pair, in one
process: object pairs (packaged objects, ModelNet protocol crops, in any pose or within 45 degrees)
and scan pairs (DATASET:SPLIT:N: whole fragments of packaged real scans or rendered rooms, each
cloud thinned at random to at most N points), with each set's success for both methods.

    python experiments/bench_register.py [--object-split furniture_val] [--object-pairs 16]
        [--pose any near] [--scans packaged_scans:val:5000 rooms:val:20000] [--scan-pairs 16] [--json]

Per pair the two methods run one after the other on the same clouds (the order alternates), after
one untimed warm-up registration per set. The persistent compile cache is on, as the CLI has it
(`--compile-cache`, default auto): each new padded shape compiles once, and a second run finds
every shape the first one compiled (the figures users see once a shape has been seen). FPFH + RANSAC runs with the settings the config files were tuned to on their
validation splits (configs/objects.py, configs/scans.py, configs/rooms.py: printed with the
rows), 50k iterations.
Success: objects RRE < 5 deg and RTE < 0.1 x the object's radius (the evaluator's); scans RR
(RMSE < 0.2 m) over the non-consecutive pairs, per scene, then the mean of scenes.
"""

from __future__ import annotations

import pathlib
import statistics
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from harness import REPO, bench_parser, emit  # noqa: E402

import psreg_jax  # noqa: E402
from psreg_jax import baselines  # noqa: E402
from psreg_jax.config import apply_overrides, load_config_file, translate  # noqa: E402
from psreg_jax.data.registry import make_source  # noqa: E402
from psreg_jax.data.subsets import pair_subset  # noqa: E402
from psreg_jax.eval.runner import estimate_metrics  # noqa: E402
from psreg_jax.metrics import threedmatch_recall  # noqa: E402
from psreg_jax.runtime.compile_cache import enable_compile_cache  # noqa: E402


def fpfh_settings(cfg) -> dict:
    e = cfg.eval
    return {"voxel": e.fpfh_voxel, "normal_factor": e.fpfh_normal_factor, "feature_factor": e.fpfh_feature_factor,
            "orient": e.fpfh_orient, "iterations": e.ransac_iterations}


def fpfh(cfg, ref, src, orient: str | None = None) -> np.ndarray:
    s = fpfh_settings(cfg)
    return baselines.fpfh_ransac(ref, src, s["voxel"], s["iterations"], cfg.eval.ransac_confidence, 0,
                                 s["normal_factor"], s["feature_factor"], orient or s["orient"])


def thin(points: np.ndarray, n: int | None, seed: int) -> np.ndarray:
    if not n or len(points) <= n:
        return points
    return points[np.sort(np.random.default_rng(seed).choice(len(points), n, replace=False))]


def run_set(label: str, cfg, samples, fpfh_orient: str | None = None) -> list[dict]:
    """One row per method: median / mean / max seconds a pair and the set's success."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        psreg_jax.register(samples[0]["src_points"], samples[0]["ref_points"])  # compiles, untimed
        rows = {"register()": [], "FPFH + RANSAC": []}
        for i, s in enumerate(samples):
            order = ("register()", "FPFH + RANSAC") if i % 2 == 0 else ("FPFH + RANSAC", "register()")
            for method in order:
                t0 = time.perf_counter()
                if method == "register()":
                    t = psreg_jax.register(s["src_points"], s["ref_points"]).transform
                else:
                    t = fpfh(cfg, s["ref_points"], s["src_points"], fpfh_orient)
                seconds = time.perf_counter() - t0
                rows[method].append({**estimate_metrics(cfg, np.asarray(t, np.float64), s), "time_s": seconds,
                                     "scene": s.get("scene", ""), "ref_frame": s.get("ref_frame", -1),
                                     "src_frame": s.get("src_frame", -1)})
    out = []
    for method, rs in rows.items():
        times = [r["time_s"] for r in rs]
        ok = np.array([r["success"] for r in rs], np.float64)
        if cfg.data.kind == "objects":
            success = float(ok.mean())
        else:
            success = threedmatch_recall(ok, [r["scene"] for r in rs], [r["ref_frame"] for r in rs],
                                         [r["src_frame"] for r in rs])["rr"]
        out.append({"set": label, "method": method, "pairs": len(rs), "median_s": statistics.median(times),
                    "mean_s": statistics.fmean(times), "max_s": max(times), "success": success})
    reg, ref = out
    reg["x_fpfh_median"] = reg["median_s"] / ref["median_s"]
    return out


def main(argv=None) -> int:
    ap = bench_parser(__doc__, repeats=None)
    ap.add_argument("--object-split", default="furniture_val")
    ap.add_argument("--object-pairs", type=int, default=16, help="0: no object set")
    ap.add_argument("--pose", nargs="+", default=["any", "near"], choices=["any", "near"])
    ap.add_argument("--p-keep", type=float, default=0.7, help="the ModelNet protocol's crop (0.7; 0.5: ModelLoNet)")
    ap.add_argument("--scans", nargs="*", default=["packaged_scans:val:5000", "rooms:val:20000"],
                    help="DATASET:SPLIT:N scan sets (packaged_scans or rooms; N: at most N points a cloud, 0: whole)")
    ap.add_argument("--scan-pairs", type=int, default=16)
    ap.add_argument("--compile-cache", default="auto", help="auto | off | a folder (as psreg-register's)")
    args = ap.parse_args(argv)
    enable_compile_cache(args.compile_cache)
    o3d = baselines._open3d()  # its C++ warnings go to stdout, where --json prints
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    rows = []
    if args.object_pairs:
        for pose in args.pose:
            c = apply_overrides(load_config_file(REPO / "configs" / "objects.py"),
                                [f"data.pose={'so3' if pose == 'any' else 'modelnet45'}",
                                 f"data.p_keep=({args.p_keep}, {args.p_keep})"])
            cfg = translate(c)
            source = make_source(cfg, args.object_split, train=False)
            samples = [source[i] for i in range(min(args.object_pairs, len(source)))]
            # any pose: pose-independent normals for the baseline (its Open3D normals depend on the pose)
            orient = "centroid" if pose == "any" else cfg.eval.fpfh_orient
            rows += run_set(f"objects {args.object_split}, {pose} pose, p_keep {args.p_keep}", cfg, samples, orient)
            print(f"# FPFH + RANSAC (objects, {pose} pose): {dict(fpfh_settings(cfg), orient=orient)}",
                  file=sys.stderr)
    for spec in args.scans:
        dataset, split, n = spec.split(":")
        config_file = {"packaged_scans": "scans.py", "rooms": "rooms.py"}[dataset]
        cfg = translate(load_config_file(REPO / "configs" / config_file))
        source = make_source(cfg, split, train=False)
        whole = [source[int(i)] for i in pair_subset(source, args.scan_pairs)]
        n = int(n)
        samples = [{**s, "src_points": thin(s["src_points"], n, 2 * k), "ref_points": thin(s["ref_points"], n, 2 * k + 1)}
                   for k, s in enumerate(whole)]
        rows += run_set(f"{dataset} {split}, {'whole' if not n else f'<= {n} points'}", cfg, samples)
        print(f"# FPFH + RANSAC ({dataset}): {fpfh_settings(cfg)}", file=sys.stderr)
    emit(rows, args.json, [("set", "<48"), ("method", "<14"), ("pairs", ">5"), ("median_s", ">8.3f"),
                           ("mean_s", ">8.3f"), ("max_s", ">8.3f"), ("success", ">7.3f"), ("x_fpfh_median", ">6.1f")])
    return 0


if __name__ == "__main__":
    sys.exit(main())
