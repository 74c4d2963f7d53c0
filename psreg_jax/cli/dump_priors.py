"""psreg-dump-priors --config CFG --checkpoint PRIOR_MODEL --split SPLIT --out DIR

The first stage of the PEAL / PSReg protocol: a prior model (e.g. trained with
configs/geotransformer_3dmatch.py, or official GeoTransformer weights converted with
`psreg-export --geotransformer`) registers every pair of a split of CFG's dataset,
and its estimate goes to DIR/<scene>/<ref_frame>_<src_frame>.npz (key `estimated_transform`, the
GeoTransformer / PEAL layout; also `transform`, the ground truth, and `valid`). Train the second
model on them with --config.prior.train_source=file --config.prior.file_root=DIR, and evaluate with
prior.eval_source=file. Pairs already dumped are skipped (an interrupted dump resumes); DIR/<split>.json
sums up how good the priors are (rotation / translation error, how many the training safeguard
would keep). Errors print one line and exit 2 (--debug: traceback).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from psreg_jax.cli import ArgumentParser, add_config_flags, load_config, parse_args, run_main
from psreg_jax.data.registry import make_source
from psreg_jax.geometry import build_pair_pyramid
from psreg_jax.metrics import rotation_error_deg, translation_error
from psreg_jax.priors.encode import count_prior_point_correspondences
from psreg_jax.priors.files import FORMAT_DATASETS, prior_path, write_prior
from psreg_jax.registration.api import Registrar
from psreg_jax.runtime.compile_cache import enable_compile_cache


def dump_priors(cfg, registrar, split: str, out, max_pairs: int | None = None, overwrite: bool = False,
                progress: bool = True) -> dict:
    """Register every pair of `split` (its deterministic evaluation sample) with `registrar` and
    write the estimates under `out`; returns the summary that also goes to out/<split>.json."""
    if cfg.data.dataset not in FORMAT_DATASETS:
        raise ValueError(f"priors.dump writes <scene>/<ref>_<src>.npz for datasets of fixed pairs "
                         f"({', '.join(FORMAT_DATASETS)}); data.dataset = {cfg.data.dataset!r} draws its training "
                         f"crops per epoch: train it with prior.train_source = 'model' instead")
    if registrar.config.model.needs_prior:
        raise ValueError("the prior model must not itself need a prior: give a GeoTransformer-type checkpoint "
                         "(e.g. trained with configs/geotransformer_3dmatch.py)")
    source = make_source(cfg, split, train=False)
    if hasattr(source, "distinct"):  # a data.train_mix: each pair of each mixed dataset once
        reads = [(source.sources[k], i) for k, i in source.distinct()]
    else:
        reads = [(source, i) for i in range(len(source))]
    n = len(reads) if max_pairs is None else min(max_pairs, len(reads))
    if n == 0:
        raise ValueError(f"split {split!r} of {cfg.data.dataset} has no pairs")
    out = pathlib.Path(out)
    rre, rte, kept, valid, written = [], [], [], [], 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n, desc=f"dump {split}", unit="pair", dynamic_ncols=True)
    for part, i in reads[:n]:
        sample = part[i]
        path = prior_path(out, sample["scene"], sample["ref_frame"], sample["src_frame"])
        if path.is_file() and not overwrite:
            with np.load(path) as f:
                est, ok = f["estimated_transform"], bool(f["valid"])
        else:
            reg = registrar.register_arrays(sample["ref_points"], sample["src_points"])
            est, ok = reg.transform, reg.valid
            write_prior(path, est, sample["transform"], ok)
            written += 1
        gt = np.asarray(sample["transform"], np.float64)
        rre.append(rotation_error_deg(est[:3, :3], gt[:3, :3]))
        rte.append(translation_error(est[:3, 3], gt[:3, 3]))
        valid.append(ok)
        # what the training safeguard sees: fine point matches under the prior (at cfg's pyramid)
        pair = build_pair_pyramid(sample["ref_points"], sample["src_points"], cfg.pyramid)
        f = cfg.pyramid.fine_stage
        kept.append(count_prior_point_correspondences([pair.ref.points[f], pair.src.points[f]], est,
                                                      cfg.prior.safeguard_radius) >= cfg.prior.safeguard_min_points)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    rre, rte = np.asarray(rre), np.asarray(rte)
    summary = {
        "split": split, "pairs": n, "written": written, "checkpoint": str(registrar.info.get("source", "")),
        "rre_median_deg": float(np.median(rre)), "rte_median": float(np.median(rte)),
        "within_15deg_30cm": float(np.mean((rre < 15) & (rte < 0.3))),
        "valid": float(np.mean(valid)),
        "safeguard_keeps": float(np.mean(kept)),
        "safeguard": {"min_points": cfg.prior.safeguard_min_points, "radius": cfg.prior.safeguard_radius},
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{split}.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv=None) -> int:
    parser = ArgumentParser(prog="psreg-dump-priors", description=__doc__)
    add_config_flags(parser)
    parser.add_argument("--checkpoint", required=True, help="the prior model: an export file or a training workdir")
    parser.add_argument("--split", required=True, action="append",
                        help="split to dump (repeat or comma-separate: --split train,val,3DMatch,3DLoMatch)")
    parser.add_argument("--out", required=True, help="folder of <scene>/<ref>_<src>.npz (prior.file_root)")
    parser.add_argument("--max-pairs", type=int, help="dump at most this many pairs per split")
    parser.add_argument("--overwrite", action="store_true", help="recompute pairs already dumped")
    args, overrides = parse_args(parser, argv)
    if args.max_pairs is not None and args.max_pairs < 1:
        parser.error(f"--max-pairs must be >= 1, got {args.max_pairs}")

    def run() -> int:
        _, cfg = load_config(args.config, overrides)
        enable_compile_cache(cfg.compile_cache)
        registrar = Registrar.load(args.checkpoint)
        for split in [s for arg in args.split for s in arg.split(",") if s]:
            s = dump_priors(cfg, registrar, split, args.out, args.max_pairs, args.overwrite)
            print(f"{split}: {s['pairs']} pairs ({s['written']} new) in {args.out}; prior RRE median "
                  f"{s['rre_median_deg']:.2f} deg, RTE median {s['rte_median']:.3f}, "
                  f"{100 * s['within_15deg_30cm']:.1f} % within 15 deg / 0.3, the safeguard keeps "
                  f"{100 * s['safeguard_keeps']:.1f} %")
        return 0

    return run_main("priors.dump", run, args.debug)


if __name__ == "__main__":
    from psreg_jax.cli import run_script

    run_script(main)
