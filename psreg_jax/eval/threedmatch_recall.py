"""The official 3DMatch / 3DLoMatch registration recall of estimate logs.

GT_DIR/<scene>/gt.log + gt.info (the benchmark layout) against EST_DIR/<scene>/est.log (the gt.log
format). Recall counts the non-consecutive pairs of gt.log (j > i + 1); a pair missing from est.log
is a failure; recall is computed per scene, then averaged over scenes (GeoTransformer's protocol).
`only`: score just these pairs ({scene: {(i, j), ...}}, e.g. the pairs an evaluation ran), so a
subset is not counted as failures for the pairs it left out; scenes without one are left out.
"""

from __future__ import annotations

import pathlib

import numpy as np

from psreg_jax.data.benchmark_files import read_info, read_log
from psreg_jax.metrics import rotation_error_deg, threedmatch_transform_error, translation_error

RR_THRESHOLD = 0.2**2


def score_scene(gt_dir: pathlib.Path, est_log: pathlib.Path | None, only: set | None = None) -> dict:
    gt = read_log(gt_dir / "gt.log")
    info = {(e.i, e.j): e.matrix for e in read_info(gt_dir / "gt.info")}
    est = {(e.i, e.j): e.matrix for e in read_log(est_log)} if est_log is not None and est_log.is_file() else {}
    results = []
    for e in gt:
        if e.j <= e.i + 1 or (only is not None and (e.i, e.j) not in only):
            continue
        if (e.i, e.j) not in info:
            raise ValueError(f"{gt_dir / 'gt.info'} has no entry for pair {e.i} {e.j}")
        t_est = est.get((e.i, e.j))
        if t_est is None:
            results.append({"i": e.i, "j": e.j, "error": None, "success": False})
            continue
        err = threedmatch_transform_error(e.matrix, t_est, info[(e.i, e.j)])
        results.append({"i": e.i, "j": e.j, "error": err, "success": bool(err < RR_THRESHOLD),
                        "rre": rotation_error_deg(t_est[:3, :3], e.matrix[:3, :3]),
                        "rte": translation_error(t_est[:3, 3], e.matrix[:3, 3])})
    ok = [r for r in results if r["success"]]
    return {
        "pairs": len(results), "registered": len(ok), "missing": sum(r["error"] is None for r in results),
        "recall": len(ok) / len(results) if results else float("nan"),
        "rre_mean": float(np.mean([r["rre"] for r in ok])) if ok else float("nan"),
        "rte_mean": float(np.mean([r["rte"] for r in ok])) if ok else float("nan"),
    }


def score_logs(est_dir, benchmark_dir, only: dict | None = None) -> dict:
    est_dir, benchmark_dir = pathlib.Path(est_dir), pathlib.Path(benchmark_dir)
    if not benchmark_dir.is_dir():
        raise FileNotFoundError(f"benchmark folder not found: {benchmark_dir} (expected <scene>/gt.log, gt.info)")
    if not est_dir.is_dir():
        raise FileNotFoundError(f"estimate folder not found: {est_dir} (expected <scene>/est.log)")
    scenes = sorted(p.name for p in benchmark_dir.iterdir() if (p / "gt.log").is_file())
    if not scenes:
        raise FileNotFoundError(f"no <scene>/gt.log under {benchmark_dir}")
    if only is not None:
        scenes = [s for s in scenes if only.get(s)]
        if not scenes:
            raise ValueError(f"none of the pairs to score is in a scene of {benchmark_dir}")
    per_scene = {s: score_scene(benchmark_dir / s, est_dir / s / "est.log", None if only is None else set(only[s]))
                 for s in scenes}
    per_scene = {s: v for s, v in per_scene.items() if v["pairs"] or only is None}
    if not per_scene:
        raise ValueError(f"none of the pairs to score is a non-consecutive pair of {benchmark_dir}")
    recalls = [v["recall"] for v in per_scene.values()]
    return {"scenes": per_scene, "mean_recall": float(np.mean(recalls)),
            "pairs": sum(v["pairs"] for v in per_scene.values()),
            "pair_recall": sum(v["registered"] for v in per_scene.values()) / max(sum(v["pairs"] for v in per_scene.values()), 1)}
