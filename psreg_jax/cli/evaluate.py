"""Evaluation.

    psreg-evaluate --config=configs/demo.py --workdir=runs/demo [--checkpoint=FILE | --model NAME]
        [--splits test,test_cgal] [--methods model,fpfh_ransac,icp] [--max-pairs N] [--out DIR]

evaluates a trained model (latest checkpoint of --workdir, an export file, or a shipped model) and the classical
baselines on the config's evaluation splits: results.json, results.md and PNG plots in --out
(default WORKDIR/eval). Metrics: see psreg_jax/eval/runner.py.

    psreg-evaluate --score-logs EST_DIR --benchmark-dir GT_DIR [--out result.json]

scores any method's 3DMatch/3DLoMatch results: GT_DIR/<scene>/gt.log + gt.info (the official
benchmark layout) against EST_DIR/<scene>/est.log (the gt.log format). Registration recall counts
the non-consecutive pairs of gt.log (j > i + 1); a pair missing from est.log is a failure; recall
is computed per scene, then averaged over scenes (GeoTransformer's protocol).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from psreg_jax.eval.threedmatch_recall import score_logs

def evaluate_model(args, overrides) -> int:
    from psreg_jax.registration.api import Registrar
    from psreg_jax.checkpoints import CheckpointError
    from psreg_jax.cli import load_config
    from psreg_jax.eval.report import markdown_table
    from psreg_jax.eval.runner import run_evaluation

    from psreg_jax.runtime.compile_cache import enable_compile_cache

    _, cfg = load_config(args.config, [*(args.override or []), *overrides])
    enable_compile_cache(cfg.compile_cache)
    methods = tuple(args.methods.split(",")) if args.methods else None
    registrar = None
    if methods is None or "model" in methods:
        source = args.checkpoint or args.workdir
        if sum(x is not None for x in (args.checkpoint, args.workdir, args.model)) > 1:
            raise CheckpointError("give one of --workdir, --checkpoint and --model")
        if source is None and args.model is None:
            raise CheckpointError("give --workdir (a training run), --checkpoint (an export) or --model (a shipped "
                                  "model), or --methods without 'model'")
        registrar = Registrar.load(source, model=args.model)
        source = source or f"the shipped {args.model!r} model"
        if registrar.config.model.network() != cfg.model.network():
            raise CheckpointError(f"{source} holds a model of another configuration than {args.config}")
    out = pathlib.Path(args.out or (pathlib.Path(args.workdir) / "eval" if args.workdir else "eval"))
    splits = tuple(args.splits.split(",")) if args.splits else None
    results = run_evaluation(cfg, registrar, out, splits, methods, args.max_pairs)
    if args.workdir and registrar is not None and registrar.info.get("step") is not None:
        log_eval_scalars(pathlib.Path(args.workdir), results, registrar.info["step"])
    print(markdown_table(results))
    print(f"wrote {out / 'results.json'}, {out / 'results.md'} and {len(results['plots'])} plot(s)")
    return 0


def log_eval_scalars(workdir: pathlib.Path, results: dict, step: int) -> None:
    """Summaries as TensorBoard scalars eval/<split>/<method>/<metric> at the checkpoint's step,
    and one JSON line in metrics_eval.jsonl."""
    from tensorboardX import SummaryWriter

    with SummaryWriter(str(workdir / "tensorboard")) as w:
        for split, res in results["splits"].items():
            for method, summ in res["summary"].items():
                for k, v in summ.items():
                    if isinstance(v, (int, float)) and np.isfinite(v):
                        w.add_scalar(f"eval/{split}/{method}/{k}", v, step)
    with open(workdir / "metrics_eval.jsonl", "a") as f:
        f.write(json.dumps({"step": step, **{s: r["summary"] for s, r in results["splits"].items()}}) + "\n")


def main(argv=None) -> int:
    from psreg_jax.cli import ArgumentParser, parse_args, run_main

    parser = ArgumentParser(prog="psreg-evaluate", description=__doc__)
    parser.add_argument("--config", help="experiment config file (configs/*.py); override values with "
                                          "--config.SECTION.KEY=VALUE")
    parser.add_argument("--workdir", help="training run whose latest checkpoint is evaluated")
    parser.add_argument("--checkpoint", help="a checkpoint export file (or workdir) instead of --workdir")
    from psreg_jax.registration.shipped import SHIPPED_MODELS

    parser.add_argument("--model", choices=list(SHIPPED_MODELS), help="a shipped model instead of --workdir")
    parser.add_argument("--splits", help="comma-separated evaluation splits (default: data.eval_splits)")
    parser.add_argument("--methods", help="comma-separated: model, fpfh_ransac, icp (default: eval.methods)")
    parser.add_argument("--max-pairs", type=int, help="evaluate at most this many pairs per split, drawn per scene with a fixed seed (a larger N keeps the pairs of a smaller one)")
    parser.add_argument("--set", dest="override", action="append", metavar="KEY=VALUE",
                        help="override a config value, e.g. --set data.root=/data/3dmatch (= --config.data.root=...)")
    parser.add_argument("--score-logs", metavar="EST_DIR", help="folder of <scene>/est.log")
    parser.add_argument("--benchmark-dir", metavar="GT_DIR", help="folder of <scene>/gt.log, gt.info")
    parser.add_argument("--out", help="output folder (model evaluation) or JSON file (--score-logs)")
    parser.add_argument("--debug", action="store_true", help="show the full traceback on errors")
    args, overrides = parse_args(parser, argv)
    if (args.score_logs or args.benchmark_dir) and not (args.score_logs and args.benchmark_dir):
        parser.error("--score-logs and --benchmark-dir go together")
    if not (args.score_logs or args.config):
        parser.error("give --config (model evaluation) or --score-logs with --benchmark-dir")
    if args.max_pairs is not None and args.max_pairs < 1:
        parser.error(f"--max-pairs must be >= 1, got {args.max_pairs}")

    def run() -> int:
        if args.score_logs:
            report = score_logs(args.score_logs, args.benchmark_dir)
            text = json.dumps(report, indent=1)
            print(text)
            if args.out:
                pathlib.Path(args.out).write_text(text)
            return 0
        return evaluate_model(args, overrides)

    return run_main("evaluate", run, args.debug)


if __name__ == "__main__":
    from psreg_jax.cli import run_script

    run_script(main)
