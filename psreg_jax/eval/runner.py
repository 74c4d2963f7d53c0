"""Benchmark evaluation of a model and the classical baselines on a config's evaluation splits.

Object datasets (modelnet, packaged_objects): RRE, RTE, Chamfer distance (Predator: squared NN
distances to the clean raw shape, both ways), success rate at RRE < 5 deg and RTE < 0.1 x object
radius. 3DMatch-like datasets (3dmatch, packaged_scans): FMR (IR >= 0.05), IR (0.1 m), RR (RMSE of
the source under T_gt^-1 T_est < 0.2 m, the training-time evaluator; the official gt.info recall
is `--score-logs`), for LGR and for RANSAC on the top-N correspondences (N = eval.ransac_samples).
Baselines in the same loop: Open3D FPFH + RANSAC (50k, 0.999) and point-to-plane ICP from identity.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from psreg_jax import baselines
from psreg_jax.config import Config, translate
from psreg_jax.data.registry import make_source, scan_root
from psreg_jax.data.subsets import pair_subset
from psreg_jax.eval.report import baseline_settings, markdown_table, method_slug, plot_results, write_est_logs
from psreg_jax.eval.threedmatch_recall import score_logs
from psreg_jax.metrics import (chamfer_predator, inlier_ratio, per_scene_mean, rmse_under, rotation_error_deg,
                               threedmatch_recall, translation_error)


@dataclasses.dataclass(frozen=True)
class EvalMethod:
    """One row of the tables: how an estimate is made. kind: fpfh_ransac | icp | lgr | ransac;
    samples: RANSAC on the top-N correspondences (None = all)."""

    kind: str
    label: str
    samples: int | None = None

    @property
    def is_model(self) -> bool:
        return self.kind in ("lgr", "ransac")


def model_methods(cfg: Config) -> list[EvalMethod]:
    """The model's rows: LGR, then RANSAC on all (objects) or the top-N (scans) correspondences."""
    rows = [EvalMethod("lgr", f"{cfg.name} (LGR)")]
    if cfg.data.kind == "objects":  # the ModelNet tables' "RANSAC 50K" row: all correspondences
        return rows + [EvalMethod("ransac", f"{cfg.name} (RANSAC 50k)")]
    return rows + [EvalMethod("ransac", f"{cfg.name} (RANSAC, {k})", k) for k in cfg.eval.ransac_samples]


BASELINES = {"fpfh_ransac": EvalMethod("fpfh_ransac", "FPFH + RANSAC"),
             "fpfh_sc2": EvalMethod("fpfh_sc2", "FPFH + SC2 (spectral consistency)"),
             "icp": EvalMethod("icp", "ICP (point-to-plane, from I)")}


def estimate_metrics(cfg: Config, t_est, sample) -> dict[str, Any]:
    """rre, rte and success of one estimate (objects: cd too; scans: rmse too)."""
    t_gt = np.asarray(sample["transform"], np.float64)
    row = {"rre": rotation_error_deg(t_est[:3, :3], t_gt[:3, :3]), "rte": translation_error(t_est[:3, 3], t_gt[:3, 3])}
    e = cfg.eval
    if cfg.data.kind == "objects":
        raw = np.asarray(sample["raw_points"], np.float64)
        scale = float(np.linalg.norm(raw - raw.mean(0), axis=1).max())
        row["cd"] = chamfer_predator(t_est, t_gt, sample["src_points"], sample["ref_points"], raw)
        row["success"] = bool(row["rre"] < e.success_rre and row["rte"] < e.success_rte * scale)
    else:
        row["rmse"] = rmse_under(t_est, t_gt, sample["src_points"])
        row["success"] = bool(row["rmse"] < e.rr_rmse)
    return row


def pair_row(cfg: Config, method: EvalMethod, t_est, sample, seconds: float, corr=None) -> dict[str, Any]:
    """Metrics of one estimate on one pair (see the module docstring)."""
    row = {"method": method.label, "method_kind": method.kind, "samples": method.samples,
           "index": int(sample.get("index", -1)), "scene": str(sample.get("scene", "")),
           "ref_frame": int(sample.get("ref_frame", -1)), "src_frame": int(sample.get("src_frame", -1)),
           **estimate_metrics(cfg, t_est, sample), "time_s": seconds, "transform": np.asarray(t_est).tolist()}
    if cfg.data.kind != "objects" and corr is not None:
        row["ir"] = inlier_ratio(corr[0], corr[1], np.asarray(sample["transform"], np.float64), cfg.eval.inlier_radius)
        row["num_corr"] = int(len(corr[0]))
    return row


def summarize(rows: list[dict], kind: str, fmr_inlier_ratio: float = 0.05) -> dict[str, float]:
    if not rows:
        return {}
    g = lambda k: np.array([r[k] for r in rows], np.float64)  # noqa: E731
    out = {"pairs": len(rows), "rre_mean": float(g("rre").mean()), "rre_median": float(np.median(g("rre"))),
           "rte_mean": float(g("rte").mean()), "rte_median": float(np.median(g("rte"))),
           "time_s_mean": float(g("time_s").mean())}
    if kind == "objects":
        out["success_rate"] = float(g("success").mean())
        out["cd_mean"] = float(g("cd").mean())
    else:
        scenes = [r["scene"] for r in rows]
        frames = ([r.get("ref_frame", -1) for r in rows], [r.get("src_frame", -1) for r in rows])
        out.update(threedmatch_recall(g("success"), scenes, *frames))
        if "ir" in rows[0]:  # as the papers report them: per scene, then averaged over scenes
            ir, matched = g("ir"), (g("ir") >= fmr_inlier_ratio).astype(np.float64)
            out["ir"], out["fmr"] = per_scene_mean(ir, scenes), per_scene_mean(matched, scenes)
            out["ir_pairs"], out["fmr_pairs"] = float(ir.mean()), float(matched.mean())  # pooled over pairs
    return out


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def baseline_rows(cfg: Config, sample, methods) -> tuple[list[dict], dict]:
    """FPFH + RANSAC, FPFH + SC2 and ICP rows of one pair; also {prior name: (estimate, seconds)}
    of the FPFH rows, for reuse as the model's prior ('fpfh', 'fpfh_sc2')."""
    e, ref, src = cfg.eval, sample["ref_points"], sample["src_points"]
    rows, fpfh = [], {}
    if "fpfh_ransac" in methods:
        fpfh["fpfh"] = _timed(baselines.fpfh_ransac, ref, src, e.fpfh_voxel, e.ransac_iterations, e.ransac_confidence,
                              0, e.fpfh_normal_factor, e.fpfh_feature_factor, e.fpfh_orient, e.fpfh_max_points)
        rows.append(pair_row(cfg, BASELINES["fpfh_ransac"], fpfh["fpfh"][0], sample, fpfh["fpfh"][1]))
    if "fpfh_sc2" in methods:
        fpfh["fpfh_sc2"] = _timed(baselines.fpfh_sc2, ref, src, e.fpfh_voxel, e.fpfh_normal_factor,
                                  e.fpfh_feature_factor, e.fpfh_orient, 3000, e.fpfh_max_points)
        rows.append(pair_row(cfg, BASELINES["fpfh_sc2"], fpfh["fpfh_sc2"][0], sample, fpfh["fpfh_sc2"][1]))
    if "icp" in methods:
        t, dt = _timed(baselines.icp_point_to_plane, ref, src, e.icp_distance, e.fpfh_voxel)
        rows.append(pair_row(cfg, BASELINES["icp"], t, sample, dt))
    return rows, fpfh


def candidate_rows(cfg: Config, res, sample) -> list[dict]:
    """Every estimate a registration considered, with its fitness and whether it was right (what
    prior.search_gain and the confidence are chosen on)."""
    out = []
    for name, t, fit, ir in res.candidates:
        out.append({"name": name, "fitness": fit, "inlier_ratio": ir, **estimate_metrics(cfg, t, sample),
                    "transform": np.asarray(t).tolist()})
    return out


def model_rows(cfg: Config, registrar, sample, fpfh=None) -> list[dict]:
    """The model's LGR row and its RANSAC rows for one pair. An FPFH prior reuses the baseline's
    estimate (same seed, same result; `baseline_rows`) and its time is counted."""
    prior, extra_s = cfg.prior.eval_source, 0.0
    if isinstance(prior, str) and prior in (fpfh or {}):
        prior, extra_s = fpfh[prior]
    res, dt = _timed(lambda: registrar.register_arrays(
        sample["ref_points"], sample["src_points"], prior=prior, transform=sample["transform"],
        scene=sample.get("scene"), ref_frame=sample.get("ref_frame"), src_frame=sample.get("src_frame")))
    dt += extra_s
    order = np.argsort(-res.scores)
    e, rows = cfg.eval, []
    for m in model_methods(cfg):
        if m.kind == "lgr":
            rows.append(pair_row(cfg, m, res.transform, sample, dt, (res.target_points, res.source_points)))
            # what a confidence is calibrated on (psreg_jax.registration.confidence)
            rows[-1].update(valid=bool(res.valid), fitness=float(res.fitness), chosen=res.chosen,
                            model_inlier_ratio=float(res.inlier_ratio), margin=float(res.margin),
                            confidence=float(res.confidence), search_gain=cfg.prior.search_gain,
                            candidates=candidate_rows(cfg, res, sample))
            if res.first_answer is not None:  # the first path's answer, before any pose search
                f = res.first_answer
                rows[-1]["first_answer"] = {**{k: v for k, v in f.items() if k != "transform"},
                                            **estimate_metrics(cfg, np.asarray(f["transform"]), sample)}
            continue
        sel = order[: m.samples] if m.samples else order
        corr = (res.target_points[sel], res.source_points[sel])
        t, rdt = _timed(baselines.ransac_on_correspondences, *corr, e.ransac_distance, e.ransac_iterations,
                        e.ransac_confidence)
        rows.append(pair_row(cfg, m, t, sample, rdt + (dt if m.samples is None else 0.0), corr))
    return rows


class PairLog:
    """The rows of every finished pair of one split, appended as they come (one JSON line per pair)
    to PARTIAL_DIR/<split>.jsonl under a digest of what the rows depend on (config, methods, model),
    so an interrupted evaluation goes on from the next pair and ends with the same rows."""

    def __init__(self, folder: pathlib.Path | None, split: str, digest: str):
        self.path = None if folder is None else folder / f"{split}.jsonl"
        self.digest, self.done = digest, {}
        if self.path is not None and self.path.is_file():
            for line in self.path.read_text().splitlines():
                try:
                    entry = json.loads(line)
                except ValueError:  # a line cut by the interruption
                    continue
                if entry.get("digest") == digest:
                    self.done[entry["pair"]] = entry["rows"]

    def add(self, pair: int, rows: list[dict]) -> None:
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                f.write(json.dumps({"digest": self.digest, "pair": pair, "rows": rows}, default=_jsonable) + "\n")
                f.flush()


def _jsonable(x):
    return x.tolist() if hasattr(x, "tolist") else str(x)


def evaluation_digest(cfg: Config, registrar, methods) -> str:
    info = getattr(registrar, "info", None) if registrar is not None else None
    text = json.dumps([cfg.surface().to_json_best_effort(), sorted(methods), info], default=str, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def evaluate_split(cfg: Config, registrar, split: str, methods, progress: bool = True,
                   max_pairs: int | None = None, partial_dir: pathlib.Path | None = None) -> dict[str, Any]:
    """Every method on `split`, or on max_pairs of its pairs drawn per scene (`data.subsets.pair_subset`,
    seeded, so they span its scenes). With partial_dir, finished pairs are kept there and a rerun skips them (resume after
    an interruption)."""
    source = make_source(cfg, split, train=False)
    indices = pair_subset(source, max_pairs)
    log = PairLog(partial_dir, split, evaluation_digest(cfg, registrar, methods))
    rows: list[dict] = []
    bar = None
    if progress:
        bar = tqdm(total=len(indices), desc=f"eval {split}", unit="pair", dynamic_ncols=True, initial=len(log.done))
    for i in (int(k) for k in indices):
        if i in log.done:
            rows += log.done[i]
            continue
        s = source[i]
        base, fpfh = baseline_rows(cfg, s, methods)
        pair_rows = base
        if "model" in methods and registrar is not None:
            pair_rows += model_rows(cfg, registrar, s, fpfh)
        pair_rows = json.loads(json.dumps(pair_rows, default=_jsonable))  # as they read back after a resume
        log.add(i, pair_rows)
        rows += pair_rows
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    labels = list(dict.fromkeys(r["method"] for r in rows))
    summary = {m: summarize([r for r in rows if r["method"] == m], cfg.data.kind, cfg.eval.fmr_inlier_ratio)
               for m in labels}
    return {"kind": cfg.data.kind, "split": split, "summary": summary, "pairs": rows}


def benchmark_split_dir(c: Config, split: str) -> pathlib.Path | None:
    """The official benchmark folder (<scene>/gt.log, gt.info) of a 3DMatch-like split: eval.benchmark_dir
    when set (an error if it or the split is missing), else the GeoTransformer layout's
    <data.root>/metadata/benchmarks/<split> when it exists, else None (RR by RMSE only)."""
    if c.eval.benchmark_dir:
        bench = pathlib.Path(c.eval.benchmark_dir) / split
        if not bench.is_dir():
            raise FileNotFoundError(f"eval.benchmark_dir: {bench} not found (expected {split}/<scene>/gt.log and "
                                    f"gt.info under {c.eval.benchmark_dir})")
        return bench
    if c.data.dataset in ("3dmatch", "rooms") and (c.data.root or c.data.dataset == "rooms"):
        bench = scan_root(c) / "metadata" / "benchmarks" / split
        return bench if bench.is_dir() else None
    return None


def run_evaluation(c: Config, registrar, out_dir: str | pathlib.Path, splits=None,
                   methods=None, max_pairs=None, progress: bool = True) -> dict[str, Any]:
    """Evaluate every split of a typed config; writes results.json, results.md and PNG plots. The
    model runs under `c` (its priors, passes and buckets), not the config stored with its weights."""
    c = translate(c)
    if registrar is not None:
        registrar = registrar.with_config(c)
    out_dir = pathlib.Path(out_dir)
    splits = tuple(splits or c.data.eval_splits)
    methods = tuple(methods or c.eval.methods)
    results = {"config": c.name, "dataset": c.data.dataset, "methods": list(methods),
               "baselines": baseline_settings(c.eval),
               "model": getattr(registrar, "info", None) if registrar is not None else None, "splits": {}}
    for split in splits:
        res = evaluate_split(c, registrar, split, methods, progress,
                             max_pairs if max_pairs is not None else c.eval.max_pairs, out_dir / "partial")
        out_dir.mkdir(parents=True, exist_ok=True)  # only once there is something to write
        results["splits"][split] = res
        if res["kind"] == "scans":
            logs = write_est_logs(res, out_dir / "est_logs" / split)
            bench = benchmark_split_dir(c, split)
            if bench is not None:  # the official gt.info recall of every row (the papers' RR), over the pairs run
                only: dict[str, set] = {}
                for r in res["pairs"]:
                    only.setdefault(r["scene"], set()).add((r["ref_frame"], r["src_frame"]))
                for m, summ in res["summary"].items():
                    try:
                        scored = score_logs(logs / method_slug(m), bench, only=only)
                    except ValueError:  # no evaluated pair is a non-consecutive one of gt.log
                        continue
                    summ["rr_official"], summ["rr_official_pairs"] = scored["mean_recall"], scored["pairs"]
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=str))
    (out_dir / "results.md").write_text(markdown_table(results))
    results["plots"] = [str(p) for p in plot_results(results, out_dir)]
    return results
