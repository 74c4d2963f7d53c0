"""The CPU demo: fetch packaged objects, train the demo config, evaluate against FPFH + RANSAC
and ICP on the held-out objects, and the shipped `objects` model (trained for hours on real CAD
shapes) on the same real CGAL pairs; print the tables, draw a few registrations.

    psreg-demo [--workdir runs/demo] [--train-minutes 15] [--max-pairs N] [--no-shipped]

Interrupt it at any time; re-running resumes training from the last checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

REPO_CONFIG = pathlib.Path(__file__).resolve().parents[2] / "configs" / "demo.py"


def _picture(workdir: pathlib.Path, cfg, results) -> pathlib.Path:
    """A few held-out CGAL registrations (ours, LGR)."""
    from psreg_jax.data.registry import make_source
    from psreg_jax.viz import plot_gallery

    src = make_source(cfg, "test_cgal", train=False)
    rows = {r["index"]: r for r in results["splits"]["test_cgal"]["pairs"] if r["method_kind"] == "lgr"}
    items = []
    for i in list(rows)[:6]:
        s, r = src[i], rows[i]
        items.append({"target": s["ref_points"], "source": s["src_points"], "transform": r["transform"],
                      "title": f"{s['scene']}: RRE {r['rre']:.1f} deg"})
    return plot_gallery(workdir / "registrations.png", items)


def demo(args, overrides) -> int:
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)
    from psreg_jax.registration.api import Registrar
    from psreg_jax.checkpoints import export_params
    from psreg_jax.cli import load_config
    from psreg_jax.data.fetch import fetch
    from psreg_jax.eval.report import markdown_table
    from psreg_jax.eval.runner import run_evaluation
    from psreg_jax.training import train_and_evaluate

    t_start = time.perf_counter()

    def edit(c):
        if args.train_minutes is not None:
            c.train.max_seconds = 60.0 * args.train_minutes

    _, cfg = load_config(args.config, overrides, edit)  # a bad config fails before any download
    from psreg_jax.runtime.compile_cache import enable_compile_cache

    enable_compile_cache(cfg.compile_cache)
    paths = fetch(args.cache_dir, only="objects")
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, root=str(paths["objects"])))
    workdir = pathlib.Path(args.workdir)
    print(f"[demo] training {cfg.name} in {workdir} (budget {(cfg.train.max_seconds or 0) / 60:.0f} min, "
          f"{cfg.train.num_steps} steps max)", flush=True)
    t0 = time.perf_counter()
    train_and_evaluate(cfg, workdir)
    train_s = time.perf_counter() - t0
    registrar = Registrar.load(workdir)
    step = registrar.info.get("step")
    export = export_params(workdir / "demo.psreg", registrar.variables, registrar.config,
                           f"psreg-jax demo model ({cfg.name}, {step} steps / {train_s / 60:.0f} min) trained on packaged "
                           "pybullet objects in the unit sphere, 717-point ModelNet-protocol crops")
    print(f"[demo] trained for {train_s / 60:.1f} min; exported {export}", flush=True)
    eval_cfg = dataclasses.replace(registrar.config, data=dataclasses.replace(registrar.config.data,
                                                                              root=cfg.data.root))
    results = run_evaluation(eval_cfg, registrar, workdir / "eval", max_pairs=args.max_pairs)
    print(markdown_table(results))
    picture = _picture(workdir, eval_cfg, results)
    summary = {"train_minutes": train_s / 60, "results": {k: v["summary"] for k, v in results["splits"].items()}}
    if not args.no_shipped:  # the same held-out pairs through the shipped model (its own pyramid / priors)
        shipped = Registrar.load(model="objects")
        shipped_cfg = dataclasses.replace(shipped.config, data=dataclasses.replace(
            shipped.config.data, root=cfg.data.root, p_keep=eval_cfg.data.p_keep))
        print("[demo] the shipped objects model on the same pairs", flush=True)
        real = tuple(x for x in eval_cfg.data.eval_splits if x == "test_cgal") or eval_cfg.data.eval_splits
        theirs = run_evaluation(shipped_cfg, shipped, workdir / "eval_shipped", splits=real, methods=("model",),
                                max_pairs=args.max_pairs)
        print(markdown_table(theirs))
        summary["shipped_objects_model"] = {k: v["summary"] for k, v in theirs["splits"].items()}
    summary["total_minutes"] = (time.perf_counter() - t_start) / 60
    (workdir / "demo_summary.json").write_text(json.dumps(summary, indent=1))
    print(f"[demo] wrote {workdir / 'eval' / 'results.md'}, {picture}; total "
          f"{summary['total_minutes']:.1f} min")
    return 0


def main(argv=None) -> int:
    from psreg_jax.runtime.compile_cache import default_xla_flags

    default_xla_flags()  # before JAX starts its backend
    from psreg_jax.cli import ArgumentParser, add_config_flags, parse_args, run_main

    ap = ArgumentParser(prog="psreg-demo", description=__doc__)
    ap.add_argument("--workdir", default="runs/demo")
    add_config_flags(ap, default=str(REPO_CONFIG))
    ap.add_argument("--train-minutes", type=float, default=None, help="training wall-time budget "
                                                                       "(default: the config's train.max_seconds)")
    ap.add_argument("--max-pairs", type=int, default=None, help="evaluate at most this many pairs per split")
    ap.add_argument("--cache-dir", default=None, help="packaged-data cache (default: psreg_jax.data.fetch's)")
    ap.add_argument("--no-shipped", action="store_true", help="skip evaluating the shipped objects model")
    args, overrides = parse_args(ap, argv)
    if args.train_minutes is not None and args.train_minutes <= 0:
        ap.error(f"--train-minutes must be > 0, got {args.train_minutes}")
    return run_main("demo", lambda: demo(args, overrides), args.debug)


if __name__ == "__main__":
    from psreg_jax.cli import run_script

    run_script(main)
