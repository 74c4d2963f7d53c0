"""An evaluation's report: the markdown tables, the plots and the est.log files of its results
(the dict `eval.runner.run_evaluation` returns and writes as results.json)."""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np

from psreg_jax.data.benchmark_files import write_log


def baseline_settings(e) -> str:
    """The classical baselines' settings, printed under every table."""
    return (f"FPFH + RANSAC: voxel {e.fpfh_voxel:g}, normals within {e.fpfh_normal_factor:g} voxels, features within "
            f"{e.fpfh_feature_factor:g} voxels" + ("" if e.fpfh_orient == "none" else
                                                    f", normals turned towards the {e.fpfh_orient}")
            + ("" if not e.fpfh_max_points else f", voxel grown x1.5 until a cloud has <= {e.fpfh_max_points} points")
            + f"; RANSAC on correspondences: distance {e.ransac_distance:g} "
            f"({e.ransac_iterations} iterations; lengths in the data's units)")


def markdown_table(results: dict[str, Any]) -> str:
    lines = []
    if results.get("baselines"):
        lines.append(f"{results['baselines']}\n")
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
            scored = next(iter(res["summary"].values()), {}).get("rr_scored", 0)
            lines.append("| method | FMR | IR | RR (scene mean) | RR (pairs) |" + (" RR (gt.info) |" if official else "")
                         + " RR with consecutive pairs | RRE median (deg) | RTE median | s/pair |")
            lines.append("|---" * (9 + official) + "|")
            for m, s in res["summary"].items():
                fmr = f"{100 * s['fmr']:.1f} %" if "fmr" in s else "-"
                ir = f"{100 * s['ir']:.1f} %" if "ir" in s else "-"
                off = (f" {100 * s['rr_official']:.1f} % |" if "rr_official" in s else " - |") if official else ""
                lines.append(f"| {m} | {fmr} | {ir} | {100 * s['rr']:.1f} % | {100 * s['rr_pairs']:.1f} % |{off} "
                             f"{100 * s['rr_with_consecutive']:.1f} % | {s['rre_median']:.3f} | {s['rte_median']:.4f} | "
                             f"{s['time_s_mean']:.3f} |")
            pairs = next(iter(res["summary"].values()), {}).get("pairs", 0)
            lines.append(f"\n{pairs} pairs evaluated, {scored} of them non-consecutive. RR: RMSE of the source under "
                         "T_gt^-1 T_est below eval.rr_rmse, over the non-consecutive pairs (fragments i, j with "
                         "|i - j| > 1), per scene, then averaged over scenes, as 3DMatch scores it; RR (gt.info): "
                         "the official recall over the same pairs. FMR and IR: per scene, then averaged over scenes"
                         " (as GeoTransformer / PEAL report them).")
        lines.append("")
    return "\n".join(lines)


def _save(fig, path: pathlib.Path) -> pathlib.Path:
    import matplotlib.pyplot as plt  # matplotlib (~0.5 s, a backend) only where a picture is drawn

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _rre_histogram(res: dict, title: str, path: pathlib.Path) -> pathlib.Path:
    import matplotlib.pyplot as plt  # matplotlib (~0.5 s, a backend) only where a picture is drawn

    fig, ax = plt.subplots(figsize=(6, 4))
    bins = np.logspace(-2, np.log10(180), 40)
    for m in res["summary"]:
        e = [max(r["rre"], 1e-2) for r in res["pairs"] if r["method"] == m]
        ax.hist(e, bins=bins, histtype="step", linewidth=1.5, label=m)
    ax.set_xscale("log")
    ax.set_xlabel("rotation error RRE (deg)")
    ax.set_ylabel("pairs")
    ax.set_title(title)
    ax.legend(fontsize=7)
    return _save(fig, path)


def _rr_vs_samples(res: dict, path: pathlib.Path) -> pathlib.Path | None:
    """RR of RANSAC on the top-N correspondences against N, LGR as a line (scans only)."""
    import matplotlib.pyplot as plt  # matplotlib (~0.5 s, a backend) only where a picture is drawn

    first = {r["method"]: r for r in res["pairs"]}
    ransac = {first[m]["samples"]: s for m, s in res["summary"].items()
              if first[m]["method_kind"] == "ransac" and first[m]["samples"]}
    if not ransac:
        return None
    ks = sorted(ransac, reverse=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot(range(len(ks)), [100 * ransac[k]["rr"] for k in ks], "o-", label="RANSAC on top-N")
    lgr = [s for m, s in res["summary"].items() if first[m]["method_kind"] == "lgr"]
    if lgr:
        ax.axhline(100 * lgr[0]["rr"], color="k", linestyle="--", label="LGR")
    ax.set_xticks(range(len(ks)), [str(k) for k in ks])
    ax.set_xlabel("sampled correspondences")
    ax.set_ylabel("registration recall (%)")
    ax.legend()
    return _save(fig, path)


def plot_results(results: dict[str, Any], out_dir: pathlib.Path) -> list[pathlib.Path]:
    import matplotlib  # matplotlib (~0.5 s, a backend) only where a picture is drawn

    matplotlib.use("Agg")
    written = []
    for split, res in results["splits"].items():
        written.append(_rre_histogram(res, f"{results['dataset']} / {split}", out_dir / f"rre_hist_{split}.png"))
        curve = _rr_vs_samples(res, out_dir / f"rr_vs_samples_{split}.png")
        if curve is not None:
            written.append(curve)
    return written


def method_slug(method: str) -> str:
    """A method's name as a folder name (est_logs/<slug>/<scene>/est.log)."""
    return "".join(ch if ch.isalnum() else "_" for ch in method).strip("_").lower()


def write_est_logs(res: dict[str, Any], out_dir: pathlib.Path, num_fragments: dict[str, int] | None = None) -> pathlib.Path:
    """est.log files (gt.log format, one block per pair: ref frame i, src frame j, T_est maps j into i)
    per method and scene: out_dir/<method>/<scene>/est.log, ready for `--score-logs`."""
    for m in res["summary"]:
        for scene in sorted({r["scene"] for r in res["pairs"]}):
            rows = [r for r in res["pairs"] if r["method"] == m and r["scene"] == scene]
            n = (num_fragments or {}).get(scene, 1 + max(max(r["ref_frame"], r["src_frame"]) for r in rows))
            folder = out_dir / method_slug(m) / scene
            folder.mkdir(parents=True, exist_ok=True)
            write_log(folder / "est.log", [(r["ref_frame"], r["src_frame"], n, r["transform"]) for r in rows])
    return out_dir
