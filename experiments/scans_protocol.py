"""The scan protocol, as users meet it: the public `register(src, ref)` on whole fragments beside
FPFH + RANSAC, on any 3DMatch-format split, at the pairs' own pose and with the source moved by a
random rigid motion (seeded per pair: rotation uniform on SO(3), translation up to 1 m).

RR as 3DMatch scores it (RMSE of the source under T_gt^-1 T_est < 0.2 m, non-consecutive pairs,
per scene, then the mean of scenes), median RRE / RTE over the scored pairs. No input depends on
the ground truth: whole fragments; the motion is drawn from the pair index.

    python experiments/scans_protocol.py --dataset packaged_scans --split val \
        [--register "model=scans" --register "model=scans,prior=fpfh"] [--fpfh 0.05,2,5,centroid] \
        [--poses natural,moved] [--max-pairs N] [--out rows.jsonl]

--register takes comma-separated keyword arguments of `psreg_jax.register` (none: the default
call); --inference MODEL:KEY=VALUE runs a shipped model with one more config override; --weights
MODEL=EXPORT runs it with other weights (a checkpoint being chosen);
--fpfh-sc2 voxel,normal_factor,feature_factor,orient,max_points adds FPFH + spectral consistency; --fpfh voxel,normal_factor,feature_factor,orient (the baseline's settings, chosen on a
validation split with `psreg-tune-baselines`). Rows go to --out as they finish
(a rerun skips those already there).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time
import warnings

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm.auto import tqdm

import psreg_jax
from psreg_jax import baselines
from psreg_jax.config import config_with
from psreg_jax.data.registry import make_source
from psreg_jax.data.subsets import pair_subset
from psreg_jax.metrics import rmse_under, rotation_error_deg, threedmatch_recall, translation_error
from psreg_jax.registration.shipped import SHIPPED_MODELS


def random_motion(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    t[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return t


def parse_kwargs(text: str) -> dict:
    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def row_of(method: str, pose: str, sample, t_est, gt, seconds: float, extra=None) -> dict:
    return {"method": method, "pose": pose, "index": int(sample["index"]), "scene": sample["scene"],
            "ref_frame": int(sample["ref_frame"]), "src_frame": int(sample["src_frame"]),
            "overlap": float(sample["overlap"]), "rre": rotation_error_deg(t_est[:3, :3], gt[:3, :3]),
            "rte": translation_error(t_est[:3, 3], gt[:3, 3]),
            "rmse": rmse_under(t_est, gt, sample["src_points"]), "time_s": seconds, **(extra or {})}


def table(rows: list[dict]) -> str:
    lines = ["| method | pose | pairs (scored) | RR (scene mean) | RR (pairs) | RRE median (deg) | RTE median (m) | s/pair |",
             "|---|---|---|---|---|---|---|---|"]
    for key in dict.fromkeys((r["method"], r["pose"]) for r in rows):
        rs = [r for r in rows if (r["method"], r["pose"]) == key]
        ok = [r["rmse"] < 0.2 for r in rs]
        rr = threedmatch_recall(ok, [r["scene"] for r in rs], [r["ref_frame"] for r in rs], [r["src_frame"] for r in rs])
        scored = [r for r in rs if abs(r["src_frame"] - r["ref_frame"]) > 1]
        lines.append(f"| {key[0]} | {key[1]} | {len(rs)} ({rr['rr_scored']}) | {100 * rr['rr']:.1f} % | "
                     f"{100 * rr['rr_pairs']:.1f} % | {np.median([r['rre'] for r in scored]):.1f} | "
                     f"{np.median([r['rte'] for r in scored]):.3f} | {np.mean([r['time_s'] for r in rs]):.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="packaged_scans", help="packaged_scans | rooms | 3dmatch")
    ap.add_argument("--root", default="", help="data.root (3dmatch: the folder with data/ and metadata/)")
    ap.add_argument("--split", default="val", help="a split, or several joined with '+' (e.g. 3DMatch+3DLoMatch)")
    ap.add_argument("--register", action="append", default=None,
                    help="keyword arguments of psreg_jax.register, e.g. 'model=scans,prior=fpfh' ('' = the default call)")
    ap.add_argument("--fpfh", action="append", default=None, help="voxel,normal_factor,feature_factor,orient")
    ap.add_argument("--fpfh-sc2", action="append", default=None,
                    help="FPFH + spectral consistency: voxel,normal_factor,feature_factor,orient,max_points")
    ap.add_argument("--weights", action="append", default=[],
                    help="NAME=PATH: run the shipped model NAME (its inference settings) with the weights of the "
                         "export PATH, e.g. a fine-tuned checkpoint being chosen on validation")
    ap.add_argument("--inference", action="append", default=[],
                    help="MODEL:KEY=VALUE: run a shipped model with this config override too (a setting to choose "
                         "on validation, e.g. scans:eval.fpfh_voxel=0.05), after the ones the package applies")
    ap.add_argument("--poses", default="natural,moved")
    ap.add_argument("--max-pairs", type=int, default=None)
    ap.add_argument("--out", help="JSON lines of every row (resumes)")
    args = ap.parse_args(argv)
    for item in args.weights:
        name, _, path = item.partition("=")
        SHIPPED_MODELS[name] = dataclasses.replace(SHIPPED_MODELS[name], file=str(pathlib.Path(path).resolve()))
    for item in args.inference:
        name, _, override = item.partition(":")
        entry = SHIPPED_MODELS[name]
        SHIPPED_MODELS[name] = dataclasses.replace(entry, inference=(*entry.inference, override))
    cfg = config_with(f"data.dataset={args.dataset}", f"data.root={args.root}", "data.eval_splits=()")
    source = make_source(cfg, args.split, train=False)
    indices = pair_subset(source, args.max_pairs)
    calls = [("register(" + r + ")", parse_kwargs(r)) for r in (args.register or [""])]
    fpfhs = []
    for f in args.fpfh or []:
        v, nf, ff, orient = f.split(",")
        fpfhs.append((f"FPFH + RANSAC ({f})", (float(v), float(nf), float(ff), orient, None)))
    for f in args.fpfh_sc2 or []:
        v, nf, ff, orient, cap = f.split(",")
        fpfhs.append((f"FPFH + SC2 ({f})", (float(v), float(nf), float(ff), orient, int(cap))))
    out = pathlib.Path(args.out) if args.out else None
    rows = [json.loads(x) for x in out.read_text().splitlines()] if out is not None and out.is_file() else []
    done = {(r["method"], r["pose"], r["index"]) for r in rows}
    poses = args.poses.split(",")
    for i in tqdm(indices, desc=f"{args.dataset}/{args.split}", unit="pair"):
        s = source[int(i)]
        for pose in poses:
            motion = np.eye(4) if pose == "natural" else random_motion(int(i))
            src = s["src_points"] @ motion[:3, :3].T + motion[:3, 3]
            gt = s["transform"] @ np.linalg.inv(motion)  # moved source -> reference
            sample = {**s, "src_points": src}
            new = []
            for name, (v, nf, ff, orient, cap) in fpfhs:
                if (name, pose, int(i)) in done:
                    continue
                t0 = time.perf_counter()
                if cap is None:
                    t = baselines.fpfh_ransac(s["ref_points"], src, v, 50000, 0.999, 0, nf, ff, orient)
                else:
                    t = baselines.fpfh_sc2(s["ref_points"], src, v, nf, ff, orient, max_points=cap)
                new.append(row_of(name, pose, sample, t, gt, time.perf_counter() - t0))
            for name, kw in calls:
                if (name, pose, int(i)) in done:
                    continue
                t0 = time.perf_counter()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    res = psreg_jax.register(src, s["ref_points"], **kw)
                # every estimate considered, scored, so selection rules can be replayed from the rows
                cands = [{"name": c[0], "fitness": float(c[2]), "rmse": rmse_under(np.asarray(c[1]), gt, src),
                          "rre": rotation_error_deg(np.asarray(c[1])[:3, :3], gt[:3, :3])} for c in res.candidates]
                extra = {"valid": bool(res.valid), "chosen": res.chosen, "fitness": float(res.fitness),
                         "candidates": cands}
                new.append(row_of(name, pose, sample, np.asarray(res.transform, np.float64), gt,
                                  time.perf_counter() - t0, extra))
            rows += new
            if out is not None and new:
                with open(out, "a") as f:
                    f.writelines(json.dumps(r) + "\n" for r in new)
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
