"""Benchmark evaluation of a model and the classical baselines on a config's evaluation splits.

Object datasets (modelnet, packaged_objects): RRE, RTE, Chamfer distance (Predator: squared NN
distances to the clean raw shape, both ways), success rate at RRE < 5 deg and RTE < 0.1 x object
radius. 3DMatch-like datasets (3dmatch, packaged_scans): FMR (IR >= 0.05), IR (0.1 m), RR (RMSE of
the source under T_gt^-1 T_est < 0.2 m, the training-time evaluator; the official gt.info recall
is `--score-logs`), for LGR and for RANSAC on the top-N correspondences (N = eval.ransac_samples).
Baselines in the same loop: Open3D FPFH + RANSAC (50k, 0.999) and point-to-plane ICP from identity.
"""

from __future__ import annotations

import json
import pathlib
import time
from typing import Any

import ml_collections
import numpy as np
from scipy.spatial import cKDTree

from psreg_jax.metrics import rotation_error_deg, translation_error

OBJECT_DATASETS = ("modelnet", "packaged_objects")


def chamfer_predator(t_est, t_gt, src, ref, raw) -> float:
    """Predator/RPM-Net modified Chamfer distance (squared NN distances) against the clean shape
    `raw` (reference frame)."""
    src_t = src @ t_est[:3, :3].T + t_est[:3, 3]
    m = t_est @ np.linalg.inv(t_gt)
    src_clean = raw @ m[:3, :3].T + m[:3, 3]
    return float(np.mean(cKDTree(raw).query(src_t)[0] ** 2) + np.mean(cKDTree(src_clean).query(ref)[0] ** 2))


def rmse_under(t_est, t_gt, src) -> float:
    a = src @ t_est[:3, :3].T + t_est[:3, 3]
    b = src @ t_gt[:3, :3].T + t_gt[:3, 3]
    return float(np.mean(np.linalg.norm(a - b, axis=1)))


def inlier_ratio(ref_c, src_c, t_gt, radius=0.1) -> float:
    if len(ref_c) == 0:
        return 0.0
    return float(np.mean(np.linalg.norm(src_c @ t_gt[:3, :3].T + t_gt[:3, 3] - ref_c, axis=1) < radius))


def ransac_on_correspondences(ref_c, src_c, distance: float, seed: int = 0) -> np.ndarray:
    """Open3D RANSAC (50k iterations, 0.999) over given correspondences (src -> ref)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(ref_c) < 3:
        return np.eye(4)
    o3d.utility.random.seed(seed)
    ref_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(ref_c, np.float64)))
    src_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src_c, np.float64)))
    idx = np.repeat(np.arange(len(ref_c), dtype=np.int32)[:, None], 2, axis=1)
    res = reg.registration_ransac_based_on_correspondence(
        src_pc, ref_pc, o3d.utility.Vector2iVector(idx), distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(50000, 0.999))
    return np.asarray(res.transformation)


def icp_point_to_plane(ref, src, distance: float, voxel: float) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    ref_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(ref, np.float64)))
    src_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src, np.float64)))
    ref_pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    res = reg.registration_icp(src_pc, ref_pc, distance, np.eye(4), reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(max_iteration=100))
    return np.asarray(res.transformation)


def pair_row(kind: str, c, method: str, t_est, sample, seconds: float, corr=None) -> dict[str, Any]:
    t_gt = np.asarray(sample["transform"], np.float64)
    row = {"method": method, "index": int(sample.get("index", -1)), "scene": str(sample.get("scene", "")),
           "ref_frame": int(sample.get("ref_frame", -1)), "src_frame": int(sample.get("src_frame", -1)),
           "rre": rotation_error_deg(t_est[:3, :3], t_gt[:3, :3]), "rte": translation_error(t_est[:3, 3], t_gt[:3, 3]),
           "time_s": seconds, "transform": np.asarray(t_est).tolist()}
    if kind == "objects":
        raw = np.asarray(sample["raw_points"], np.float64)
        scale = float(np.linalg.norm(raw - raw.mean(0), axis=1).max())
        row["cd"] = chamfer_predator(t_est, t_gt, sample["src_points"], sample["ref_points"], raw)
        row["success"] = bool(row["rre"] < c.eval.success_rre and row["rte"] < c.eval.success_rte * scale)
    else:
        row["rmse"] = rmse_under(t_est, t_gt, sample["src_points"])
        row["success"] = bool(row["rmse"] < 0.2)
        if corr is not None:
            row["ir"] = inlier_ratio(corr[0], corr[1], t_gt)
            row["num_corr"] = int(len(corr[0]))
    return row


def summarize(rows: list[dict], kind: str) -> dict[str, float]:
    if not rows:
        return {}
    g = lambda k: np.array([r[k] for r in rows], np.float64)  # noqa: E731
    out = {"pairs": len(rows), "rre_mean": float(g("rre").mean()), "rre_median": float(np.median(g("rre"))),
           "rte_mean": float(g("rte").mean()), "rte_median": float(np.median(g("rte"))),
           "success_rate" if kind == "objects" else "rr": float(g("success").mean()),
           "time_s_mean": float(g("time_s").mean())}
    if kind == "objects":
        out["cd_mean"] = float(g("cd").mean())
    else:
        scenes = sorted({r["scene"] for r in rows})
        out["rr_per_scene_mean"] = float(np.mean([np.mean([r["success"] for r in rows if r["scene"] == s]) for s in scenes]))
        if "ir" in rows[0]:
            out["ir"] = float(g("ir").mean())
            out["fmr"] = float(np.mean(g("ir") >= 0.05))
    return out


def evaluate_split(c: ml_collections.ConfigDict, registrar, split: str, methods, progress: bool = True,
                   max_pairs: int | None = None) -> dict[str, Any]:
    from psreg_jax.data.registry import make_source
    from psreg_jax.priors.sources import FPFHRansacPrior

    kind = "objects" if c.data.dataset in OBJECT_DATASETS else "scans"
    source = make_source(c, split, train=False)
    n = len(source) if max_pairs is None else min(len(source), max_pairs)
    name = c.name
    rows: list[dict] = []
    fpfh = FPFHRansacPrior(voxel_size=c.eval.fpfh_voxel)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc=f"eval {split}", unit="pair", dynamic_ncols=True)
    for i in range(n):
        s = source[i]
        ref, src = s["ref_points"], s["src_points"]
        fpfh_t, fpfh_s = None, 0.0
        if "fpfh_ransac" in methods:
            t0 = time.perf_counter()
            fpfh_t = fpfh(ref, src)
            fpfh_s = time.perf_counter() - t0
            rows.append(pair_row(kind, c, "FPFH + RANSAC", fpfh_t, s, fpfh_s))
        if "icp" in methods:
            t0 = time.perf_counter()
            t = icp_point_to_plane(ref, src, c.eval.icp_distance, c.eval.fpfh_voxel)
            rows.append(pair_row(kind, c, "ICP (point-to-plane, from I)", t, s, time.perf_counter() - t0))
        if "model" in methods and registrar is not None:
            prior = c.prior.eval_source
            if prior == "fpfh" and fpfh_t is not None:
                prior = fpfh_t  # reuse the baseline's estimate (same seed, same result)
            t0 = time.perf_counter()
            res = registrar.register_arrays(ref, src, prior=prior, transform=s["transform"], scene=s.get("scene"),
                                            ref_frame=s.get("ref_frame"), src_frame=s.get("src_frame"))
            dt = time.perf_counter() - t0 + (fpfh_s if isinstance(prior, np.ndarray) else 0.0)
            corr = (res.target_points, res.source_points)
            rows.append(pair_row(kind, c, f"{name} (LGR)", res.transform, s, dt, corr))
            order = np.argsort(-res.scores)
            if kind == "objects":  # the ModelNet tables' "RANSAC 50K" row: all correspondences
                t0 = time.perf_counter()
                t = ransac_on_correspondences(res.target_points, res.source_points, c.eval.ransac_distance)
                rows.append(pair_row(kind, c, f"{name} (RANSAC 50k)", t, s, time.perf_counter() - t0 + dt, corr))
            else:
                for k in c.eval.ransac_samples:
                    sel = order[:k]
                    t0 = time.perf_counter()
                    t = ransac_on_correspondences(res.target_points[sel], res.source_points[sel], c.eval.ransac_distance)
                    rows.append(pair_row(kind, c, f"{name} (RANSAC, {k})", t, s, time.perf_counter() - t0,
                                         (res.target_points[sel], res.source_points[sel])))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    methods_seen = list(dict.fromkeys(r["method"] for r in rows))
    return {"kind": kind, "split": split, "summary": {m: summarize([r for r in rows if r["method"] == m], kind)
                                                     for m in methods_seen}, "pairs": rows}


def markdown_table(results: dict[str, Any]) -> str:
    lines = []
    for split, res in results["splits"].items():
        kind = res["kind"]
        lines.append(f"### {results['dataset']} / {split}\n")
        if kind == "objects":
            lines.append("| method | RRE mean (deg) | RRE median | RTE mean | RTE median | CD | success | s/pair |")
            lines.append("|---|---|---|---|---|---|---|---|")
            for m, s in res["summary"].items():
                lines.append(f"| {m} | {s['rre_mean']:.3f} | {s['rre_median']:.3f} | {s['rte_mean']:.4f} | "
                             f"{s['rte_median']:.4f} | {s['cd_mean']:.5f} | {100 * s['success_rate']:.1f} % | {s['time_s_mean']:.3f} |")
        else:
            official = any("rr_official" in s for s in res["summary"].values())
            lines.append("| method | FMR | IR | RR (pairs) | RR (scene mean) |" + (" RR (gt.info) |" if official else "")
                         + " RRE median (deg) | RTE median | s/pair |")
            lines.append("|---" * (8 + official) + "|")
            for m, s in res["summary"].items():
                fmr = f"{100 * s['fmr']:.1f} %" if "fmr" in s else "-"
                ir = f"{100 * s['ir']:.1f} %" if "ir" in s else "-"
                off = (f" {100 * s['rr_official']:.1f} % |" if "rr_official" in s else " - |") if official else ""
                lines.append(f"| {m} | {fmr} | {ir} | {100 * s['rr']:.1f} % | {100 * s['rr_per_scene_mean']:.1f} % |{off} "
                             f"{s['rre_median']:.3f} | {s['rte_median']:.4f} | {s['time_s_mean']:.3f} |")
        lines.append("")
    return "\n".join(lines)


def plot_results(results: dict[str, Any], out_dir: pathlib.Path) -> list[pathlib.Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for split, res in results["splits"].items():
        fig, ax = plt.subplots(figsize=(6, 4))
        bins = np.logspace(-2, np.log10(180), 40)
        for m in res["summary"]:
            e = [max(r["rre"], 1e-2) for r in res["pairs"] if r["method"] == m]
            ax.hist(e, bins=bins, histtype="step", linewidth=1.5, label=m)
        ax.set_xscale("log")
        ax.set_xlabel("rotation error RRE (deg)")
        ax.set_ylabel("pairs")
        ax.set_title(f"{results['dataset']} / {split}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out_dir / f"rre_hist_{split}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
        ransac = {int(m.split(", ")[1].rstrip(")")): s for m, s in res["summary"].items() if "(RANSAC, " in m}
        if ransac:
            ks = sorted(ransac, reverse=True)
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.plot(range(len(ks)), [100 * ransac[k]["rr"] for k in ks], "o-", label="RANSAC on top-N")
            lgr = [s for m, s in res["summary"].items() if m.endswith("(LGR)")]
            if lgr:
                ax.axhline(100 * lgr[0]["rr"], color="k", linestyle="--", label="LGR")
            ax.set_xticks(range(len(ks)), [str(k) for k in ks])
            ax.set_xlabel("sampled correspondences")
            ax.set_ylabel("registration recall (%)")
            ax.legend()
            fig.tight_layout()
            p = out_dir / f"rr_vs_samples_{split}.png"
            fig.savefig(p, dpi=110)
            plt.close(fig)
            written.append(p)
    return written


def _slug(method: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in method).strip("_").lower()


def write_est_logs(res: dict[str, Any], out_dir: pathlib.Path, num_fragments: dict[str, int] | None = None) -> pathlib.Path:
    """est.log files (gt.log format, one block per pair: ref frame i, src frame j, T_est maps j into i)
    per method and scene: out_dir/<method>/<scene>/est.log, ready for `--score-logs`."""
    from psreg_jax.data.benchmark_files import write_log

    for m in res["summary"]:
        for scene in sorted({r["scene"] for r in res["pairs"]}):
            rows = [r for r in res["pairs"] if r["method"] == m and r["scene"] == scene]
            n = (num_fragments or {}).get(scene, 1 + max(max(r["ref_frame"], r["src_frame"]) for r in rows))
            folder = out_dir / _slug(m) / scene
            folder.mkdir(parents=True, exist_ok=True)
            write_log(folder / "est.log", [(r["ref_frame"], r["src_frame"], n, r["transform"]) for r in rows])
    return out_dir


def run_evaluation(c: ml_collections.ConfigDict, registrar, out_dir: str | pathlib.Path, splits=None,
                   methods=None, max_pairs=None, progress: bool = True) -> dict[str, Any]:
    """Evaluate every split; writes results.json, results.md and PNG plots into out_dir."""
    out_dir = pathlib.Path(out_dir)
    splits = tuple(splits or c.data.eval_splits)
    methods = tuple(methods or c.eval.methods)
    results = {"config": c.name, "dataset": c.data.dataset, "methods": list(methods),
               "model": getattr(registrar, "info", None) if registrar is not None else None, "splits": {}}
    for split in splits:
        res = evaluate_split(c, registrar, split, methods, progress,
                             max_pairs if max_pairs is not None else c.eval.max_pairs)
        out_dir.mkdir(parents=True, exist_ok=True)  # only once there is something to write
        results["splits"][split] = res
        if res["kind"] == "scans":
            logs = write_est_logs(res, out_dir / "est_logs" / split)
            bench = pathlib.Path(c.eval.benchmark_dir) / split if c.eval.benchmark_dir else None
            if bench is not None and bench.is_dir():  # the official gt.info recall of every row
                from psreg_jax.evaluate import score_logs

                for m, summ in res["summary"].items():
                    summ["rr_official"] = score_logs(logs / _slug(m), bench)["mean_recall"]
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=str))
    (out_dir / "results.md").write_text(markdown_table(results))
    results["plots"] = [str(p) for p in plot_results(results, out_dir)]
    return results
