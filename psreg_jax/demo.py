"""The CPU demo: fetch packaged objects, train the demo config, evaluate against FPFH + RANSAC
and ICP on the held-out objects, print the table, draw a few registrations.

    python -m psreg_jax.demo [--workdir runs/demo] [--train-minutes 15] [--max-pairs N]

Interrupt it at any time; re-running resumes training from the last checkpoint.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

REPO_CONFIG = pathlib.Path(__file__).resolve().parents[1] / "configs" / "demo.py"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m psreg_jax.demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", default="runs/demo")
    ap.add_argument("--config", default=str(REPO_CONFIG))
    ap.add_argument("--train-minutes", type=float, default=None, help="training wall-time budget "
                                                                       "(default: the config's train.max_seconds)")
    ap.add_argument("--max-pairs", type=int, default=None, help="evaluate at most this many pairs per split")
    ap.add_argument("--cache-dir", default=None, help="packaged-data cache (default: psreg_jax.data.fetch's)")
    args = ap.parse_args(argv)

    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.WARNING)
    from psreg_jax.api import Registrar
    from psreg_jax.checkpoints import export_params
    from psreg_jax.config import load_config_file
    from psreg_jax.data.fetch import FetchError, fetch
    from psreg_jax.eval_runner import markdown_table, run_evaluation
    from psreg_jax.trainer import train_and_evaluate
    from psreg_jax.viz import plot_gallery

    t_start = time.perf_counter()
    try:
        paths = fetch(args.cache_dir, only="objects")
    except FetchError as e:
        print(f"demo: {e}", file=sys.stderr)
        return 2
    c = load_config_file(args.config)
    c.data.root = str(paths["objects"])
    if args.train_minutes is not None:
        c.train.max_seconds = 60.0 * args.train_minutes
    workdir = pathlib.Path(args.workdir)
    print(f"[demo] training {c.name} in {workdir} (budget {c.train.max_seconds / 60:.0f} min, "
          f"{c.train.num_steps} steps max)", flush=True)
    t0 = time.perf_counter()
    train_and_evaluate(c, workdir)
    train_s = time.perf_counter() - t0
    registrar = Registrar.load(workdir)
    step = registrar.info.get("step")
    export = export_params(workdir / "demo.psreg", registrar.variables, registrar.config,
                           f"psreg-jax demo model ({c.name}, {step} steps / {train_s / 60:.0f} min) trained on packaged "
                           "pybullet objects in the unit sphere, 717-point ModelNet-protocol crops")
    print(f"[demo] trained for {train_s / 60:.1f} min; exported {export}", flush=True)
    registrar.config.data.root = c.data.root
    results = run_evaluation(registrar.config, registrar, workdir / "eval", max_pairs=args.max_pairs)
    table = markdown_table(results)
    print(table)
    # a picture of a few held-out registrations (ours)
    from psreg_jax.data.registry import make_source

    items = []
    src = make_source(registrar.config, "test_cgal", train=False)
    rows = {r["index"]: r for r in results["splits"]["test_cgal"]["pairs"] if r["method"].endswith("(LGR)")}
    for i in list(rows)[:6]:
        s = src[i]
        r = rows[i]
        items.append({"target": s["ref_points"], "source": s["src_points"], "transform": r["transform"],
                      "title": f"{s['scene']}: RRE {r['rre']:.1f} deg"})
    picture = plot_gallery(workdir / "registrations.png", items)
    summary = {"train_minutes": train_s / 60, "total_minutes": (time.perf_counter() - t_start) / 60,
               "results": {k: v["summary"] for k, v in results["splits"].items()}}
    (workdir / "demo_summary.json").write_text(json.dumps(summary, indent=1))
    print(f"[demo] wrote {workdir / 'eval' / 'results.md'}, {picture}; total "
          f"{summary['total_minutes']:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
