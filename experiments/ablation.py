"""The paper's comparison at equal training budget: GeoTransformer (the prior model), PEAL, PSReg rows.

    python experiments/ablation.py --dataset packaged_objects|packaged_scans|rooms --budget-min M --seeds S
        --out DIR [--config BASE.py] [--rows ...] [--tau] [--eval-pairs N] [--max-steps K] [--json]
        [--prior-model EXPORT --prior-root DIR] [--iterations K]

Rows (names as in PSReg Tab. 3): geotransformer (no prior; trained first, it is every other row's
prior model), peal (prior anchors + one-way attention, dense FFN), vanilla (+ Switch MoE, router
sees tokens only), binary (+ PSMoE, binary coding), ordered (+ PSMoE, ordered coding: PSReg);
--tau adds ordered_tau01 / ordered_tau03. Every row trains for the same wall-clock budget
(--budget-min per row and seed, XLA compiles not counted; or --max-steps) from the same base config (--config; default
configs/demo.py for packaged_objects, configs/scans.py for packaged_scans: 1 m overlap crops of
the training fragments, the whole fragments at test; configs/rooms.py for rooms, the rendered
corpus) and from scratch: the base's train.init_from is cleared, so no row inherits another
model's training (--set train.init_from=... puts it back; with train.init_from_partial=True and
train.init_upcycle=True every row starts from one dense model, its FFNs copied into the experts).

Priors, the paper's two stages: datasets of fixed pairs (3DMatch format) get the geotransformer
row's estimates dumped once (psreg-dump-priors) and train with prior.train_source =
file; datasets that draw crops per epoch run the geotransformer row on every augmented crop
(prior.train_source = model). PEAL's safeguard is live in both. --prior-model EXPORT --prior-root DIR instead gives every row
and seed one trained prior model and its dumped training priors (dumped into DIR where missing;
the geotransformer row then trains like the others and is no row's prior), and evaluation runs
that model on each test pair. Evaluation: the prior model's
estimate, then 6 updates (prior.iterations = 7, or --iterations), on data.eval_splits (objects: RRE / RTE / CD /
success for LGR and RANSAC; scans: FMR / IR / RR for LGR and RANSAC at eval.ransac_samples, FMR, IR
and the first RR per scene then averaged over scenes, as the papers report them); MoE
rows add the routing diagnostic (same-expert fraction of ground-truth superpoint pairs against
the chance level sum_e load_e^2, averaged over --routing-pairs test pairs).

Every row is a resumable workdir DIR/<row>_s<seed>: a rerun continues a row's training where its
budget stopped (DIR/<row>_s<seed>/budget.json counts the seconds spent, updated while it trains)
and skips rows already evaluated. Writes DIR/ablation.json (a list of rows: row, seed, steps,
train_seconds, metrics {split: {method: summary}}, routing) and DIR/ablation.md.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import threading
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_BASE = {"packaged_objects": REPO / "configs" / "demo.py", "packaged_scans": REPO / "configs" / "scans.py",
                "rooms": REPO / "configs" / "rooms.py"}
ROWS = {  # row -> model overrides on the base config
    "geotransformer": ["model.moe='none'", "model.one_way_attention=False"],
    "peal": ["model.moe='none'", "model.one_way_attention=True"],
    "vanilla": ["model.moe='vanilla'", "model.one_way_attention=True"],
    "binary": ["model.moe='prior'", "model.coding='binary'", "model.one_way_attention=True"],
    "ordered": ["model.moe='prior'", "model.coding='ordered'", "model.one_way_attention=True"],
    "ordered_tau01": ["model.moe='prior'", "model.coding='ordered'", "model.one_way_attention=True", "prior.tau_o=0.1"],
    "ordered_tau03": ["model.moe='prior'", "model.coding='ordered'", "model.one_way_attention=True", "prior.tau_o=0.3"],
}
PRIOR_MODEL = "geotransformer"


class Budget:
    """Seconds a row has trained, XLA compiles left out (a cold compile cache costs minutes per row
    here), kept in WORKDIR/budget.json and updated every `every` s while it trains (so a killed
    run loses at most that much of its accounting); compile_s: the compile seconds left out."""

    def __init__(self, workdir: pathlib.Path, every: float = 20.0):
        self.path, self.every = workdir / "budget.json", every
        saved = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.spent, self.compile_s = saved.get("spent_s", 0.0), saved.get("compile_s", 0.0)

    def _write(self, spent: float, compile_s: float) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"spent_s": spent, "compile_s": compile_s}))
        tmp.replace(self.path)

    def run(self, fn) -> None:
        from psreg_jax.runtime.compile_cache import CompileTimer

        start, base, base_c, done = time.perf_counter(), self.spent, self.compile_s, threading.Event()
        with CompileTimer() as compiles:
            def now():
                return base + time.perf_counter() - start - compiles.seconds, base_c + compiles.seconds

            def tick():
                while not done.wait(self.every):
                    self._write(*now())

            thread = threading.Thread(target=tick, daemon=True)
            thread.start()
            try:
                fn()
            finally:
                done.set()
                thread.join()
                self.spent, self.compile_s = now()
                self._write(self.spent, self.compile_s)


def row_config(base: pathlib.Path, row: str, seed: int, args, prior: dict | None):
    """The typed config of one row: base + row overrides + seed, budget and prior settings."""
    from psreg_jax.config import apply_overrides, load_config_file, translate

    # train.prewarm_step off: a resumed row then waits for its step's load on the main thread, where
    # Budget's CompileTimer sees it, so the budget leaves out exactly what it always did
    c = apply_overrides(load_config_file(base), [*ROWS[row], f"seed={seed}", f"name='{row}'",
                                                      "train.init_from=''", "train.prewarm_step=False", *args.set])
    if args.max_steps is not None:
        c = apply_overrides(c, [f"train.num_steps={args.max_steps}"])
    else:
        c = apply_overrides(c, ["train.num_steps=100000000"])  # the budget stops it
    if prior is None:  # the prior model
        c = apply_overrides(c, ["prior.train_source='none'", "prior.eval_source='none'", "prior.iterations=1"])
    elif prior["kind"] == "file":
        c = apply_overrides(c, ["prior.train_source='file'", "prior.eval_source='file'",
                                f"prior.file_root='{prior['root']}'", f"prior.iterations={args.iterations}"])
    elif prior["kind"] == "given":  # dumped training priors, the model itself on every test pair
        c = apply_overrides(c, ["prior.train_source='file'", "prior.eval_source='model'",
                                f"prior.file_root='{prior['root']}'", f"prior.model_checkpoint='{prior['checkpoint']}'",
                                f"prior.iterations={args.iterations}"])
    else:
        c = apply_overrides(c, ["prior.train_source='model'", "prior.eval_source='model'",
                                f"prior.model_checkpoint='{prior['checkpoint']}'", f"prior.iterations={args.iterations}"])
    return translate(c)


def train_row(cfg, workdir: pathlib.Path, budget_s: float | None) -> dict:
    """Train (or continue) one row within its budget; returns steps and seconds spent."""
    import dataclasses

    from psreg_jax.training import train_and_evaluate

    workdir.mkdir(parents=True, exist_ok=True)
    budget = Budget(workdir)
    remaining = None if budget_s is None else budget_s - budget.spent
    if remaining is None or remaining > 1.0:
        train = dataclasses.replace(cfg.train, max_seconds=remaining, max_seconds_excludes_compile=True)
        budget.run(lambda: train_and_evaluate(dataclasses.replace(cfg, train=train), workdir))
    steps = [json.loads(l)["step"] for l in open(workdir / "metrics.jsonl")] if (workdir / "metrics.jsonl").is_file() else []
    return {"steps": max(steps, default=0), "train_seconds": round(budget.spent, 1),
            "compile_seconds": round(budget.compile_s, 1)}


def routing_report(cfg, registrar, split: str, pairs: int) -> dict:
    """Per MoE layer, averaged over `pairs` pairs of `split`: same-expert fractions of prior and
    ground-truth superpoint pairs, and the chance level."""
    import jax

    from psreg_jax.data.registry import make_source
    from psreg_jax.geometry import build_pair_pyramid, collate_pairs
    from psreg_jax.geometry.correspondences import node_correspondences, patch_points
    from psreg_jax.registration.inference import forward_pair
    from psreg_jax.priors import prior_arrays
    from psreg_jax.registration.routing import routing_agreement

    source = make_source(cfg, split, train=False)
    fn = jax.jit(lambda v, b: forward_pair(v, b, cfg.model)["moe"])
    rows: dict[str, dict[str, list]] = {}
    for i in range(min(pairs, len(source))):
        s = source[i]
        pair = build_pair_pyramid(s["ref_points"], s["src_points"], cfg.pyramid)
        info = {k: s.get(k) for k in ("scene", "ref_frame", "src_frame", "transform")}
        prior_transform = np.asarray(registrar.prior_source(None)(s["ref_points"], s["src_points"], **info), np.float64)
        prior = prior_arrays(pair, prior_transform, cfg.prior)
        batch = collate_pairs([pair], cfg.bucket, priors=[prior])
        single = batch.pair(0)
        moe = fn(registrar.variables, single)
        n = single.pyramid.points[-1].shape[1]
        f, parts = pair.config.fine_stage, [pair.ref.partition, pair.src.partition]
        gt = node_correspondences(
            pair.ref.points[-1], pair.src.points[-1],
            *(patch_points(cl.points[f], p.node_knn_indices, p.node_knn_masks) for cl, p in zip((pair.ref, pair.src), parts)),
            parts[0].node_knn_masks, parts[1].node_knn_masks, np.asarray(s["transform"], np.float64),
            cfg.prior.matching_radius, parts[0].node_masks, parts[1].node_masks)
        m = prior["prior_mask"]
        keep = gt.overlaps > 0.1
        report = routing_agreement(moe, n, (prior["prior_ref_idx"][m], prior["prior_src_idx"][m]),
                                   (gt.ref_idx[keep], gt.src_idx[keep]))
        for layer, r in report.items():
            for k in ("prior_pairs_same_expert", "gt_pairs_same_expert", "chance_same_expert", "dropped_fraction"):
                rows.setdefault(layer, {}).setdefault(k, []).append(r[k])
    return {layer: {k: float(np.nanmean(v)) for k, v in r.items()} for layer, r in rows.items()}


def run_row(base, row, seed, args, prior, out: pathlib.Path) -> dict:
    from psreg_jax.registration.api import Registrar
    from psreg_jax.eval.runner import run_evaluation

    workdir = out / f"{row}_s{seed}"
    done = workdir / "row.json"
    if done.is_file():
        return json.loads(done.read_text())
    cfg = row_config(base, row, seed, args, prior)
    print(f"[ablation] {row} seed {seed}: training in {workdir}", flush=True)
    facts = train_row(cfg, workdir, None if args.budget_min is None else 60.0 * args.budget_min)
    registrar = Registrar.load(workdir)
    print(f"[ablation] {row} seed {seed}: {facts['steps']} steps in {facts['train_seconds']:.0f} s; evaluating",
          flush=True)
    import dataclasses

    eval_cfg = dataclasses.replace(registrar.config, prior=cfg.prior, data=cfg.data)
    registrar = registrar.with_config(eval_cfg)
    results = run_evaluation(eval_cfg, registrar, workdir / "eval", methods=("model",), max_pairs=args.eval_pairs,
                             progress=False)
    metrics = {split: res["summary"] for split, res in results["splits"].items()}
    result = {"row": row, "seed": seed, "dataset": cfg.data.dataset, **facts, "metrics": metrics}
    if cfg.model.moe.enabled:
        result["routing"] = routing_report(eval_cfg, registrar, cfg.data.eval_splits[0], args.routing_pairs)
    done.write_text(json.dumps(result, indent=1))
    return result


def prepare_prior(base, seed, args, out: pathlib.Path) -> dict:
    """Train the prior model row; export it; dump its priors where the dataset has fixed pairs."""
    from psreg_jax.registration.api import Registrar
    from psreg_jax.checkpoints import export_params
    from psreg_jax.cli.dump_priors import dump_priors
    from psreg_jax.priors.files import FORMAT_DATASETS

    result = run_row(base, PRIOR_MODEL, seed, args, None, out)
    workdir = out / f"{PRIOR_MODEL}_s{seed}"
    export = workdir / "prior_model.psreg"
    registrar = Registrar.load(workdir)
    if not export.is_file():
        export_params(export, registrar.variables, registrar.config, f"ablation prior model, seed {seed}")
    cfg = row_config(base, PRIOR_MODEL, seed, args, None)
    if cfg.data.dataset not in FORMAT_DATASETS:
        return result, {"kind": "model", "checkpoint": str(export)}
    root = workdir / "priors"
    for split in dict.fromkeys([cfg.data.train_split, cfg.data.val_split, *cfg.data.eval_splits]):
        dump_priors(cfg, registrar, split, root, progress=False)  # skips pairs already dumped
    return result, {"kind": "file", "root": str(root)}


def given_prior(base, args) -> dict:
    """--prior-model / --prior-root: the training split's priors of that model, dumped where missing."""
    from psreg_jax.registration.api import Registrar
    from psreg_jax.cli.dump_priors import dump_priors
    from psreg_jax.priors.files import FORMAT_DATASETS

    export, root = pathlib.Path(args.prior_model), pathlib.Path(args.prior_root)
    if not export.is_file():
        raise SystemExit(f"--prior-model {export}: no such export file")
    cfg = row_config(base, PRIOR_MODEL, 0, args, None)
    if cfg.data.dataset not in FORMAT_DATASETS:
        raise SystemExit(f"--prior-model needs a dataset of fixed pairs; {cfg.data.dataset} draws its crops")
    dump_priors(cfg, Registrar.load(export), cfg.data.train_split, root, progress=True)  # skips pairs dumped
    return {"kind": "given", "root": str(root), "checkpoint": str(export)}


def markdown(rows: list[dict]) -> str:
    lines = []
    splits = sorted({s for r in rows for s in r["metrics"]})
    for split in splits:
        lines += [f"\n### {split}\n", "| row | seed | steps | train s | method | " +
                  ("RRE med (deg) | RTE med | CD | success |" if _objects(rows, split) else
                   "FMR | IR | RR (scenes) | RR (pairs) | RRE med (deg) | RTE med |"),
                  "|" + "---|" * (9 if _objects(rows, split) else 11)]
        for r in rows:
            for method, s in r["metrics"].get(split, {}).items():
                kind = method.split("(", 1)[-1].rstrip(")")
                if _objects(rows, split):
                    vals = [f"{s['rre_median']:.2f}", f"{s['rte_median']:.3f}", f"{s.get('cd_mean', float('nan')):.4f}",
                            f"{100 * s['success_rate']:.1f} %"]
                else:
                    vals = [f"{100 * s.get('fmr', float('nan')):.1f} %", f"{100 * s.get('ir', float('nan')):.1f} %",
                            f"{100 * s.get('rr', float('nan')):.1f} %",
                            f"{100 * s.get('rr_pairs', float('nan')):.1f} %", f"{s['rre_median']:.2f}", f"{s['rte_median']:.3f}"]
                lines.append(f"| {r['row']} | {r['seed']} | {r['steps']} | {r['train_seconds']:.0f} | {kind} | "
                             + " | ".join(vals) + " |")
    if len({r["seed"] for r in rows}) > 1:
        lines += seed_summary(rows)
    moe = [r for r in rows if r.get("routing")]
    if moe:
        lines += ["\n### routing (same expert: ground-truth pairs / prior pairs / chance, mean over MoE layers)\n",
                  "| row | seed | gt pairs | prior pairs | chance |", "|---|---|---|---|---|"]
        for r in moe:
            layers = r["routing"].values()
            mean = lambda k: float(np.nanmean([l[k] for l in layers]))  # noqa: E731
            lines.append(f"| {r['row']} | {r['seed']} | {mean('gt_pairs_same_expert'):.3f} | "
                         f"{mean('prior_pairs_same_expert'):.3f} | {mean('chance_same_expert'):.3f} |")
    return "\n".join(lines).lstrip() + "\n"


def seed_summary(rows: list[dict]) -> list[str]:
    """Markdown lines: every row and method's metrics as mean ± sample std over its seeds."""
    lines = []
    by_row: dict[str, list[dict]] = {}
    for r in rows:
        by_row.setdefault(r["row"], []).append(r)
    splits = sorted({s for r in rows for s in r["metrics"]})
    for split in splits:
        objects = _objects(rows, split)
        keys = (["rre_median", "success_rate"] if objects else ["fmr", "ir", "rr", "rr_pairs"])
        head = ("RRE med (deg) | success |" if objects else "FMR | IR | RR (scenes) | RR (pairs) |")
        lines += [f"\n### {split}: mean ± std over seeds\n", "| row | seeds | steps | method | " + head,
                  "|" + "---|" * (4 + len(keys))]
        for row, runs in sorted(by_row.items(), key=lambda kv: _row_order(kv[0])):
            methods = dict.fromkeys(m for r in runs for m in r["metrics"].get(split, {}))
            for method in methods:
                got = [r["metrics"][split][method] for r in runs if method in r["metrics"].get(split, {})]
                cells = []
                for k in keys:
                    v = np.array([g.get(k, np.nan) for g in got], float)
                    scale, unit, fmt = (1.0, "", ".2f") if k == "rre_median" else (100.0, " %", ".1f")
                    sd = float(np.std(v, ddof=1)) if len(v) > 1 else float("nan")
                    cells.append(f"{scale * np.mean(v):{fmt}} ± {scale * sd:{fmt}}{unit}")
                steps = np.mean([r["steps"] for r in runs if method in r["metrics"].get(split, {})])
                kind = method.split("(", 1)[-1].rstrip(")")
                lines.append(f"| {row} | {len(got)} | {steps:.0f} | {kind} | " + " | ".join(cells) + " |")
    return lines


def earlier_rows(out: pathlib.Path, seeds) -> list[dict]:
    """Finished rows of seeds outside `seeds` already in `out` (DIR/<row>_s<seed>/row.json)."""
    rows = [json.loads(f.read_text()) for f in sorted(out.glob("*_s*/row.json"))]
    return [r for r in rows if r["seed"] not in seeds]


def _row_order(row: str) -> int:
    return list(ROWS).index(row) if row in ROWS else len(ROWS)


def _objects(rows, split) -> bool:
    return any("success_rate" in s for r in rows for s in r["metrics"].get(split, {}).values())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--dataset", choices=sorted(DEFAULT_BASE), default="packaged_objects")
    parser.add_argument("--config", help="base config file (default: by --dataset)")
    parser.add_argument("--budget-min", type=float, help="training minutes per row and seed")
    parser.add_argument("--max-steps", type=int, help="or: training steps per row (what the tests use)")
    parser.add_argument("--seeds", type=int, default=1, help="seeds F .. F+S-1")
    parser.add_argument("--first-seed", type=int, default=0, metavar="F",
                        help="first seed (add seeds to a finished run: its rows stay in the tables)")
    parser.add_argument("--rows", nargs="+", default=["geotransformer", "peal", "vanilla", "binary", "ordered"],
                        choices=sorted(ROWS))
    parser.add_argument("--tau", action="store_true", help="add the tau_o = 0.1 / 0.3 rows")
    parser.add_argument("--eval-pairs", type=int, default=100, help="evaluation pairs per split")
    parser.add_argument("--iterations", type=int, default=7, help="passes at evaluation (the prior + updates)")
    parser.add_argument("--prior-model", metavar="EXPORT", help="one trained prior model for every row and seed")
    parser.add_argument("--prior-root", metavar="DIR", help="its dumped priors (with --prior-model)")
    parser.add_argument("--routing-pairs", type=int, default=8)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override on every row")
    parser.add_argument("--out", required=True)
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    args = parser.parse_args(argv)
    if (args.budget_min is None) == (args.max_steps is None):
        parser.error("give exactly one of --budget-min and --max-steps")
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    if args.first_seed < 0:
        parser.error("--first-seed must be >= 0")
    if args.iterations < 1:
        parser.error("--iterations must be >= 1")
    if (args.prior_model is None) != (args.prior_root is None):
        parser.error("give --prior-model and --prior-root together")
    from absl import logging

    from psreg_jax.runtime.compile_cache import enable_compile_cache
    from psreg_jax.config import load_config_file, translate

    logging.set_verbosity(logging.WARNING)
    base = pathlib.Path(args.config) if args.config else DEFAULT_BASE[args.dataset]
    enable_compile_cache(translate(load_config_file(base)).compile_cache)
    if args.config is None and args.dataset in DEFAULT_BASE:
        from psreg_jax.data.fetch import fetch

        fetch(only={"packaged_objects": "objects", "packaged_scans": "scans"}.get(args.dataset, args.dataset))
        d = row_config(base, PRIOR_MODEL, 0, args, None).data
        splits = "+".join([d.train_split, d.val_split, *d.eval_splits]).split("+")
        if args.dataset == "packaged_objects" and any(s.startswith(("furniture", "robots")) for s in splits):
            fetch(only="furniture")  # the real CAD furniture and robot-link meshes
    rows = [r for r in args.rows if r != PRIOR_MODEL] + (["ordered_tau01", "ordered_tau03"] if args.tau else [])
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results = earlier_rows(out, seeds)
    given = given_prior(base, args) if args.prior_model else None
    for seed in seeds:
        if given is None:
            first, prior = prepare_prior(base, seed, args, out)
            results.append(first)
        else:
            prior = given
            results.append(run_row(base, PRIOR_MODEL, seed, args, None, out))
        for row in dict.fromkeys(rows):
            results.append(run_row(base, row, seed, args, prior, out))
        results.sort(key=lambda r: (r["seed"], _row_order(r["row"])))
        (out / "ablation.json").write_text(json.dumps(results, indent=1))
        (out / "ablation.md").write_text(markdown(results))
    print(json.dumps(results) if args.json else (out / "ablation.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
