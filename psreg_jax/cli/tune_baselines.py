"""Tune the classical baselines on a config's validation split, before they are compared.

    psreg-tune-baselines --config=configs/X.py [--max-pairs 40] [--voxels 0.025,0.04,0.05]
        [--workdir RUN | --checkpoint FILE | --model NAME] [--out sweep.json]

FPFH + RANSAC: every (voxel, normal radius, feature radius) of the grid on the pairs of
`data.val_split`; RANSAC on the model's correspondences (when a model is given): every distance.
The choice is the best registration recall (scans) or success rate (objects), ties broken by the
lower median RRE. It prints the table, the chosen values and the `--config.eval.*` overrides that
apply them, and writes them as JSON. A split named in `data.eval_splits` (a test split) is refused:
a test split never chooses anything.
"""

from __future__ import annotations

import itertools
import json
import pathlib
import sys
import time


from psreg_jax import baselines
from psreg_jax.config import Config
from psreg_jax.eval.runner import BASELINES, EvalMethod, pair_row, summarize

# FPFH voxel sizes by data kind: scans in metres around their 2.5 cm spacing, objects in the unit sphere
VOXELS = {"scans": (0.025, 0.0375, 0.05, 0.075), "objects": (0.025, 0.035, 0.05, 0.07)}
NORMAL_FACTORS = (2.0, 3.0)
FEATURE_FACTORS = (5.0, 8.0)
RANSAC_DISTANCES = (0.025, 0.05, 0.1)  # m for scans; in the unit sphere for objects


def validation_split(cfg: Config, split: str | None = None) -> str:
    """The split a sweep may read: data.val_split (or `split`), never one of data.eval_splits."""
    split = split or cfg.data.val_split
    tests = set(cfg.data.eval_splits)
    if any(part in tests for part in split.split("+")):
        raise ValueError(f"the baselines are tuned on a validation split; {split!r} is one of data.eval_splits "
                         f"{sorted(tests)} (a test split never chooses anything): set data.val_split")
    return split


def default_voxels(cfg: Config) -> tuple[float, ...]:
    return VOXELS[cfg.data.kind]


def score(summary: dict) -> tuple[float, float]:
    """Higher is better: (recall or success rate, -median RRE)."""
    rate = summary.get("rr", summary.get("success_rate", 0.0))
    return float(rate), -float(summary["rre_median"])


def sweep_fpfh(cfg: Config, samples: list[dict], voxels, normal_factors=NORMAL_FACTORS,
               feature_factors=FEATURE_FACTORS, progress=None, orients=("none",)) -> list[dict]:
    """One row per setting: {voxel, normal_factor, feature_factor, [orient,] summary}."""
    e, rows = cfg.eval, []
    for voxel, nf, ff, orient in itertools.product(voxels, normal_factors, feature_factors, orients):
        pair_rows = []
        for s in samples:
            t0 = time.perf_counter()
            t = baselines.fpfh_ransac(s["ref_points"], s["src_points"], voxel, e.ransac_iterations,
                                      e.ransac_confidence, 0, nf, ff, orient)
            pair_rows.append(pair_row(cfg, BASELINES["fpfh_ransac"], t, s, time.perf_counter() - t0))
            if progress is not None:
                progress.update(1)
        row = {"voxel": voxel, "normal_factor": nf, "feature_factor": ff}
        if len(orients) > 1:
            row["orient"] = orient
        rows.append({**row, "summary": summarize(pair_rows, cfg.data.kind)})
    return rows


def sweep_ransac_distance(cfg: Config, registrar, samples: list[dict], distances, progress=None) -> list[dict]:
    """RANSAC on all the model's correspondences, one row per distance."""
    e = cfg.eval
    corr = []
    for s in samples:
        res = registrar.register_arrays(s["ref_points"], s["src_points"], prior=cfg.prior.eval_source,
                                        transform=s["transform"], scene=s.get("scene"),
                                        ref_frame=s.get("ref_frame"), src_frame=s.get("src_frame"))
        corr.append((res.target_points, res.source_points))
    method = EvalMethod("ransac", "RANSAC on the model's correspondences")
    rows = []
    for dist in distances:
        pair_rows = []
        for s, (rc, sc) in zip(samples, corr):
            t0 = time.perf_counter()
            t = baselines.ransac_on_correspondences(rc, sc, dist, e.ransac_iterations, e.ransac_confidence)
            pair_rows.append(pair_row(cfg, method, t, s, time.perf_counter() - t0, (rc, sc)))
            if progress is not None:
                progress.update(1)
        rows.append({"distance": dist, "summary": summarize(pair_rows, cfg.data.kind)})
    return rows


def best(rows: list[dict]) -> dict:
    return max(rows, key=lambda r: score(r["summary"]))


def load_samples(cfg: Config, split: str, max_pairs: int | None) -> list[dict]:
    from psreg_jax.data.registry import make_source
    from psreg_jax.data.subsets import pair_subset

    source = make_source(cfg, validation_split(cfg, split), train=False)
    if len(source) == 0:
        raise ValueError(f"validation split {split!r} has no pairs")
    return [source[int(i)] for i in pair_subset(source, max_pairs)]  # drawn per scene, seeded


def _fmt(v) -> str:
    return v if isinstance(v, str) else f"{v:g}"


def table(rows: list[dict], keys: list[str]) -> str:
    kind_rate = "rr" if "rr" in rows[0]["summary"] else "success_rate"
    lines = ["| " + " | ".join(keys) + f" | {kind_rate} | RRE median | RTE median | s/pair |",
             "|---" * (len(keys) + 4) + "|"]
    for r in rows:
        s = r["summary"]
        lines.append("| " + " | ".join(_fmt(r[k]) for k in keys) + f" | {100 * s[kind_rate]:.1f} % | "
                     f"{s['rre_median']:.2f} | {s['rte_median']:.4f} | {s['time_s_mean']:.2f} |")
    return "\n".join(lines)


def run_sweep(cfg: Config, split: str | None = None, max_pairs: int | None = 40, voxels=None, registrar=None,
              distances=None, progress: bool = True, normal_factors=NORMAL_FACTORS,
              feature_factors=FEATURE_FACTORS, orients=("none",)) -> dict:
    split = validation_split(cfg, split)
    samples = load_samples(cfg, split, max_pairs)
    voxels = tuple(voxels or default_voxels(cfg))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        total = len(samples) * len(voxels) * len(normal_factors) * len(feature_factors) * len(orients)
        bar = tqdm(total=total, desc=f"FPFH sweep on {split}", unit="run", dynamic_ncols=True)
    fpfh_rows = sweep_fpfh(cfg, samples, voxels, normal_factors, feature_factors, progress=bar, orients=orients)
    chosen = best(fpfh_rows)
    out = {"config": cfg.name, "split": split, "pairs": len(samples), "fpfh": fpfh_rows,
           "chosen": {"fpfh_voxel": chosen["voxel"], "fpfh_normal_factor": chosen["normal_factor"],
                      "fpfh_feature_factor": chosen["feature_factor"]}}
    if "orient" in chosen:
        out["chosen"]["fpfh_orient"] = chosen["orient"]
    if registrar is not None:
        distances = tuple(distances or RANSAC_DISTANCES)
        ransac_rows = sweep_ransac_distance(cfg, registrar, samples, distances)
        out["ransac"] = ransac_rows
        out["chosen"]["ransac_distance"] = best(ransac_rows)["distance"]
    if bar is not None:
        bar.close()
    out["overrides"] = " ".join(f"--config.eval.{k}={_fmt(v)}" for k, v in out["chosen"].items())
    return out


def main(argv=None) -> int:
    from psreg_jax.cli import ArgumentParser, add_config_flags, load_config, parse_args, run_main
    from psreg_jax.registration.shipped import SHIPPED_MODELS

    parser = ArgumentParser(prog="psreg-tune-baselines", description=__doc__)
    add_config_flags(parser)
    parser.add_argument("--split", help="the validation split to sweep on (default: data.val_split)")
    parser.add_argument("--max-pairs", type=int, default=40, help="pairs of the split, drawn per scene with a fixed seed (default 40)")
    parser.add_argument("--voxels", help="comma-separated FPFH voxel sizes (default: scans 0.025,0.0375,0.05,0.075; "
                                         "objects 0.025,0.035,0.05,0.07)")
    parser.add_argument("--normal-factors", default="2,3", help="normal radii in voxels (default 2,3)")
    parser.add_argument("--feature-factors", default="5,8", help="FPFH radii in voxels (default 5,8)")
    parser.add_argument("--orients", default="none", help="FPFH normal orientations to try: none, centroid "
                                                          "(default none)")
    parser.add_argument("--workdir", help="a training run: also tune RANSAC on its correspondences")
    parser.add_argument("--checkpoint", help="an export file instead of --workdir")
    parser.add_argument("--model", choices=list(SHIPPED_MODELS), help="a shipped model instead of --workdir")
    parser.add_argument("--out", help="write the sweep as JSON here")
    args, overrides = parse_args(parser, argv)
    if args.max_pairs < 1:
        parser.error(f"--max-pairs must be >= 1, got {args.max_pairs}")

    def run() -> int:
        _, cfg = load_config(args.config, overrides)
        voxels = tuple(float(v) for v in args.voxels.split(",")) if args.voxels else None
        registrar = None
        if args.workdir or args.checkpoint or args.model:
            from psreg_jax.registration.api import Registrar

            registrar = Registrar.load(args.checkpoint or args.workdir, model=args.model).with_config(cfg)
        floats = lambda text: tuple(float(v) for v in text.split(","))  # noqa: E731
        orients = tuple(args.orients.split(","))
        for o in orients:
            if o not in baselines.NORMAL_ORIENTATIONS:
                raise ValueError(f"--orients: {o!r} is not one of {', '.join(baselines.NORMAL_ORIENTATIONS)}")
        res = run_sweep(cfg, args.split, args.max_pairs, voxels, registrar, None, True,
                        floats(args.normal_factors), floats(args.feature_factors), orients)
        print(f"FPFH + RANSAC on {res['split']} ({res['pairs']} pairs):")
        print(table(res["fpfh"], ["voxel", "normal_factor", "feature_factor"] + (["orient"] if len(orients) > 1
                                                                                  else [])))
        if "ransac" in res:
            print("\nRANSAC on the model's correspondences:")
            print(table(res["ransac"], ["distance"]))
        print("\nchosen: " + ", ".join(f"{k} = {_fmt(v)}" for k, v in res["chosen"].items()))
        print(f"apply with: {res['overrides']}")
        if args.out:
            pathlib.Path(args.out).write_text(json.dumps(res, indent=1))
        return 0

    return run_main("tune_baselines", run, args.debug)


if __name__ == "__main__":
    sys.exit(main())
